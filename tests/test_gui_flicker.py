"""Flicker timing proven from rendered frames alone (simulated time, small canvas)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from telegrasp.commander.fsm import FsmState, Substep
from telegrasp.commander.gui.compositor import Compositor, TrialPhase, TrialView
from telegrasp.commander.gui.config import GuiConfig
from telegrasp.commander.gui.flicker import check_flicker, fit_sinusoid, frame_timing
from telegrasp.commander.gui.framelog import (
    FrameLogError,
    FrameLogMeta,
    FrameLogWriter,
    framelog_from_arrays,
    read_framelog,
)
from telegrasp.commander.gui.layout import measure_luminance
from telegrasp.commander.gui.runner import framelog_meta
from telegrasp.commander.gui.sources import TestPattern

W, H = 320, 180  # the layout scales; small frames keep 10 s of rendering fast


def _render(refresh: float, seconds: float, drops: set[int], onsets=(0.0,),
            counter_clock: bool = False):
    """Compose every presented frame and measure it; return a FrameLog.

    ``drops`` are display frame numbers never presented.  With
    ``counter_clock`` the luminance is (wrongly) computed from a frame counter
    instead of the flip time, to show the check catches it.
    """
    comp = Compositor(GuiConfig(width=W, height=H, refresh_hz=refresh))
    pattern = TestPattern(lambda: 0.0)
    clip = [pattern.frame_at(i / 30) for i in range(8)]  # the video changes at 30 fps
    n = int(round(seconds * refresh))
    ts, ons, lums = [], [], []
    shown = 0
    onsets = np.asarray(onsets)
    for k in range(n):
        if k in drops:
            continue
        t = 10.0 + k / refresh  # an arbitrary clock origin
        onset = 10.0 + onsets[onsets <= k / refresh].max()
        t_render = 10.0 + shown / refresh if counter_clock else t
        frame = comp.compose(t_render, clip[int(t * 30) % 8], FsmState(),
                             TrialView(onset, TrialPhase.GAZE))
        ts.append(t)
        ons.append(onset)
        lums.append(measure_luminance(frame, comp.layout))
        shown += 1
    return framelog_from_arrays(framelog_meta(comp, "test"), ts, ons, np.array(lums))


def _drops(refresh: float, seconds: float, count: int, seed: int = 1) -> set[int]:
    rng = np.random.default_rng(seed)
    n = int(seconds * refresh)
    singles = set(rng.choice(np.arange(5, n - 5), size=count - 3, replace=False).tolist())
    return singles | {n // 2, n // 2 + 1, n // 2 + 2}  # and one burst of three


@pytest.mark.parametrize("refresh", [60.0, 64.0])
@pytest.mark.parametrize("n_drops", [0, 25])
def test_fitted_frequency_and_phase_from_frames(refresh: float, n_drops: int) -> None:
    drops = _drops(refresh, 10.0, n_drops) if n_drops else set()
    log = _render(refresh, 10.0, drops)
    report = check_flicker(log)
    assert report.dropped_frames == len(drops)
    assert report.refresh_hz == pytest.approx(refresh, rel=1e-6)
    for b in report.blocks:
        assert abs(b.freq_error_hz) < 0.01, b
        assert b.phase_drift_deg < 10.0, b
        assert abs(b.phase_error_deg) < 10.0, b
        assert b.amplitude == pytest.approx(0.5, abs=0.01)
    assert report.ok


def test_phase_restarts_at_each_trial_onset() -> None:
    log = _render(64.0, 10.0, set(), onsets=(0.0, 3.1, 6.7))
    report = check_flicker(log)
    assert report.ok and report.max_freq_error_hz < 0.01
    # At each onset every block is at phase 0: luminance ½(1 + sin 0) = ½.
    for onset in (13.1, 16.7):
        i = int(np.argmin(np.abs(log.t_flip - onset)))
        tau = log.t_flip[i] - log.t_onset[i]
        expect = 0.5 * (1 + np.sin(2 * np.pi * np.array(log.meta.freqs_hz) * tau))
        np.testing.assert_allclose(log.luminance[i], expect, atol=1 / 255)


def test_a_frame_counter_stimulus_fails_the_check() -> None:
    """The check is not vacuous: luminance from a frame counter drifts at each drop."""
    log = _render(64.0, 10.0, _drops(64.0, 10.0, 25), counter_clock=True)
    report = check_flicker(log)
    assert not report.ok
    assert report.max_phase_drift_deg > 10.0


def test_video_under_the_blocks_does_not_change_their_luminance() -> None:
    """Bound: 0 code values — every disc pixel is the same over white and black video."""
    comp = Compositor(GuiConfig(width=640, height=360))
    white = np.full((480, 640, 3), 255, np.uint8)
    black = np.zeros((480, 640, 3), np.uint8)
    for t in np.linspace(0.0, 1.0, 17):
        trial = TrialView(0.0, TrialPhase.GAZE)
        a = comp.compose(t, white, FsmState(), trial)
        b = comp.compose(t, black, FsmState(), trial)
        for g in comp.layout.blocks:
            da = a[g.rows, g.cols][g.disc]
            db = b[g.rows, g.cols][g.disc]
            assert np.array_equal(da, db), f"block {g.number} differs at t={t}"
        np.testing.assert_array_equal(measure_luminance(a, comp.layout),
                                      measure_luminance(b, comp.layout))
        lum = comp.luminance(t, 0.0)
        np.testing.assert_allclose(measure_luminance(a, comp.layout), lum, atol=0.5 / 255 + 1e-9)
    # ...while the video does show elsewhere (the comparison above can fail).
    assert a.mean() > b.mean() + 50


def test_luminance_comes_from_the_flip_time_with_gamma() -> None:
    comp = Compositor(GuiConfig(width=W, height=H, display_gamma=2.2))
    frame = comp.compose(0.123, None, FsmState(substep=Substep.DESCEND), TrialView(0.0))
    lum = measure_luminance(frame, comp.layout, gamma=2.2)
    np.testing.assert_allclose(lum, comp.luminance(0.123, 0.0), atol=0.02)


def test_sinusoid_fit_recovers_off_nominal_frequency() -> None:
    tau = np.arange(0, 8, 1 / 60)
    y = 0.3 + 0.2 * np.sin(2 * np.pi * 7.137 * tau + 1.0)
    fit = fit_sinusoid(tau, y, 7.0)
    assert fit.freq_hz == pytest.approx(7.137, abs=1e-5)
    assert fit.phase_rad == pytest.approx(1.0, abs=1e-3)
    assert fit.amplitude == pytest.approx(0.2, abs=1e-4)


def test_frame_timing_counts_gaps() -> None:
    t = np.arange(100) / 64.0
    t = np.delete(t, [10, 50, 51])
    refresh, dropped, longest = frame_timing(t)
    assert refresh == pytest.approx(64.0) and dropped == 3
    assert longest == pytest.approx(3000 / 64, rel=1e-6)


def test_framelog_round_trip_and_errors(tmp_path) -> None:
    meta = FrameLogMeta(64.0, 320, 180, (5.0, 6.0), (0.0, 90.0), presenter="test")
    path = tmp_path / "x.framelog.csv"
    with FrameLogWriter(path, meta) as w:
        w.append(0, 1.0, 1.0, "translate", np.array([0.5, 1.0]))
        w.append(2, 1.03125, 1.0, "posture", np.array([0.25, 0.0]))
        with pytest.raises(ValueError, match="shape"):
            w.append(3, 1.1, 1.0, "posture", np.array([0.25]))
    log = read_framelog(path)
    assert log.meta == meta
    assert list(log.frame) == [0, 2] and log.substep == ("translate", "posture")
    np.testing.assert_allclose(log.luminance, [[0.5, 1.0], [0.25, 0.0]])
    with pytest.raises(FrameLogError, match="not a telegrasp frame log"):
        read_framelog(io.StringIO("frame,t\n1,2\n"))
    bad = path.read_text().replace("0.250000,0.000000", "0.25")
    with pytest.raises(FrameLogError, match="line 5"):
        read_framelog(io.StringIO(bad))
    with pytest.raises(FrameLogError, match="cannot read"):
        read_framelog(tmp_path / "missing.csv")
