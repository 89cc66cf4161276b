"""EEG quality is judged on the samples a window holds, however they were chunked.

A source may hand over one sample per read (an LSL inlet pulled often), three, or
a whole second.  The verdict for a window, and the decision made from it, must be
the same for all of them: a flat, saturated, clipped, NaN or gapped stretch is
refused whether it came in one piece or sample by sample.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from telegrasp.commander.decoding.base import Outcome
from telegrasp.commander.decoding.cca import CCADecoder
from telegrasp.commander.decoding.online import GazeDecider
from telegrasp.commander.decoding.stopping import DynamicStopper, StoppingRule
from telegrasp.commander.eeg.base import SourceInfo, make_chunk
from telegrasp.commander.signal.config import FilterConfig, QualityConfig
from telegrasp.commander.signal.online import BadWindow, SignalBuffer

CH3 = ("Oz", "O1", "O2")
CH9 = ("PO3", "POz", "PO4", "PO7", "PO8", "O1", "Oz", "O2", "Iz")
FREQS = np.array([5.0, 6.0, 7.0, 8.0, 9.0, 11.0])


def _feed(buf: SignalBuffer, data: np.ndarray, ts: np.ndarray, sizes) -> None:
    """Feed ``data (C, n)`` in chunks whose sizes cycle through ``sizes``."""
    i, k = 0, 0
    while i < ts.size:
        n = sizes[k % len(sizes)]
        buf.feed(make_chunk(data[:, i:i + n], ts[i:i + n]))
        i, k = i + n, k + 1


def _faulty(rate: float = 250.0, seconds: float = 13.0, seed: int = 0):
    """10 µV noise on a 30 mV electrode offset, with one of each fault.

    Returns data (3, n) volts and timestamps (n,) s; the faults (seconds from 0):
    O1 flat 2.0-3.5 (a lead off, then back), O2 saturated 5.0-5.4, a NaN burst on
    Oz at 7.0, O2 clipped at its rails 8.2-8.6, and 0.5 s of samples lost at 10.0.
    """
    rng = np.random.default_rng(seed)
    n = int(seconds * rate)
    t = np.arange(n) / rate
    x = 0.03 + rng.standard_normal((3, n)) * 1e-5
    x += 2e-6 * np.sin(2 * np.pi * 9.0 * t)

    def at(t0: float, t1: float) -> np.ndarray:
        return (t >= t0) & (t < t1)

    x[1, at(2.0, 3.5)] = 0.012
    x[2, at(5.0, 5.4)] = 0.6
    x[0, at(7.0, 7.02)] = np.nan
    # a 1 mV artefact clipped by the amplifier at 0.3 mV either side of the offset
    seg = at(8.2, 8.6)
    x[2, seg] = np.clip(x[2, seg] + 1e-3 * np.sin(2 * np.pi * 8.0 * t[seg]), 0.03 - 3e-4,
                        0.03 + 3e-4)
    keep = ~at(10.0, 10.5)
    return x[:, keep].astype(np.float32), t[keep]


GRID = [(float(s), d) for s in np.arange(0.0, 12.0, 0.25) for d in (0.5, 1.0, 2.0)]


def _verdicts(rate: float, sizes) -> list:
    data, ts = _faulty(rate)
    buf = SignalBuffer(SourceInfo("amp", CH3, rate), FilterConfig(), QualityConfig())
    _feed(buf, data, ts, sizes)
    return [buf.window(s, d) for s, d in GRID]


@functools.cache
def _reference(rate: float) -> tuple:
    return tuple(_verdicts(rate, [32]))


def _same(a, b) -> bool:
    if isinstance(a, BadWindow) or isinstance(b, BadWindow):
        return isinstance(a, BadWindow) and isinstance(b, BadWindow) and a == b
    # the filters are chunk-invariant up to float rounding (the resampler's sums)
    return a.shape == b.shape and np.allclose(a, b, rtol=0, atol=1e-9)


def test_a_dead_amplifier_fed_one_sample_at_a_time_is_refused() -> None:
    # Every channel constant: with one-sample chunks each window was accepted and decoded
    # (block 5 in every trial); with ten-sample chunks it was refused as flat.
    n = int(12 * 250)
    ts = 100.0 + np.arange(n) / 250.0
    data = np.full((9, n), 0.01, np.float32)
    for size in (1, 10):
        buf = SignalBuffer(SourceInfo("amp", CH9, 250.0), FilterConfig(), QualityConfig())
        stopper = DynamicStopper(CCADecoder(FREQS, 250.0), StoppingRule((4.0,), (np.inf,)))
        decider = GazeDecider(buf, stopper)
        _feed(buf, data, ts, [size])
        for onset in (101.0, 104.0, 107.0):
            d = decider.decide(onset, float(ts[-1]))
            assert d.outcome is Outcome.SIGNAL_BAD and d.block is None, (size, d)
            assert "flat" in d.reason, d.reason


@pytest.fixture(scope="module")
def one_by_one() -> SignalBuffer:
    """The faulty recording fed one sample per chunk (windows do not change the buffer)."""
    data, ts = _faulty()
    buf = SignalBuffer(SourceInfo("amp", CH3, 250.0), FilterConfig(), QualityConfig())
    _feed(buf, data, ts, [1])
    return buf


@pytest.mark.parametrize("start, dur, words", [
    (1.5, 1.0, "O1"),          # flat O1 from 2.0 s
    (2.2, 1.0, "flat"),        # wholly inside the flat stretch
    (4.5, 1.0, "saturated"),
    (6.5, 1.0, "NaN"),
    (8.0, 1.0, "O2"),          # clipped at its rail
    (9.5, 1.0, "gap"),
])
def test_each_fault_is_refused_with_one_sample_chunks(one_by_one: SignalBuffer, start: float,
                                                      dur: float, words: str) -> None:
    buf = one_by_one
    w = buf.window(start, dur)
    assert isinstance(w, BadWindow) and words in w.reason, w
    assert isinstance(buf.window(0.5, 1.0), np.ndarray)  # clean signal still passes


def test_a_lead_that_comes_back_restarts_the_filters() -> None:
    # O1 flat at 12 mV (a lead off), then back at 30 mV: the 18 mV step would ring through
    # the high-pass for seconds; the filters restart where it returns and settle first.
    rng = np.random.default_rng(3)
    t = np.arange(int(9 * 250)) / 250.0
    data = (0.03 + rng.standard_normal((3, t.size)) * 1e-5).astype(np.float32)
    data[1, (t >= 2.0) & (t < 3.5)] = 0.012
    buf = SignalBuffer(SourceInfo("amp", CH3, 250.0), FilterConfig(), QualityConfig())
    _feed(buf, data, t, [1])
    settling = buf.window(3.6, 1.0)
    assert isinstance(settling, BadWindow) and "settling" in settling.reason
    w = buf.window(3.5 + QualityConfig().settle_s + 0.1, 1.0)
    assert isinstance(w, np.ndarray) and float(np.abs(w).max()) < 100e-6


def test_a_clock_that_steps_back_drops_the_history_before_the_step() -> None:
    # 4 s on one clock, then the sender's clock steps back 2 s (a reconnect, a clock
    # reset) with another electrode offset: a window on the new clock must hold new
    # samples only, never old ones with the same timestamps interleaved.
    rng = np.random.default_rng(5)
    t_old = np.arange(4 * 250) / 250.0
    t_new = 2.0 + np.arange(4 * 250) / 250.0
    old = (0.03 + rng.standard_normal((3, t_old.size)) * 1e-5).astype(np.float32)
    new = (-0.02 + rng.standard_normal((3, t_new.size)) * 1e-5).astype(np.float32)
    for size in (1, 32):
        buf = SignalBuffer(SourceInfo("amp", CH3, 250.0), FilterConfig(), QualityConfig())
        _feed(buf, np.concatenate([old, new], axis=1), np.concatenate([t_old, t_new]), [size])
        fresh = SignalBuffer(SourceInfo("amp", CH3, 250.0), FilterConfig(), QualityConfig())
        _feed(fresh, new, t_new, [size])
        assert buf.latest == pytest.approx(t_new[-1])
        assert isinstance(buf.window(2.5, 1.0), BadWindow)  # the filters restarted at 2.0 s
        w, ref = buf.window(4.2, 1.5), fresh.window(4.2, 1.5)
        assert isinstance(w, np.ndarray) and isinstance(ref, np.ndarray)
        assert np.allclose(w, ref, rtol=0, atol=1e-9)
        assert isinstance(buf.window(0.5, 1.0), BadWindow)  # before the kept history now


# 20 examples: each feeds 13 s of samples (a list of small sizes, the likeliest, costs
# seconds); a run-state slip that only one-sample reads show was found within 10.
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(sizes=st.lists(st.integers(1, 80), min_size=1, max_size=40),
       rate=st.sampled_from([250.0, 500.0]))
def test_window_verdicts_do_not_depend_on_the_chunking(sizes: list[int], rate: float) -> None:
    ref = _reference(rate)
    got = _verdicts(rate, sizes)
    bad = [(GRID[i], r, g) for i, (r, g) in enumerate(zip(ref, got, strict=True))
           if not _same(r, g)]
    assert not bad, bad[:3]
    assert any(isinstance(r, np.ndarray) for r in ref)
    assert any(isinstance(r, BadWindow) for r in ref)


def _decisions(sizes, dynamic: bool) -> list:
    """Replay-style: after every chunk, ask for each gaze that has begun."""
    data, ts = _faulty()
    buf = SignalBuffer(SourceInfo("amp", CH3, 250.0), FilterConfig(), QualityConfig())
    rule = StoppingRule((0.5, 1.0, 1.5), (0.15, 0.15, np.inf)) if dynamic else \
        StoppingRule((1.5,), (np.inf,))
    decider = GazeDecider(buf, DynamicStopper(CCADecoder(FREQS, 250.0), rule))
    pending = [float(o) for o in np.arange(0.2, 11.0, 0.3)]
    out: dict[float, tuple] = {}
    i, k = 0, 0
    while i < ts.size:
        n = sizes[k % len(sizes)]
        buf.feed(make_chunk(data[:, i:i + n], ts[i:i + n]))
        now = float(ts[min(i + n, ts.size) - 1])
        i, k = i + n, k + 1
        for onset in list(pending):
            if onset > now:
                continue
            d = decider.decide(onset, now)
            if d.outcome is not Outcome.UNDECIDED:
                # a gap can hand over its first samples with more in the same chunk, so a
                # refusal may come at a later step; a decision must come at the same one
                step = None if d.outcome is Outcome.SIGNAL_BAD else round(d.window_s, 6)
                out[onset] = (d.outcome, d.block, step, d.reason)
                pending.remove(onset)
    return [out.get(o) for o in sorted(out)]


@pytest.mark.parametrize("dynamic", [False, True])
def test_decisions_do_not_depend_on_the_chunking(dynamic: bool) -> None:
    ref = _decisions([32], dynamic)
    outcomes = {d[0] for d in ref}
    assert Outcome.SIGNAL_BAD in outcomes and Outcome.BLOCK in outcomes, ref
    for sizes in ([1], [3], [7, 1, 50, 2]):
        got = _decisions(sizes, dynamic)
        diff = [(a, b) for a, b in zip(ref, got, strict=True) if a != b]
        assert len(got) == len(ref) and not diff, (sizes, diff[:3])


# --- telegrasp replay --chunk-samples on recordings with each fault

RATE = 250.0
T0 = 100.0
TRIAL_S = 5.0
N_TRIALS = 4


def _onset(i: int) -> float:
    return T0 + 1.0 + (i - 1) * TRIAL_S


def _recording(path: Path, fault: str) -> None:
    """Four trials (blocks 1..4, sinusoid + noise as in test_replay) with one fault."""
    from telegrasp.shared.recorder import SessionRecorder, StreamInfo

    rng = np.random.default_rng(7)
    n = int((N_TRIALS * TRIAL_S + 2.0) * RATE)
    t = T0 + np.arange(n) / RATE
    eeg = 0.02 + rng.standard_normal((n, len(CH9))) * 10e-6
    targets = [1, 2, 3, 4]
    for i, block in enumerate(targets, 1):
        seg = (t >= _onset(i)) & (t < _onset(i) + 4.5)
        tt, f = t[seg] - _onset(i), FREQS[block - 1]
        sig = 10e-6 * (np.sin(2 * np.pi * f * tt) + 0.5 * np.sin(4 * np.pi * f * tt))
        eeg[seg] += sig[:, None] * np.linspace(0.5, 1.0, len(CH9))

    def at(t0: float, t1: float) -> np.ndarray:
        return (t >= T0 + t0) & (t < T0 + t1)

    keep = np.ones(n, bool)
    if fault == "one_flat":
        eeg[:, 3] = 0.015
    elif fault == "all_constant":
        eeg[:] = 0.01
    elif fault == "saturated_2s":
        eeg[at(8.0, 10.0), 5] = 0.6
    elif fault == "nan_bursts":
        for s in (3.0, 17.3, 17.9):
            eeg[at(s, s + 0.02), 2] = np.nan
    elif fault == "gap_0.5s":
        keep = ~at(13.0, 13.5)
    with SessionRecorder(path) as rec:
        e = rec.add_stream(StreamInfo("EEG", "EEG", len(CH9), RATE, "float32", CH9, "volts"))
        m = rec.add_stream(StreamInfo("telegrasp-markers", "Markers", 1, 0.0, "string"))
        for i, block in enumerate(targets, 1):
            rec.marker(m, f"onset trial={i} substep=translate intended={block}", _onset(i))
        rec.push(e, eeg[keep].astype(np.float32), t[keep])


#: trials refused for each fault (the others are decided from clean windows)
REFUSED = {
    "one_flat": {1, 2, 3, 4},
    "all_constant": {1, 2, 3, 4},
    "saturated_2s": {2, 3},  # trial 3 falls in the 2 s the filters settle after it
    "nan_bursts": {1, 4},
    "gap_0.5s": {3},
}


@pytest.mark.parametrize("fault", sorted(REFUSED))
def test_replay_verdicts_are_the_same_for_every_chunk_size(tmp_path: Path, fault: str) -> None:
    pytest.importorskip("pyxdf", reason="pyxdf reads the recordings")
    from telegrasp.lab.cli import app
    from typer.testing import CliRunner

    path = tmp_path / f"{fault}.xdf"
    _recording(path, fault)
    runs = {}
    for k in (None, 1, 3, 32):
        out = tmp_path / f"{k}.json"
        args = ["replay", str(path), "--json", str(out)]
        if k is not None:
            args += ["--chunk-samples", str(k)]
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 0, res.output
        runs[k] = [(t["trial"], t["replayed_outcome"], t["replayed"])
                   for t in json.loads(out.read_text())["per_trial"]]
    assert all(r == runs[None] for r in runs.values()), runs
    refused = {n for n, outcome, _ in runs[None] if outcome == "signal_bad"}
    assert refused == REFUSED[fault], runs[None]
    assert all(outcome == "block" for n, outcome, _ in runs[None] if n not in refused)


def test_replay_refuses_a_chunk_size_below_one(tmp_path: Path) -> None:
    from telegrasp.lab.cli import app
    from typer.testing import CliRunner

    res = CliRunner().invoke(app, ["replay", str(tmp_path / "x.xdf"), "--chunk-samples", "0"])
    assert res.exit_code == 2
