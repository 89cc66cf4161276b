"""The calibration session on screen: what it draws, flip-time onsets, markers, keys.

The compositor and the session hooks are tested without a clock; the on-screen
sessions run in real time (headless software vsync, or a window through SDL's
dummy driver) with short timings and a small canvas, the virtual subject
watching the presented frames.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from telegrasp.commander import calibration as cal
from telegrasp.commander.eeg.base import SourceError
from telegrasp.commander.eeg.virtual import VirtualSource
from telegrasp.commander.gui.calibration_view import CUE, CalibrationState
from telegrasp.commander.gui.calibration_view import CalibrationPhase as P
from telegrasp.commander.gui.compositor import Compositor, TrialView, state_label
from telegrasp.commander.gui.config import GuiConfig
from telegrasp.commander.gui.presenters import Presenter
from telegrasp.commander.gui.symbols import GREEN
from telegrasp.commander.markers import EVENTS, event_of
from telegrasp.commander.virtual.config import PAPER, PopulationConfig
from telegrasp.commander.virtual.stimulus import StimulusGenerator
from telegrasp.commander.virtual.subject import make_subject
from typer.testing import CliRunner

GOOD = PopulationConfig(ssvep_uv=12.0, ssvep_sd_db=0.0)  # a clear responder
SHORT = dict(rest_s=0.3, cue_s=0.5, gaze_s=1.5, feedback_s=0.3, windows_s=(0.5, 1.0, 1.5))


class FrameTape(Presenter):
    """Test double: keeps every presented frame's flip time and measured luminance."""

    name = "tape"

    def __init__(self, gui: GuiConfig) -> None:
        from telegrasp.commander.gui.layout import resolve_layout

        self.layout = resolve_layout(gui)
        self.frames: list[tuple[float, np.ndarray]] = []

    def present(self, frame: np.ndarray, t_flip: float, index: int) -> float:
        from telegrasp.commander.gui.layout import measure_luminance

        self.frames.append((t_flip, measure_luminance(frame, self.layout)))
        return t_flip


# -- what the screen draws ---------------------------------------------------------------


def _ring_pixels(frame: np.ndarray, comp: Compositor, block: int, colour: tuple) -> int:
    b = comp.layout.blocks[block - 1]
    r = b.radius + 0.08 * comp.layout.symbol_size + 3
    y, x = np.ogrid[:frame.shape[0], :frame.shape[1]]
    band = np.abs(np.hypot(x - b.cx, y - b.cy) - r) < 2
    return int(np.all(frame[band] == colour, axis=1).sum())


def test_the_cue_and_the_feedback_are_drawn_around_their_blocks() -> None:
    comp = Compositor(GuiConfig(width=640, height=360), placeholder=None)
    cue = CalibrationState(P.CUE, 2, 6, target=3)
    frame = comp.compose(0.0, None, cue, TrialView(steady=True))
    assert _ring_pixels(frame, comp, 3, CUE) > 30
    assert all(_ring_pixels(frame, comp, k, CUE) == 0 for k in (1, 2, 4, 5, 6))
    assert cue.caption() == "look at block 3" and state_label(cue) == "calibration_cue"
    fb = CalibrationState(P.FEEDBACK, 2, 6, chosen=5, label=3)
    frame = comp.compose(0.0, None, fb, TrialView(steady=True))
    assert _ring_pixels(frame, comp, 5, GREEN) > 30 and _ring_pixels(frame, comp, 3, GREEN) == 0
    assert fb.caption() == "chosen: block 5 (target 3)"
    assert CalibrationState(P.FEEDBACK, chosen=2, label=2).caption() == \
        "chosen: block 2 (correct)"
    assert CalibrationState(P.CUE, free=True).caption() == "choose any block and look at it"
    assert CalibrationState(P.CUE).caption() == "look at no block"
    assert CalibrationState(P.REPORT).caption() == "which block? press 1-6, 0 = none"
    # without video: a plain background, no "no video" text
    plain = comp.compose(0.0, None, CalibrationState(P.REST), TrialView(steady=True))
    assert np.all(plain[plain.shape[0] // 2, : plain.shape[1] // 8] == 24)


def test_steady_blocks_show_the_mean_and_the_gaze_flickers_from_its_onset() -> None:
    gui = GuiConfig(width=320, height=180)
    comp = Compositor(gui, placeholder=None)
    from telegrasp.commander.gui.layout import measure_luminance

    cue = CalibrationState(P.CUE, 1, 6, target=2)
    gaze = CalibrationState(P.GAZE, 1, 6, target=2)
    hold = CalibrationState(P.HOLD, 1, 6, target=2)
    assert not cue.flickers and gaze.flickers and not hold.flickers
    for t in (0.0, 0.013, 0.4):
        lum = measure_luminance(comp.compose(t, None, cue, TrialView(5.0, steady=True)),
                                comp.layout)
        assert np.allclose(lum, 0.5, atol=1 / 255)
    onset = 10.0
    freqs = np.array([b.freq_hz for b in gui.blocks.block])
    for k in range(5):
        t = onset + k / gui.refresh_hz
        lum = measure_luminance(comp.compose(t, None, gaze, TrialView(onset)), comp.layout)
        assert np.allclose(lum, 0.5 * (1 + np.sin(2 * np.pi * freqs * k / gui.refresh_hz)),
                           atol=1 / 255)
    # cue, gaze and hold draw the same layer: the onset frame builds nothing
    layers = {id(comp.static_layer(s, TrialView())[0]) for s in (cue, gaze, hold)}
    assert len(layers) == 1


@pytest.mark.realtime
def test_a_scene_waits_for_its_flip_time() -> None:
    from telegrasp.commander.gui.presenters import SoftwareVsyncPresenter
    from telegrasp.commander.gui.runner import GuiRunner, Scene
    from telegrasp.commander.gui.thread import GuiThread

    gui = GuiConfig(width=320, height=180, refresh_hz=64.0)
    runner = GuiRunner(Compositor(gui), [SoftwareVsyncPresenter(64.0)], t0=time.perf_counter())
    first = Scene(CalibrationState(), TrialView(steady=True))
    got: list[float] = []
    thread = GuiThread(runner, first)
    thread.start()
    try:
        want = time.perf_counter() + 0.2
        thread.set_scene(lambda t: got.append(t) or first, not_before=want)
        time.sleep(0.1)
        assert not got  # not yet
        time.sleep(0.25)
        assert len(got) == 1 and abs(got[0] - want) <= 0.5 / 64 + 1e-9
    finally:
        thread.close()


# -- the session's hooks and markers (simulated time) -------------------------------------


def _simulated(n_trials: int = 6):
    vs = make_subject(PAPER, GOOD, 0, 0)
    stim = StimulusGenerator(PAPER.freqs, PAPER.refresh_hz)
    return VirtualSource(vs, stim, chunk_s=0.1), vs, stim


def test_the_times_the_hooks_return_are_the_markers_and_the_windows() -> None:
    src, vs, stim = _simulated()
    shift = {"cue": 0.011, "onset": 0.017, "gaze_end": 0.004, "feedback": 0.23}
    marks: list[tuple[str, float]] = []
    returned: dict[str, list[float]] = {k: [] for k in (*shift, "rest")}

    def hook(kind: str):
        def f(target: int, t: float, *more: float) -> float:
            t = (more[-1] if more else t) + shift.get(kind, 0.0)
            returned[kind].append(t)
            if kind == "cue":
                vs.look_at(target, t + 0.5)
            if kind == "onset":
                stim.onset(t, target)
            if kind == "gaze_end":
                vs.look_at(None, t)
            return t
        return f

    cfg = cal.CalibrationConfig(n_trials=6, **SHORT)
    res = cal.run_session(src, np.array(PAPER.freqs), cfg, on_rest=hook("rest"),
                          on_cue=hook("cue"), on_onset=hook("onset"),
                          on_gaze_end=hook("gaze_end"), on_feedback=hook("feedback"),
                          on_marker=lambda text, t: marks.append((text, t)))
    by = {k: [t for text, t in marks if text.startswith(k + " ")] for k in shift}
    for kind in shift:
        assert by[kind] == returned[kind], kind
    assert list(res.onsets) == returned["onset"]
    # each phase is scheduled from the time the previous one was shown
    for rest, c, o, e in zip(returned["rest"], returned["cue"], returned["onset"],
                             returned["gaze_end"], strict=True):
        assert c - rest == pytest.approx(0.3 + 0.011)
        assert o - c == pytest.approx(0.5 + 0.017)
        assert e - o == pytest.approx(1.5 + 0.004)
    assert res.accuracy["cca"]["1.0"] > 0.5


def test_every_marker_goes_to_on_marker_as_it_goes_to_the_xdf(tmp_path: Path) -> None:
    pyxdf = pytest.importorskip("pyxdf")
    src, vs, stim = _simulated()
    gaze = cal.VirtualGaze(vs, 6, 6, 0, 0)
    marks: list[tuple[str, float]] = []
    cfg = cal.CalibrationConfig(n_trials=6, rest_trials=1, selection="free", **SHORT)
    with cal.CalibrationRecording(tmp_path / "c.xdf") as rec:
        cal.run_session(src, np.array(PAPER.freqs), cfg, on_cue=gaze.cue,
                        on_onset=lambda k, t: stim.onset(t, k), on_gaze_end=gaze.gaze_end,
                        on_report=gaze.report, recording=rec,
                        on_marker=lambda text, t: marks.append((text, t)))
    streams, _ = pyxdf.load_xdf(str(tmp_path / "c.xdf"), dejitter_timestamps=False)
    (m,) = [s for s in streams if s["info"]["type"][0] == "Markers"]
    xdf = [(str(v[0]), float(t)) for t, v in zip(m["time_stamps"], m["time_series"],
                                                  strict=True)]
    assert [t for t, _ in marks] == [t for t, _ in xdf]
    assert [t for _, t in marks] == pytest.approx([t for _, t in xdf])
    codes = {event_of(text) for text, _ in marks}
    assert codes == {"calibration", "cue", "onset", "gaze_end", "report", "feedback",
                     "decision", "end"} and codes <= set(EVENTS)


# -- the window's keys --------------------------------------------------------------------


@pytest.fixture
def dummy_video(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    pytest.importorskip("pygame")


@pytest.mark.filterwarnings("ignore:no fast renderer")
def test_the_window_queues_its_keys_and_escape_closes_it(dummy_video: None) -> None:
    import pygame
    from telegrasp.commander.gui.window import WindowPresenter

    gui = GuiConfig(width=320, height=180)
    win = WindowPresenter(gui, scaled=False, clock=lambda: 0.0, sleep=lambda s: None)
    try:
        assert win.window_size == (320, 180)
        frame = np.zeros((180, 320, 3), np.uint8)
        for key, text in ((pygame.K_3, "3"), (pygame.K_x, "x")):
            pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=key, unicode=text))
        win.present(frame, 0.0, 0)
        assert win.take_keys() == ["3", "x"] and win.take_keys() == []
        pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_ESCAPE, unicode=""))
        win.present(frame, 0.0, 1)
        assert win.closed and win.take_keys() == []
    finally:
        win.close()


def _screen_options(display: str, width: int = 320, height: int = 180, **more: object):
    from telegrasp.commander.calibration_live import ScreenOptions
    from telegrasp.commander.config import CommanderConfig

    commander = CommanderConfig(gui={"width": width, "height": height})
    return ScreenOptions(commander, display, **more)  # type: ignore[arg-type]


@pytest.mark.realtime
@pytest.mark.filterwarnings("ignore:no fast renderer")
def test_the_report_is_read_from_the_window_keys(dummy_video: None) -> None:
    import pygame
    from telegrasp.commander.calibration_live import _display
    from telegrasp.commander.calibration_screen import CalibrationScreen, DisplayClosed

    opts = _screen_options("window")
    window = _display(opts, time.perf_counter)
    shown = CalibrationScreen(opts.commander.gui, window, 6)
    shown.start()
    try:
        def press(*keys: tuple[int, str]) -> None:
            time.sleep(0.2)
            for key, text in keys:
                pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=key, unicode=text))

        typing = threading.Thread(target=press, args=((pygame.K_x, "x"), (pygame.K_9, "9"),
                                                      (pygame.K_4, "4")))
        typing.start()
        assert shown.ask(0, 0.0) == 3  # "x" and "9" are not blocks; "4" is block 4
        typing.join()
        typing = threading.Thread(target=press, args=((pygame.K_0, "0"),))
        typing.start()
        assert shown.ask(1, 0.0) is None
        typing.join()
        press((pygame.K_ESCAPE, ""))
        time.sleep(0.1)
        with pytest.raises(DisplayClosed, match="window was closed"):
            shown.check()
    finally:
        shown.close()
        window.close()


# -- sessions on screen (real time) -------------------------------------------------------


@pytest.mark.realtime
@pytest.mark.slow
def test_a_session_on_screen_takes_its_onsets_from_the_flips(tmp_path: Path) -> None:
    """The virtual subject watches the headless GUI's frames; the markers (XDF and LSL)
    carry the flip times; the decoder it trains beats chance clearly."""
    pylsl = pytest.importorskip("pylsl")
    pyxdf = pytest.importorskip("pyxdf")
    from telegrasp.commander.calibration_live import open_source, run_on_screen
    from telegrasp.commander.markers import read_layout, screen_layout

    # a size no other session uses; wait for the listener, so it sees every marker
    opts = _screen_options("headless", 336, 189, marker_wait_s=20.0)
    gui = opts.commander.gui
    tape = FrameTape(gui)
    src, vs, offset = open_source("virtual", opts, preset="paper", subject=0, seed=0,
                                  population=GOOD)
    cfg = cal.CalibrationConfig(n_trials=6, **SHORT)
    got: list[tuple[str, float, float]] = []
    listening = threading.Event()
    done = threading.Event()

    def listen() -> None:
        (info,) = pylsl.resolve_bypred("name='telegrasp-markers' and desc/layout/width='336' "
                                       "and desc/layout/height='189'", 1, 20.0)
        inlet = pylsl.StreamInlet(info)
        got.append(("layout", 0.0, 0.0))
        assert read_layout(inlet.info().desc()) == screen_layout(gui)
        listening.set()
        while not done.is_set() or inlet.samples_available():
            sample, ts = inlet.pull_sample(timeout=0.1)
            if sample is not None:
                got.append((sample[0], ts, pylsl.local_clock()))

    listener = threading.Thread(target=listen)
    listener.start()
    try:
        with cal.CalibrationRecording(tmp_path / "s.xdf") as rec:
            res, info = run_on_screen(cfg, src, opts, subject=vs, eeg_offset_s=offset,
                                      recording=rec, extra=[tape])
    finally:
        src.close()
        time.sleep(0.3)
        done.set()
        listener.join()
    assert info["frames"] > 64 * 6 * 2.5 and info["markers_published"] == 2 + 6 * 5
    assert res.accuracy["cca"]["1.0"] > 0.5  # 6 blocks: chance is 1/6
    streams, _ = pyxdf.load_xdf(str(tmp_path / "s.xdf"), dejitter_timestamps=False)
    (m,) = [s for s in streams if s["info"]["type"][0] == "Markers"]
    xdf = [(str(v[0]), float(t)) for t, v in zip(m["time_stamps"], m["time_series"],
                                                  strict=True)]
    # the LSL stream carried the same markers at the same times, each as it happened
    assert got[0][0] == "layout"
    lsl = got[1:]
    assert [t for t, _, _ in lsl] == [t for t, _ in xdf]
    assert [ts for _, ts, _ in lsl] == pytest.approx([t for _, t in xdf], abs=1e-3)
    for text, ts, arrived in lsl:
        if text.split()[0] in ("cue", "onset", "gaze_end", "feedback"):
            # published as its frame was shown, not batched at the trial's or session's end
            # (a trial is 2.6 s here); the bound leaves room for a loaded 2-core machine,
            # where a 230 ms delay was seen when LSL's data connection re-connected
            assert arrived - ts < 1.0, text
    # every phase marker is a presented frame's flip time
    flips = np.array([t for t, _ in tape.frames])
    lums = np.array([lum for _, lum in tape.frames])
    freqs = np.array([b.freq_hz for b in gui.blocks.block])
    onsets = [t for text, t in xdf if text.startswith("onset ")]
    cues = [t for text, t in xdf if text.startswith("cue ")]
    assert onsets == pytest.approx(list(res.onsets), abs=1e-9)
    for t in onsets + cues:
        assert np.min(np.abs(flips - t)) < 1e-9
    for c, t in zip(cues, onsets, strict=True):
        assert t - c == pytest.approx(0.5, abs=0.5 / gui.refresh_hz)
        # steady during the cue, the flicker's phase from the onset frame on
        cue_frames = (flips >= c) & (flips < t)
        assert np.allclose(lums[cue_frames], 0.5, atol=1 / 255)
        gaze = (flips >= t) & (flips < t + 1.0)
        want = 0.5 * (1 + np.sin(2 * np.pi * freqs[None, :] * (flips[gaze, None] - t)))
        assert np.allclose(lums[gaze], want, atol=1 / 255)


class _Dying(VirtualSource):
    """Test double: a real-time virtual source that fails for good after ``life_s``."""

    def __init__(self, *args: object, life_s: float, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.dies = time.perf_counter() + life_s

    def read(self, timeout: float = 1.0):
        if time.perf_counter() > self.dies:
            raise SourceError("amplifier unplugged")
        return super().read(timeout)


@pytest.mark.realtime
def test_a_source_that_dies_ends_the_session_and_the_recording_keeps_it(
        tmp_path: Path) -> None:
    pyxdf = pytest.importorskip("pyxdf")
    from telegrasp.commander.calibration_live import run_on_screen

    opts = _screen_options("headless", markers=False)
    vs = make_subject(PAPER, GOOD, 0, 0, t0=time.perf_counter())
    src = _Dying(vs, None, chunk_s=0.04, realtime=True, clock=time.perf_counter, life_s=2.5)
    cfg = cal.CalibrationConfig(n_trials=6, **SHORT)
    with pytest.raises(SourceError, match="unplugged"):
        with cal.CalibrationRecording(tmp_path / "d.xdf") as rec:
            run_on_screen(cfg, src, opts, subject=vs, recording=rec)
    streams, _ = pyxdf.load_xdf(str(tmp_path / "d.xdf"), dejitter_timestamps=False)
    (m,) = [s for s in streams if s["info"]["type"][0] == "Markers"]
    texts = [str(v[0]) for v in m["time_series"]]
    assert texts[0].startswith("calibration ") and "cue trial=1 target=" in texts[1]
    assert not any(t.startswith("end ") for t in texts)


@pytest.mark.realtime
@pytest.mark.filterwarnings("ignore:no fast renderer")
def test_escape_in_the_window_ends_the_session_with_one_line(
        dummy_video: None, tmp_path: Path) -> None:
    import pygame
    from telegrasp.commander.calibration_live import CalibrationFailed, run_calibration

    opts = _screen_options("window")
    cfg = cal.CalibrationConfig(n_trials=6, **SHORT)

    def escape() -> None:
        time.sleep(2.0)
        pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_ESCAPE, unicode=""))

    pressing = threading.Thread(target=escape)
    pressing.start()
    try:
        with pytest.raises(CalibrationFailed) as err:
            run_calibration(cfg, "virtual", tmp_path / "u.npz", None, tmp_path / "u.xdf",
                            preset="paper", subject=0, seed=0, screen=opts, population=GOOD)
    finally:
        pressing.join()
    msg = str(err.value)
    assert "window was closed" in msg and f"the recording {tmp_path / 'u.xdf'} keeps" in msg
    assert "\n" not in msg and not (tmp_path / "u.npz").exists()


# -- the summary's cross-validation ------------------------------------------------------


def test_the_folds_are_stratified_and_too_few_trials_are_skipped_with_a_reason() -> None:
    from telegrasp.commander.calibration_cv import cross_validate, stratified_folds

    y = np.array([0, 1, 2, 0, 1, 2, 0, 1, 2, 0, 1, 0])
    folds = stratified_folds(y, 3)
    for c in range(3):
        assert np.ptp(np.bincount(folds[y == c], minlength=3)) <= 1  # each class spread out
    assert np.ptp(np.bincount(folds, minlength=3)) <= 1  # folds of equal size
    rate, freqs = 250.0, np.array([8.0, 10.0, 12.0])
    t = np.arange(250) / rate
    rng = np.random.default_rng(0)
    X = np.stack([np.sin(2 * np.pi * freqs[k] * t + np.arange(3)[:, None])
                  + 0.5 * rng.standard_normal((3, t.size)) for k in y[:6]])
    few = cross_validate(X, y[:6], freqs, rate, (0.5, 1.0, 2.0), decoders=("trca",))
    assert few["folds"] == 0 and few["scheme"].startswith("none")
    assert "needs at least 3" in few["skipped"]["trca"]
    assert set(few["decoders"]["cca"]) == {"0.5", "1.0"}  # 2 s is longer than the windows
    X9 = np.concatenate([X, X[:3] + 0.5 * rng.standard_normal(X[:3].shape)])
    ok = cross_validate(X9, y[:9], freqs, rate, (1.0,), decoders=("trca", "dsf"))
    assert ok["folds"] == 3 and not ok["skipped"]
    assert ok["decoders"]["trca"]["1.0"] > 0.6


# -- the command --------------------------------------------------------------------------


def test_cli_json_summary_with_cross_validated_decoders(tmp_path: Path) -> None:
    from telegrasp.lab.cli import app

    out = tmp_path / "u.npz"
    r = CliRunner().invoke(app, ["calibrate", "--out", str(out), "--trials", "18",
                                 "--rest-trials", "1", "--json", "-"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["trials"] == {"count": 19, "labelled": 18, "rest": 1, "discarded": 0}
    assert summary["files"] == {"calibration": str(out), "xdf": str(out.with_suffix(".xdf")),
                                "png": str(out.with_suffix(".png"))}
    assert summary["cross_validation"]["folds"] == 3
    assert "stratified 3-fold" in summary["cross_validation"]["scheme"]
    assert set(summary["decoders"]) == {"cca", "cca_weighted", "trca", "tdca", "dsf"}
    for accs in summary["decoders"].values():
        assert set(accs) == {"0.5", "1.0", "2.0", "4.0"}
        assert all(0.0 <= a <= 1.0 for a in accs.values())
    assert summary["decoders"]["trca"]["1.0"] > 0.5
    assert summary["display"] is None  # simulated time: nothing shown


def test_cli_refuses_what_cannot_work(tmp_path: Path) -> None:
    from telegrasp.lab.cli import app

    base = ["calibrate", "--out", str(tmp_path / "u.npz"), "--no-xdf"]
    r = CliRunner().invoke(app, [*base, "--executor", "127.0.0.1:47800"])
    assert r.exit_code == 2 and "need --display" in r.output
    r = CliRunner().invoke(app, [*base, "--display", "vr"])
    assert r.exit_code == 2 and "one of auto, window, headless" in r.output
    r = CliRunner().invoke(app, [*base, "--display", "headless", "--fullscreen"])
    assert r.exit_code == 2 and "need the window display" in r.output
    r = CliRunner().invoke(app, [*base, "--preset", "nobody"])
    assert r.exit_code == 2 and "'nobody' is not one of paper, exo" in r.output


def test_cli_a_stream_not_found_is_one_line(tmp_path: Path) -> None:
    from telegrasp.lab.cli import app

    conf = tmp_path / "c.toml"
    conf.write_text("[commander.eeg.lsl]\nresolve_timeout_s = 0.3\n")
    r = CliRunner().invoke(app, ["calibrate", "--source", "lsl", "--lsl-name", "nobody-here",
                                 "--display", "headless", "-c", str(conf), "--out",
                                 str(tmp_path / "u.npz"), "--no-markers"])
    assert r.exit_code == 1, r.output
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "nobody-here" in errors[0] and "keeps the session" in errors[0]
    assert "Traceback" not in r.output
