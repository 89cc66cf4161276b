"""The GUI on its own, scripted: ``telegrasp gui-record`` and ``telegrasp gui-show``.

Both cycle through every substep with :class:`~telegrasp.commander.gui.runner.DemoScript`
over the executor's live stream when a first frame arrives in time, else over a
moving test pattern.  :func:`record_gui` renders headless to a lossless video
(paced in real time by a software vsync over the live stream, in simulated
time over the test pattern); :func:`show_gui` presents in a vsync-locked
window.  Both write a frame log and report its flicker check.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

log = logging.getLogger(__name__)


def framelog_path(out: Path) -> Path:
    """The frame log written beside a recording: ``demo.mkv`` -> ``demo.framelog.csv``."""
    return out.with_suffix(".framelog.csv")


def with_status(scene_at: Any, source: Any) -> Any:
    """``scene_at`` with the video source's status line ("video stale") added."""
    status = getattr(source, "status", None)
    if status is None:
        return scene_at
    return lambda t: replace(scene_at(t), status=status())


def open_live_source(executor: str, video: str | None, wait_s: float) -> Any:
    """A receiver of the executor's stream if a frame arrives within ``wait_s``, else None."""
    try:
        from telegrasp.commander.video.config import VideoReceiverConfig
        from telegrasp.commander.video.receiver import VideoReceiver
    except ImportError as exc:  # the video part is not installed
        log.warning("no video receiver (%s); using the test pattern", exc)
        return None
    from telegrasp.protocol.config import NetworkConfig
    from telegrasp.protocol.video_auth import Role

    try:
        key = NetworkConfig().load_key()  # a keyed executor's video needs its key (TELEGRASP_KEY)
    except ValueError as exc:
        log.warning("no live video (%s); using the test pattern", exc)
        return None
    cfg = VideoReceiverConfig(url=video)
    receiver = VideoReceiver(cfg, address=cfg.resolve(executor), key=key, role=Role.VIEWER)
    receiver.start()
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        if receiver.latest() is not None:
            return receiver
        time.sleep(0.05)
    receiver.close()
    return None


@dataclass(frozen=True)
class LiveSource:
    """Where the scripted GUI looks for the executor's stream first."""

    executor: str  #: the executor's command HOST:PORT (its video on PORT+1)
    video: str | None  #: the video stream tcp://HOST:PORT (overrides)
    live: bool  #: try the live stream at all
    wait_s: float  #: how long to wait for a first live frame, s

    def open(self) -> Any:
        """A started receiver with a first frame, or None (then: the test pattern)."""
        return open_live_source(self.executor, self.video, self.wait_s) if self.live else None


def record_gui(out: Path, seconds: float, refresh: float, width: int, height: int, codec: str,
               trial_s: float, live: LiveSource, say: Callable[[str], None]) -> list[str]:
    """Render the scripted GUI to ``out`` (Matroska) and its frame log beside it.

    ``say`` gets the progress notes (which source); returns the report's lines
    (what was written, the frame log's flicker check).
    """
    from telegrasp.commander.gui.compositor import Compositor
    from telegrasp.commander.gui.config import GuiConfig, RecorderConfig, load_block_layout
    from telegrasp.commander.gui.flicker import check_flicker, format_report
    from telegrasp.commander.gui.framelog import FrameLogWriter, read_framelog
    from telegrasp.commander.gui.presenters import Presenter, SoftwareVsyncPresenter
    from telegrasp.commander.gui.recorder import RecorderPresenter
    from telegrasp.commander.gui.runner import DemoScript, GuiRunner, framelog_meta
    from telegrasp.commander.gui.sources import ReceiverSource, TestPattern
    from telegrasp.shared.progress import progress

    out.parent.mkdir(parents=True, exist_ok=True)
    cfg = GuiConfig(width=width, height=height, refresh_hz=refresh, blocks=load_block_layout())
    rc = RecorderConfig(codec=codec)  # type: ignore[arg-type]
    comp = Compositor(cfg)
    comp.prepare()
    receiver = live.open()
    presenters: list[Presenter] = []
    if receiver is not None:
        say(f"recording over the live stream of {receiver.address}")
        t0 = time.perf_counter() + 0.1
        presenters.append(SoftwareVsyncPresenter(refresh))
        source: Any = ReceiverSource(receiver)
    else:
        say("no live stream: recording over the test pattern (simulated time)")
        t0 = 0.0
    recorder = RecorderPresenter(cfg, out, rc, drop_when_behind=False)  # complete
    presenters.append(recorder)
    script = DemoScript(trial_s=trial_s, t_start=t0, table=comp.table)
    logw = FrameLogWriter(framelog_path(out), framelog_meta(comp, "recorder"))
    runner = GuiRunner(comp, presenters, logw, t0=t0)
    if receiver is None:
        source = TestPattern(lambda: runner.next_flip)
    n = int(round(seconds * refresh))
    try:
        with progress(total=n, unit="frame", desc="gui-record") as bar:
            runner.run(with_status(script.scene, source), source, n, bar.update)
    finally:
        recorder.close()
        logw.close()
        if receiver is not None:
            receiver.close()
    report = check_flicker(read_framelog(framelog_path(out)))
    return [f"wrote {out} ({recorder.frames} frames) and {framelog_path(out)}",
            format_report(report)]


def show_gui(seconds: float, refresh: float, width: int, height: int, fullscreen: bool,
             trial_s: float, live: LiveSource, log_file: Path | None,
             echo: Callable[[str], None]) -> None:
    """Present the scripted GUI in a vsync-locked window; ``echo`` gets the report's lines
    (frames presented and dropped, then the frame log's flicker check).

    Raises
    ------
    PresenterUnavailable
        When no window can be opened (no display, or the 'display' extra missing).
    """
    from telegrasp.commander.gui.compositor import Compositor
    from telegrasp.commander.gui.config import GuiConfig, load_block_layout
    from telegrasp.commander.gui.flicker import check_flicker, format_report
    from telegrasp.commander.gui.framelog import FrameLogWriter, read_framelog
    from telegrasp.commander.gui.presenters import create_presenter
    from telegrasp.commander.gui.runner import DemoScript, GuiRunner, framelog_meta
    from telegrasp.commander.gui.sources import ReceiverSource, TestPattern

    cfg = GuiConfig(width=width, height=height, refresh_hz=refresh, blocks=load_block_layout())
    window = create_presenter("window", cfg, fullscreen=fullscreen)
    comp = Compositor(cfg)
    comp.prepare()
    receiver = live.open()
    t0 = time.perf_counter() + 0.2
    logw = FrameLogWriter(log_file, framelog_meta(comp, "window")) if log_file else None
    runner = GuiRunner(comp, [window], logw, t0=t0)
    source: Any = ReceiverSource(receiver) if receiver is not None else \
        TestPattern(lambda: runner.next_flip)
    try:
        script = DemoScript(trial_s=trial_s, t_start=t0, table=comp.table)
        runner.run(with_status(script.scene, source), source, int(round(seconds * refresh)))
    finally:
        window.close()
        if logw is not None:
            logw.close()
        if receiver is not None:
            receiver.close()
    echo(f"presented {runner.presented} frames, dropped {window.dropped_frames}")
    if log_file is not None:
        echo(format_report(check_flicker(read_framelog(log_file))))
