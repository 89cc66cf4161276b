"""Presenters, the presentation shell, the demo script and the GUI commands."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import av
import numpy as np
import pytest
from telegrasp.commander.fsm import FsmState, Substep
from telegrasp.commander.gui.compositor import Compositor, TrialPhase, TrialView
from telegrasp.commander.gui.config import GuiConfig, RecorderConfig
from telegrasp.commander.gui.flicker import check_flicker
from telegrasp.commander.gui.framelog import FrameLogWriter, read_framelog
from telegrasp.commander.gui.presenters import (
    PRESENTERS,
    Presenter,
    SoftwareVsyncPresenter,
    create_presenter,
    presenter_class,
)
from telegrasp.commander.gui.probe import ProbePresenter
from telegrasp.commander.gui.recorder import RecorderPresenter
from telegrasp.commander.gui.runner import DemoScript, GuiRunner, Scene, framelog_meta
from telegrasp.commander.gui.sources import ReceiverSource, TestPattern
from typer.testing import CliRunner

CFG = GuiConfig(width=320, height=180)


class RecordingSubject:
    """A virtual-subject double: keeps what it was shown."""

    def __init__(self) -> None:
        self.frames: list[tuple[float, np.ndarray]] = []

    def present(self, t_flip: float, luminance: np.ndarray) -> None:
        self.frames.append((t_flip, np.array(luminance)))


class DroppingDisplay(Presenter):
    """A pacing double: frames listed in ``late`` miss their flip by one period."""

    name = "dropping"
    paces = True

    def __init__(self, refresh: float, late: set[int]) -> None:
        self.period, self.late, self.calls = 1 / refresh, late, 0

    def present(self, frame: np.ndarray, t_flip: float, index: int) -> float:
        self.calls += 1
        return t_flip + (self.period if index in self.late else 0.0)


def _scene(t: float) -> Scene:
    return Scene(FsmState(), TrialView(0.0, TrialPhase.GAZE))


def test_recorder_writes_lossless_frames_at_display_rate(tmp_path: Path) -> None:
    comp = Compositor(CFG)
    out = tmp_path / "rec.mkv"
    frames = []
    with RecorderPresenter(CFG, out, RecorderConfig(codec="libx264rgb")) as rec:
        for k in [0, 1, 2, 4, 5, 6, 7, 9]:  # 3 and 8 were dropped
            f = comp.compose(k / 64, None, FsmState(), TrialView(0.0, TrialPhase.GAZE))
            frames.append(f)
            rec.present(f, k / 64, k)
    with av.open(str(out)) as c:
        s = c.streams.video[0]
        assert s.average_rate == 64
        got = [(fr.to_ndarray(format="rgb24"), fr.time) for fr in c.decode(s)]
    assert len(got) == len(frames)
    for (img, _), want in zip(got, frames, strict=True):
        np.testing.assert_array_equal(img, want)
    times = np.array([t for _, t in got])
    np.testing.assert_allclose(times * 64, [0, 1, 2, 4, 5, 6, 7, 9], atol=0.1)


def test_ffv1_recorder_is_lossless_too(tmp_path: Path) -> None:
    comp = Compositor(CFG)
    f = comp.compose(0.1, TestPattern(lambda: 0).frame_at(0), FsmState(), TrialView())
    out = tmp_path / "rec.mkv"
    with RecorderPresenter(CFG, out, RecorderConfig(codec="ffv1")) as rec:
        rec.present(f, 0.1, 0)
    with av.open(str(out)) as c:
        img = next(c.decode(video=0)).to_ndarray(format="rgb24")
    np.testing.assert_array_equal(img, f)


def test_recorder_refuses_bad_frames(tmp_path: Path) -> None:
    with RecorderPresenter(CFG, tmp_path / "r.mkv") as rec:
        with pytest.raises(ValueError, match="uint8"):
            rec.present(np.zeros((10, 10, 3), np.uint8), 0.0, 0)
        rec.present(np.zeros((180, 320, 3), np.uint8), 0.0, 0)
        with pytest.raises(ValueError, match="does not increase"):
            rec.present(np.zeros((180, 320, 3), np.uint8), 0.0, 0)


def test_runner_logs_real_flip_times_and_feeds_the_probe(tmp_path: Path) -> None:
    comp = Compositor(CFG)
    subject = RecordingSubject()
    late = {10, 40, 80}
    display = DroppingDisplay(64.0, late)
    log_path = tmp_path / "x.framelog.csv"
    with FrameLogWriter(log_path, framelog_meta(comp, "test")) as w:
        runner = GuiRunner(comp, [ProbePresenter(CFG, subject), display], w, t0=5.0)
        runner.run(_scene, None, 64 * 4)
    log = read_framelog(log_path)
    report = check_flicker(log)
    assert report.dropped_frames == len(late) and report.ok
    # The probe saw every presented frame at its real flip time, measured from pixels.
    assert len(subject.frames) == len(log) == display.calls
    np.testing.assert_allclose([t for t, _ in subject.frames], log.t_flip)
    np.testing.assert_allclose(np.array([lum for _, lum in subject.frames]), log.luminance,
                               atol=1e-6)
    # The frame numbers skip the missed flips.
    assert np.count_nonzero(np.diff(log.frame) == 2) == len(late)


def test_software_vsync_counts_missed_deadlines() -> None:
    now = [0.0]
    slept: list[float] = []

    def sleep(dt: float) -> None:
        slept.append(dt)
        now[0] += dt

    v = SoftwareVsyncPresenter(50.0, clock=lambda: now[0], sleep=sleep)
    frame = np.zeros((2, 2, 3), np.uint8)
    assert v.present(frame, 0.02, 0) == pytest.approx(0.02)  # on time: waits for the flip
    now[0] = 0.065  # composing took too long: the 0.04 and 0.06 flips are missed
    assert v.present(frame, 0.04, 1) == pytest.approx(0.08)
    assert v.dropped_frames == 2


def test_a_late_frame_is_composed_for_the_flip_it_is_shown_at(tmp_path: Path) -> None:
    """The loop is held up before composing: the frame skips ahead, its phase stays exact."""
    now = [0.0]

    def sleep(dt: float) -> None:
        now[0] += dt

    clock = lambda: now[0]  # noqa: E731
    period = 1 / 64
    comp = Compositor(CFG)
    vsync = SoftwareVsyncPresenter(64.0, clock=clock, sleep=sleep)
    held = {20: 1.5, 50: 2.5}  # frame number -> hold-up before composing, periods
    calls = [0]

    def scene_at(t: float) -> Scene:
        if calls[0] in held:
            now[0] += held[calls[0]] * period  # descheduled, GIL, a slow callback
        calls[0] += 1
        return Scene(FsmState(), TrialView(0.1, TrialPhase.GAZE))

    log_path = tmp_path / "late.framelog.csv"
    with FrameLogWriter(log_path, framelog_meta(comp, "test")) as w:
        runner = GuiRunner(comp, [vsync], w, t0=0.1, timer=clock)
        runner.run(scene_at, None, 100)
    log = read_framelog(log_path)
    want = np.array([comp.luminance(t, o) for t, o in zip(log.t_flip, log.t_onset, strict=True)])
    err = np.abs(log.luminance - want).max(axis=1)
    # Every frame's pixels carry the phase of the flip it was logged at.  Before, the
    # held-up frames were composed for the flip they missed and logged at the next one
    # (62 degrees out of phase at 11 Hz; luminance off by up to 0.5).
    assert err.max() < 0.02, (err.max(), np.flatnonzero(err > 0.02))
    np.testing.assert_allclose(np.diff(log.t_flip) / period, np.round(np.diff(log.t_flip) / period))
    # The flips given up are dropped frames, visible as gaps in the frame numbers.
    assert runner.skipped_flips == 1 + 2 and runner.late_frames == 0
    assert vsync.dropped_frames == 3
    assert np.count_nonzero(np.diff(log.frame) > 1) == 2
    np.testing.assert_allclose(log.t_flip, 0.1 + log.frame * period, atol=1e-9)


def test_achievable_flip_rounds_up_to_the_refresh_grid() -> None:
    from telegrasp.commander.gui.presenters import achievable_flip

    p = 0.02
    assert achievable_flip(1.0, 0.99, 0.005, p) == 1.0  # ready in time
    assert achievable_flip(1.0, 0.99, 0.015, p) == pytest.approx(1.02)  # one flip later
    assert achievable_flip(1.0, 1.03, 0.0, p) == pytest.approx(1.04)  # already past two
    v = SoftwareVsyncPresenter(50.0, clock=lambda: 1.03, sleep=lambda dt: None)
    assert v.achievable_flip(1.0, 0.0) == pytest.approx(1.04)


def test_registry_imports_lazily_and_names_what_is_missing() -> None:
    assert set(PRESENTERS) == {"window", "recorder", "probe", "headless"}
    assert presenter_class("probe") is ProbePresenter
    assert isinstance(create_presenter("headless", 60.0), SoftwareVsyncPresenter)
    with pytest.raises(KeyError, match="known: headless, probe, recorder, window"):
        presenter_class("hologram")


def test_pipeline_with_a_receiver_shaped_source() -> None:
    class Decoded:
        def __init__(self, rgb: np.ndarray) -> None:
            self.rgb = rgb

    class FakeReceiver:
        stale = True

        def __init__(self) -> None:
            self.frame = Decoded(np.full((480, 640, 3), 200, np.uint8))

        def latest(self) -> Decoded:
            return self.frame

    src = ReceiverSource(FakeReceiver())
    assert src.latest() is not None and src.status() == "video stale"
    comp = Compositor(CFG)
    f = comp.compose(0.0, src.latest(), FsmState(), TrialView(), src.status())
    assert f.shape == (180, 320, 3)


def test_demo_script_visits_every_substep_with_trial_phases() -> None:
    d = DemoScript(trial_s=5.0, t_start=100.0)
    assert set(d.substeps) == set(Substep)
    s = d.scene(100.2)
    assert s.trial.phase is TrialPhase.ONSET and s.trial.onset == 100.0
    assert d.scene(102.0).trial.phase is TrialPhase.GAZE
    res = d.scene(104.5).trial
    assert res.phase is TrialPhase.RESULT and res.decided == 3
    assert d.scene(105.1).trial.onset == pytest.approx(105.0)
    # A "no control" trial shows "-" and no ring.
    assert d.scene(109.5).trial.caption() == "-"
    # The cycle repeats.
    assert d.scene(100.2 + d.cycle_s).state == s.state


def test_cli_fsm_diagram_check_flicker_and_gui_record(tmp_path: Path) -> None:
    from telegrasp.lab.cli import app

    cli = CliRunner()
    r = cli.invoke(app, ["fsm-diagram", "--fenced"])
    assert r.exit_code == 0 and r.stdout.startswith("```mermaid\nstateDiagram-v2")
    out = tmp_path / "demo.mkv"
    r = cli.invoke(app, ["gui-record", "--seconds", "2", "--refresh", "60", "--out", str(out),
                         "--width", "320", "--height", "180", "--trial-s", "1", "--no-live"])
    assert r.exit_code == 0, r.output
    log_path = tmp_path / "demo.framelog.csv"
    assert out.stat().st_size > 0 and log_path.exists()
    with av.open(str(out)) as c:
        assert sum(1 for _ in c.decode(video=0)) == 120
    r = cli.invoke(app, ["check-flicker", str(log_path), "--json", "-"])
    assert r.exit_code == 0, r.output
    report = json.loads(r.stdout)  # only the JSON on standard output
    assert report["n_frames"] == 120 and report["refresh_hz"] == pytest.approx(60.0)
    r = cli.invoke(app, ["check-flicker", str(log_path), "--json", str(tmp_path / "f.json")])
    assert r.exit_code == 0 and json.loads((tmp_path / "f.json").read_text()) == report
    bad = tmp_path / "bad.csv"
    bad.write_text("nonsense\n")
    r = cli.invoke(app, ["check-flicker", str(bad)])
    assert r.exit_code == 2 and "not a telegrasp frame log" in r.output


def test_gui_record_over_the_live_stream(tmp_path: Path) -> None:
    """With an executor's stream reachable, the recording shows its video, paced in real time."""
    import threading
    import time

    pytest.importorskip("telegrasp.executor.video.server")
    from telegrasp.executor.video.config import VideoConfig
    from telegrasp.executor.video.encoder import EncoderThread
    from telegrasp.executor.video.server import TsServer
    from telegrasp.lab.cli import app

    config = VideoConfig()
    encoder = EncoderThread(config)
    server = TsServer(config, "127.0.0.1", 0, on_join=encoder.request_keyframe)
    encoder.add_sink(server)
    encoder.start()
    server.start()
    green = np.zeros((480, 640, 3), np.uint8)
    green[..., 1] = 220
    stop = threading.Event()

    def feed() -> None:
        while not stop.wait(1 / 30):
            encoder.submit(green, time.time())

    feeder = threading.Thread(target=feed, name="video-test-feeder")
    feeder.start()
    out = tmp_path / "live.mkv"
    try:
        r = CliRunner().invoke(app, [
            "gui-record", "--seconds", "1", "--refresh", "60", "--out", str(out),
            "--width", "320", "--height", "180", "--video", f"127.0.0.1:{server.address[1]}",
            "--wait-s", "5"])
    finally:
        stop.set()
        feeder.join()
        encoder.close()
        server.close()
    assert r.exit_code == 0, r.output
    assert "live stream" in r.output
    with av.open(str(out)) as c:
        last = list(c.decode(video=0))[-1].to_ndarray(format="rgb24")
    # Middle of the canvas, between the blocks: the (dimmed) green video.
    r_, g_, b_ = last[90, 160].astype(int)
    assert g_ > 120 and r_ < 60 and b_ < 60, last[90, 160]


def test_probe_drives_the_virtual_subject_to_the_attended_frequency() -> None:
    """Frames composited by the GUI, measured by the probe, evoke SSVEP at the attended block."""
    pytest.importorskip("telegrasp.commander.virtual.subject")
    from telegrasp.commander.virtual.config import PAPER, PopulationConfig
    from telegrasp.commander.virtual.subject import make_subject

    subject = make_subject(PAPER, PopulationConfig(), seed=3, subject=0, t0=0.0)
    subject.look_at(2, 0.0)  # block 3 (index 2): 7 Hz
    comp = Compositor(CFG)
    runner = GuiRunner(comp, [ProbePresenter(CFG, subject)], t0=0.0)
    runner.run(_scene, None, 64 * 8)
    data, ts = subject.generate(7.9)
    x = data[:, ts >= 1.0]  # after the response has built up
    spec = np.abs(np.fft.rfft(x - x.mean(axis=1, keepdims=True), axis=1)).mean(axis=0)
    freqs = np.fft.rfftfreq(x.shape[1], 1 / subject.rate)
    amp = {f: spec[np.argmin(np.abs(freqs - f))] for f in (5.0, 6.0, 7.0, 8.0, 9.0, 11.0)}
    assert max(amp, key=amp.get) == 7.0, amp


def test_a_bad_video_frame_keeps_the_stimulus_running(caplog: pytest.LogCaptureFixture) -> None:
    comp = Compositor(CFG)
    runner = GuiRunner(comp, [], t0=0.0)
    good = np.full((480, 640, 3), 90, np.uint8)
    first = runner.show(good, _scene(0.0))
    grey = runner.show(np.full((480, 640), 90, np.uint8), _scene(0.0))  # accepted: grey
    bad = runner.show(np.zeros((480, 640, 3), np.float32), _scene(0.0))
    assert runner.bad_video_frames == 1 and "video frame refused" in caplog.text
    assert [f.index for f in (first, grey, bad)] == [0, 1, 2]
    from telegrasp.commander.gui.compositor import VideoFrameError, as_rgb

    with pytest.raises(VideoFrameError, match=r"got shape \(4, 4, 2\)"):
        as_rgb(np.zeros((4, 4, 2), np.uint8))


def test_bench_pieces_report_what_the_json_needs() -> None:
    from telegrasp.lab.guibench import composite_times, deadline_run

    t = composite_times(320, 180, n_frames=64)
    assert {"p50", "p95", "p99"} <= set(t) and 0 < t["p50"] <= t["p99"]
    r = deadline_run(320, 180, 0.5, with_load=False)
    assert r["frames_presented"] + r["deadlines_missed"] >= 30
    assert 0.0 <= r["missed_deadline_share"] <= 1.0


def test_display_thread_takes_scenes_from_another_thread() -> None:
    import time

    from telegrasp.commander.gui.thread import GuiThread

    comp = Compositor(CFG)
    subject = RecordingSubject()
    shown: list[tuple[float, str]] = []
    runner = GuiRunner(comp, [SoftwareVsyncPresenter(64.0), ProbePresenter(CFG, subject)],
                       t0=time.perf_counter() + 0.02)
    scene = Scene(FsmState(), TrialView(0.0, TrialPhase.GAZE))
    gui = GuiThread(runner, scene, on_frame=lambda f: shown.append((f.t_flip, "x")))
    gui.start()
    try:
        time.sleep(0.15)
        onsets: list[float] = []

        def trial(t: float) -> Scene:
            onsets.append(t)
            return Scene(FsmState(substep=Substep.POSTURE), TrialView(t, TrialPhase.ONSET))

        gui.set_scene(trial)
        time.sleep(0.15)
    finally:
        gui.close()
    assert not gui.running and len(shown) >= 10
    ts = np.array([t for t, _ in shown])
    assert np.all(np.diff(ts) > 0)
    # At the onset frame every block's luminance is ½ (phase restarts there).
    (onset,) = onsets
    i = int(np.argmin(np.abs(ts - onset)))
    assert abs(ts[i] - onset) < 1e-9
    np.testing.assert_allclose(subject.frames[i][1], 0.5, atol=1 / 255)
    with pytest.raises(ValueError, match="pacing"):
        GuiThread(GuiRunner(comp, []), scene)


def test_a_scene_set_while_the_display_thread_takes_the_last_one_is_not_lost() -> None:
    """set_scene() landing between the display thread's read and clear of the slot."""
    import threading
    import time

    from telegrasp.commander.gui.thread import GuiThread

    comp = Compositor(CFG)
    runner = GuiRunner(comp, [SoftwareVsyncPresenter(64.0)], t0=time.perf_counter() + 0.02)
    first = Scene(FsmState(), TrialView(0.0, TrialPhase.GAZE))
    a = Scene(FsmState(substep=Substep.POSTURE), TrialView(0.0, TrialPhase.GAZE))
    b = Scene(FsmState(substep=Substep.GRIP_FORCE), TrialView(0.0, TrialPhase.GAZE))
    shown: list[Substep] = []

    class Racing(GuiThread):
        """Another thread calls set_scene(b) just as the display thread reads a."""

        raced = False

        @property  # type: ignore[override]
        def _pending(self):  # type: ignore[no-untyped-def]
            value = self.__dict__.get("_slot")
            if value is a and not self.raced and threading.current_thread() is self._thread:
                self.raced = True
                other = threading.Thread(target=self.set_scene, args=(b,), name="gui-test-set")
                other.start()
                other.join(0.3)  # it lands now, before the slot is cleared (or waits for it)
            return value

        @_pending.setter
        def _pending(self, value):  # type: ignore[no-untyped-def]
            self.__dict__["_slot"] = value

    gui = Racing(runner, first, on_frame=lambda f: shown.append(gui._scene.state.substep))
    gui.start()
    try:
        time.sleep(0.05)
        gui.set_scene(a)
        assert_soon = time.monotonic() + 3.0
        while Substep.GRIP_FORCE not in shown and time.monotonic() < assert_soon:
            time.sleep(0.01)
    finally:
        gui.close()
    assert gui.raced
    # Before, the display thread cleared the slot after b landed in it: b was never shown.
    assert Substep.POSTURE in shown and Substep.GRIP_FORCE in shown


class _StalledStream:
    """An encoder stream that waits for ``go`` before each frame (a slow encoder)."""

    def __init__(self, stream: object, go: threading.Event) -> None:
        self._stream, self._go = stream, go

    def encode(self, frame: object = None) -> object:
        if frame is not None:
            self._go.wait(10)
        return self._stream.encode(frame)  # type: ignore[attr-defined]


@pytest.mark.parametrize("drop", [True, False])
def test_a_recorder_behind_drops_its_own_frames_never_a_flip(tmp_path: Path, drop: bool,
                                                            caplog: pytest.LogCaptureFixture
                                                            ) -> None:
    """A live recorder whose encoder is stuck returns at once and leaves frames out; an
    offline one (gui-record) waits and keeps every frame."""
    go = threading.Event()
    out = tmp_path / "rec.mkv"
    frame = np.zeros((180, 320, 3), np.uint8)
    rec = RecorderPresenter(CFG, out, RecorderConfig(codec="libx264rgb", queue_frames=2),
                            drop_when_behind=drop)
    rec._stream = _StalledStream(rec._stream, go)  # type: ignore[assignment]
    if drop:
        t0 = time.perf_counter()
        for k in range(20):
            assert rec.present(frame, k / 64, k) == k / 64
        assert time.perf_counter() - t0 < 2.0  # nothing waited for the stuck encoder
        assert rec.dropped >= 17 and rec.frames + rec.dropped == 20
        assert "frames are left out of the recording" in caplog.text
    else:
        done = threading.Event()

        def feed() -> None:
            for k in range(6):
                rec.present(frame, k / 64, k)
            done.set()

        feeder = threading.Thread(target=feed)
        feeder.start()
        assert not done.wait(0.5)  # blocked behind the stuck encoder
        go.set()
        assert done.wait(10)
        feeder.join()
        assert rec.dropped == 0 and rec.frames == 6
    go.set()
    rec.close()
    with av.open(str(out)) as c:
        assert sum(1 for _ in c.decode(video=0)) == rec.frames
