"""The commander's display: choosing window or headless, and the window in a GUI run.

The window runs under SDL's dummy driver (no screen, software pacing), in the
commander's display thread, for about a second of real time.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from telegrasp.commander.gui.config import GuiConfig
from telegrasp.commander.gui.presenters import (
    SoftwareVsyncPresenter,
    choose_display,
    make_display_presenter,
)


@pytest.mark.parametrize(("requested", "env", "pygame", "kind", "why"), [
    ("auto", {"DISPLAY": ":0"}, True, "window", "DISPLAY=:0 and pygame"),
    ("auto", {"WAYLAND_DISPLAY": "wayland-0"}, True, "window", "WAYLAND_DISPLAY=wayland-0"),
    ("auto", {}, True, "headless", "no display"),
    ("auto", {"DISPLAY": ":0"}, False, "headless", "pygame is not installed"),
    ("headless", {"DISPLAY": ":0"}, True, "headless", "--display headless"),
    ("window", {"DISPLAY": ":1"}, True, "window", "DISPLAY=:1"),
    ("window", {"SDL_VIDEODRIVER": "dummy"}, True, "window", "SDL_VIDEODRIVER=dummy"),
])
def test_choose_display(requested: str, env: dict, pygame: bool, kind: str, why: str) -> None:
    got, reason = choose_display(requested, env, have_pygame=pygame)
    assert got == kind and why in reason


def test_choose_display_refuses_what_cannot_work() -> None:
    with pytest.raises(ValueError, match="one of auto, window, headless"):
        choose_display("vr", {})
    with pytest.raises(ValueError, match="no display"):
        choose_display("window", {}, have_pygame=True)
    with pytest.raises(ValueError, match="'display' extra"):
        choose_display("window", {"DISPLAY": ":0"}, have_pygame=False)
    with pytest.raises(ValueError, match="need the window"):
        make_display_presenter(GuiConfig(), "headless", fullscreen=True)
    with pytest.raises(ValueError, match="window or headless"):
        make_display_presenter(GuiConfig(), "auto")


def test_headless_is_the_software_vsync() -> None:
    p = make_display_presenter(GuiConfig(refresh_hz=60.0), "headless")
    assert isinstance(p, SoftwareVsyncPresenter) and p.period == pytest.approx(1 / 60)


@pytest.fixture
def dummy_video(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    pytest.importorskip("pygame")


@pytest.mark.filterwarnings("ignore:no fast renderer")
def test_the_window_runs_a_gui_run_in_the_display_thread(dummy_video: None, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    from telegrasp.commander.fsm import initial_state
    from telegrasp.commander.gui.compositor import Compositor, TrialPhase, TrialView
    from telegrasp.commander.gui.framelog import FrameLogWriter, read_framelog
    from telegrasp.commander.gui.runner import GuiRunner, Scene, framelog_meta
    from telegrasp.commander.gui.thread import GuiThread
    from telegrasp.commander.gui.window import WindowPresenter

    opened_on: list[str] = []
    real_open = WindowPresenter.open

    def open_(self: WindowPresenter) -> None:
        opened_on.append(threading.current_thread().name)
        real_open(self)

    monkeypatch.setattr(WindowPresenter, "open", open_)
    cfg = GuiConfig(width=320, height=180, refresh_hz=64.0)
    window = make_display_presenter(cfg, "window")
    assert isinstance(window, WindowPresenter) and window.screen is None  # not open yet
    comp = Compositor(cfg)
    log_path = tmp_path / "gui.framelog.csv"
    logw = FrameLogWriter(log_path, framelog_meta(comp, "window"))
    runner = GuiRunner(comp, [window], logw, t0=time.perf_counter() + 0.05)
    gui = GuiThread(runner, Scene(initial_state(), TrialView(), "starting"))
    onsets: list[float] = []

    def onset(t: float) -> Scene:
        onsets.append(t)
        return Scene(initial_state(), TrialView(t, TrialPhase.ONSET), None)

    try:
        gui.start()
        time.sleep(0.3)
        gui.set_scene(onset)  # a trial starts: the flicker phase restarts at its first flip
        time.sleep(1.2)
    finally:
        gui.close()
        logw.close()
    try:
        assert opened_on == ["gui-display"]  # SDL's window lives on the thread that flips
        shown = window.screen_pixels()
        assert shown.shape == (180, 320, 3) and shown.any()
    finally:
        window.close()
    log = read_framelog(log_path)
    assert log.meta.presenter == "window" and log.meta.refresh_hz == 64.0
    assert len(log) >= 0.5 * 1.5 * 64  # wide margin for a loaded machine
    steps = np.diff(log.t_flip)
    frames = np.diff(log.frame)
    # flips on the 64 Hz grid: each step is a whole number of periods, mostly one
    np.testing.assert_allclose(steps, frames / 64.0, atol=1e-6)
    assert np.median(steps) == pytest.approx(1 / 64, rel=0.05)
    assert frames.sum() - len(frames) == window.dropped_frames
    # the onset is a presented frame's flip, and the log's trial onset from then on
    assert len(onsets) == 1 and np.min(np.abs(log.t_flip - onsets[0])) < 1e-6  # log: ns
    after = log.t_flip >= onsets[0] - 1e-6
    assert after.sum() > 32
    np.testing.assert_allclose(log.t_onset[after], onsets[0], atol=1e-6)


@pytest.mark.filterwarnings("ignore:no fast renderer")
def test_a_screen_that_does_not_exist_is_refused(dummy_video: None) -> None:
    from telegrasp.commander.gui.window import WindowPresenter

    win = make_display_presenter(GuiConfig(width=320, height=180), "window", screen=7)
    assert isinstance(win, WindowPresenter)
    with pytest.raises(ValueError, match="screen 7 does not exist"):
        win.present(np.zeros((180, 320, 3), np.uint8), time.perf_counter(), 0)
    win.close()


def test_the_commander_cli_hands_the_window_over_only_where_it_can(
        dummy_video: None, caplog: pytest.LogCaptureFixture) -> None:
    import logging

    from telegrasp.commander.cli import _display_option
    from telegrasp.commander.gui.window import WindowPresenter

    cfg = GuiConfig(width=320, height=180)
    with caplog.at_level(logging.INFO, logger="telegrasp.commander.cli"):
        got = _display_option(cfg, "window", False, None)
    assert isinstance(got["display"], WindowPresenter) and got["display"].screen is None
    got["display"].close()
    assert "display: window (--display window (SDL_VIDEODRIVER=dummy))" in caplog.text
    assert _display_option(cfg, "headless", False, None) == {}
    with pytest.raises(ValueError, match="need the window"):
        _display_option(cfg, "headless", False, 1)


@pytest.mark.filterwarnings("ignore:no fast renderer")
def test_the_commander_paces_its_gui_with_the_window_and_ends_when_it_is_closed(
        dummy_video: None) -> None:
    """run_commander(display=window): the window presents every frame of a live
    session (commands reach a real command server) and closing it ends the session."""
    import asyncio
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from robot_double import RecordingRobot
    from telegrasp.commander.config import CommanderConfig
    from telegrasp.commander.gui.window import WindowPresenter
    from telegrasp.commander.loop import LoopConfig, run_commander
    from telegrasp.protocol.aio import start_server
    from telegrasp.protocol.config import NetworkConfig

    key = b"0123456789abcdef0123"
    win = make_display_presenter(GuiConfig(width=320, height=180), "window")
    assert isinstance(win, WindowPresenter)
    shown: list[float] = []
    present = win.present

    def counting(frame, t, n):  # type: ignore[no-untyped-def]
        shown.append(t)
        if len(shown) >= 64 * 3:  # about 3 s in: the person closes the window
            win._closed = True
        return present(frame, t, n)

    win.present = counting  # type: ignore[method-assign]

    async def main():  # type: ignore[no-untyped-def]
        robot = RecordingRobot()
        server = await start_server(robot, "127.0.0.1", 0, NetworkConfig(), key)
        try:
            cfg = CommanderConfig.model_validate({
                "executor": f"127.0.0.1:{server.address[1]}",
                "decoder": {"method": "cca", "steps_s": [1.0]},
                "gui": {"width": 320, "height": 180}})
            return await run_commander(cfg, key, loop_config=LoopConfig(gaze_s=1.0),
                                       use_video=False, max_s=20.0, display=win)
        finally:
            server.close()
            robot.close()

    t0 = time.perf_counter()
    result = asyncio.run(main())
    assert result.error == "display closed"
    assert time.perf_counter() - t0 < 15.0  # it did not run to max_s
    assert len(shown) >= 64 * 3 and result.frames >= 64 * 3 - 2
    assert result.trials  # the loop ran trials behind the window
