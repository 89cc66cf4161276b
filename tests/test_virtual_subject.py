"""The virtual subject and the stimulus generator."""

from __future__ import annotations

import numpy as np
import pytest
from telegrasp.commander.virtual.config import EXO, PAPER, PopulationConfig
from telegrasp.commander.virtual.stimulus import StimulusGenerator
from telegrasp.commander.virtual.subject import draw_subject, make_subject

QUIET = PopulationConfig(artefact_rate_hz=0.0, line_uv=0.0)


def test_luminance_formula_from_flip_times_and_phase_restart() -> None:
    stim = StimulusGenerator([5.0, 11.0], refresh_hz=64.0)
    stim.onset(1.0)
    t = np.array([1.0, 1.0 + 1 / 64, 1.3])
    lum = stim.luminance(t)
    expect = 0.5 * (1 + np.sin(2 * np.pi * np.array([5.0, 11.0])[None] * (t[:, None] - 1.0)))
    np.testing.assert_allclose(lum, expect)
    assert np.all((lum >= 0) & (lum <= 1))
    # a dropped frame does not shift the phase: luminance depends on the flip time only
    t2, l2 = stim.frames_until(1.5)
    keep = np.ones(t2.size, bool)
    keep[10] = False
    np.testing.assert_allclose(stim.luminance(t2[keep]), l2[keep])
    # free-running mode ignores onsets
    free = StimulusGenerator([13.0], 1024.0, phase_locked=False, seed=3)
    before = free.luminance(np.array([2.0]))
    free.onset(1.7)
    np.testing.assert_allclose(free.luminance(np.array([2.0])), before)


def test_frames_prove_each_block_flickers_at_its_frequency() -> None:
    stim = StimulusGenerator(PAPER.freqs, refresh_hz=64.0)
    t, lum = stim.frames_until(16.0)
    assert np.allclose(np.diff(t), 1 / 64)
    spec = np.abs(np.fft.rfft(lum - lum.mean(0), axis=0))
    f = np.fft.rfftfreq(len(t), 1 / 64)
    for k, fk in enumerate(PAPER.freqs):
        assert f[np.argmax(spec[:, k])] == pytest.approx(fk, abs=0.1)


def _eeg(block, seconds=8.0, preset=PAPER, pop=QUIET, chunk=0.1, seed=0):
    vs = make_subject(preset, pop, seed, 0)
    stim = StimulusGenerator(preset.freqs, preset.refresh_hz, phase_locked=preset.phase_locked)
    vs.look_at(block, 0.0)
    xs = []
    t = 0.0
    while t < seconds:
        t = min(t + chunk, seconds)
        stim.drive(vs, t)
        x, _ = vs.generate(t)
        xs.append(x)
    return np.concatenate(xs, axis=1), vs


def _snr_db(x: np.ndarray, rate: float, f0: float) -> float:
    x = x - x.mean()
    p = np.abs(np.fft.rfft(x * np.hanning(x.size))) ** 2
    f = np.fft.rfftfreq(x.size, 1 / rate)
    i = int(np.argmin(np.abs(f - f0)))
    side = np.r_[p[i - 12:i - 3], p[i + 4:i + 13]]
    return float(10 * np.log10(p[i] / side.mean()))


def test_attended_block_drives_harmonic_peaks_on_occipital_channels() -> None:
    x, vs = _eeg(3, seconds=16.0)  # 8 Hz
    oz = PAPER.ch_names.index("Oz")
    assert _snr_db(x[oz, 250:], 250.0, 8.0) > 6.0
    assert _snr_db(x[oz, 250:], 250.0, 16.0) > 3.0
    rest, _ = _eeg(None, seconds=16.0)
    assert _snr_db(rest[oz, 250:], 250.0, 8.0) < 6.0


def test_same_eeg_whatever_the_chunking() -> None:
    pop = PopulationConfig(artefact_rate_hz=0.5, fluctuation_db=3.0)
    a, _ = _eeg(2, seconds=4.0, pop=pop, chunk=0.04)
    b, _ = _eeg(2, seconds=4.0, pop=pop, chunk=0.37)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_population_is_seeded_and_varied() -> None:
    a = draw_subject(EXO, PopulationConfig(), 0, 1)
    b = draw_subject(EXO, PopulationConfig(), 0, 1)
    c = draw_subject(EXO, PopulationConfig(), 0, 2)
    assert a.amplitude_v == b.amplitude_v and a.amplitude_v != c.amplitude_v
    lat = [draw_subject(EXO, PopulationConfig(), 0, i).latency_s for i in range(50)]
    assert 0.12 < np.median(lat) < 0.15
    # a subject keeps its gain for a frequency whatever the preset's other frequencies
    p2 = EXO.model_copy(update={"freqs": (17.0, 30.0)})
    assert draw_subject(p2, PopulationConfig(), 0, 1).freq_gain[0] == pytest.approx(
        a.freq_gain[1])


def test_latency_delays_the_response() -> None:
    pop = QUIET.model_copy(update={"latency_sd_s": 0.0, "background_uv": 1e-3,
                                   "alpha_db": 0.0, "offset_mv": 0.0, "trial_gain_sd_db": 0.0,
                                   "buildup_s": 0.0})
    vs = make_subject(PAPER, pop, 0, 0)
    vs.look_at(0, 0.0)
    vs.present(0.5, np.ones(6))  # a single step of luminance at 0.5 s
    x, ts = vs.generate(1.0)
    oz = PAPER.ch_names.index("Oz")
    moved = ts[np.argmax(np.abs(x[oz] - x[oz, 0]) > 0.5 * np.abs(x[oz] - x[oz, 0]).max())]
    assert moved == pytest.approx(0.5 + pop.latency_s, abs=0.02)


def test_bad_frames_are_refused() -> None:
    vs = make_subject(PAPER, QUIET, 0, 0)
    with pytest.raises(ValueError, match="luminance"):
        vs.present(0.0, np.ones(5))
    vs.present(1.0, np.ones(6))
    with pytest.raises(ValueError, match="before the last"):
        vs.present(0.5, np.ones(6))
    with pytest.raises(ValueError, match="block 9"):
        vs.look_at(9, 0.0)


def test_a_real_time_source_presents_frames_from_its_start_not_from_zero() -> None:
    """A real-time virtual source starts at its clock's ``now`` (``perf_counter``: the
    machine's uptime).  Its first read once presented every frame since t = 0 (11.5 days
    of uptime: 64 million frames, seconds of work and gigabytes), so its first chunk came
    late by that long (1e5 s here: 6.4 million frames, a gigabyte)."""
    from telegrasp.commander.eeg.config import EEGConfig
    from telegrasp.commander.eeg.registry import open_source

    now = [1e5]  # seconds since boot

    def clock() -> float:
        now[0] += 0.02
        return now[0]

    src = open_source(EEGConfig(source="virtual"), realtime=True, clock=clock)
    presented: list[np.ndarray] = []
    real = src.subject.present_frames
    src.subject.present_frames = lambda t, lum: (presented.append(t), real(t, lum))
    with src:
        chunk = src.read(timeout=0.0)
    assert chunk is not None
    t_flips = np.concatenate(presented)
    assert t_flips.size <= 8, f"{t_flips.size} frames presented for one 40 ms chunk"
    assert t_flips.min() >= src.subject.t0
