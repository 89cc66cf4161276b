"""The live commander: a thin asyncio shell around :class:`~.session.CommanderSession`.

:func:`run_commander` opens the parts that do I/O — the EEG source (read in
its own thread), the session recording (named by :mod:`telegrasp.shared.naming`:
``session.xdf``, ``session-2.xdf``, ... or BIDS names), the LSL marker stream,
the command client, the video receiver and the GUI thread (pacing, probe and
recorder presenters) — and moves their inputs into the session and the
session's effects out to them.  Every marker the session writes (its
``markers`` and ``commands`` streams) goes, with the same text and time, to
the recording and to the LSL stream (:mod:`telegrasp.commander.markers`),
framed by a ``session …`` marker at the start and an ``end …`` one at the
end.  All of the trial loop's logic (quality gating, decoding, link health,
the mode's machine, the records) is the session's; the lab's lockstep
simulation drives the very same object in simulated time
(:class:`telegrasp.lab.taskbench.SimulatedSession`).

The shell does not poll: it sleeps until an input arrives (EEG samples, a
link event, an onset frame's flip time, ``stop``) or the session's next
deadline (:meth:`~.session.CommanderSession.next_deadline`), and at most
``[commander.loop] watch_s``, for what announces nothing (a closed display
window, the video receiver's frames).  After every wake it hands the session
what came in and calls its ``handle_timer``.

The values of the trial loop (:class:`LoopConfig`, ...) live in
:mod:`telegrasp.commander.trials`, the modes in :mod:`telegrasp.commander.modes`;
``LoopConfig`` is importable from here too, for the callers of :func:`run_commander`.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from telegrasp.commander.blocks import to_index
from telegrasp.commander.config import LoopSettings
from telegrasp.commander.fsm import initial_state
from telegrasp.commander.modes import Mode, make_mode
from telegrasp.commander.session import (
    CommanderSession,
    CommandRecord,
    Effect,
    LookAt,
    Mark,
    Operator,
    ShowOnset,
    ShowScreen,
    StatusChanged,
    Submit,
    TrialRecord,
)
from telegrasp.commander.trials import LoopConfig
from telegrasp.protocol.state import RobotState
from telegrasp.shared.naming import RunFiles, RunLabels

#: Video frame latencies a session keeps for its result (about 50 min at 30 frames/s).
VIDEO_LATENCIES = 100_000

# what callers import from here: the shell, its result, and the settings it takes
__all__ = ["CommandRecord", "LoopConfig", "SessionResult", "TrialRecord",
           "run_commander"]

log = logging.getLogger(__name__)

#: Waking this much after a deadline lets the session's strict comparisons see it passed, s.
_SLACK_S = 0.001
#: The robot state goes to the recording at most this often, s.
_ROBOT_EVERY_S = 0.1


@dataclass
class SessionResult:
    """What :func:`run_commander` did, for the summary and the tests."""

    started: float
    ended: float = 0.0
    trials: list[TrialRecord] = field(default_factory=list)
    commands: list[CommandRecord] = field(default_factory=list)
    robot: RobotState | None = None
    fsm: Any = field(default_factory=initial_state)  # the mode's state: FsmState, SelectState
    waited_s: float = 0.0
    status_seen: list[str] = field(default_factory=list)
    frames: int = 0
    dropped_frames: int = 0
    #: Presented frames the GUI recording left out (its encoder was behind).
    recorder_dropped_frames: int = 0
    files: dict[str, str] = field(default_factory=dict)
    error: str | None = None
    mode: str = ""
    #: The run's file names (with ``record_dir``), e.g. for the summary beside them.
    run: RunFiles | None = None
    #: Why the session ended: operator_done, time_limit, stopped, display_closed or error.
    ended_by: str = ""
    #: The command client's heartbeat gaps (``protocol.client_core.HeartbeatGaps``; None
    #: when the client never started).
    heartbeats: Any = None
    #: Capture -> decoded latency of the video frames received, s (the newest
    #: ``VIDEO_LATENCIES`` of them; frames without a capture time are left out).
    video_latency_s: list[float] = field(default_factory=list)
    #: The executor's clock offset from the heartbeats (``ClockOffset.as_dict()``:
    #: offset_ms, uncertainty_ms, samples; None when the client never started).
    clock_offset: dict[str, Any] | None = None
    #: The people a pretrained decoder was trained on (empty: the user's own calibration,
    #: or none); the user's EEG is then recentred as it comes.
    pretrained_from: tuple[str, ...] = ()

    @property
    def wrong_decisions(self) -> int:
        """Trials that decided a block other than the one looked at."""
        return sum(1 for t in self.trials
                   if t.intended is not None and t.outcome == "block" and t.decided != t.intended)


@dataclass(frozen=True, slots=True)
class _SourceStopped:
    reason: str


class _EEGPump:
    """Reads the EEG source in its own thread (``read`` blocks) and hands the chunks, and
    at last why it stopped, to ``deliver`` (called on that thread)."""

    def __init__(self, source: Any, deliver: Callable[[object], None]) -> None:
        self.source = source
        self.deliver = deliver
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="eeg-pump", daemon=False)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                chunk = self.source.read(timeout=0.1)
            except Exception as exc:  # the source has stopped for good
                reason = f"{type(exc).__name__}: {exc}"
                log.error("EEG source stopped: %s", reason)
                self.deliver(_SourceStopped(reason))
                return
            if chunk is not None:
                self.deliver(chunk)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()


class _Inputs:
    """The shell's input queues: :meth:`wait` sleeps until one has an item (or ``stop`` is
    set, or the timeout passes); :meth:`take` returns what they hold, in arrival order."""

    def __init__(self, queues: dict[str, asyncio.Queue[Any]], stop: asyncio.Event) -> None:
        self.queues = queues
        self.stop = stop
        self._getters: dict[str, asyncio.Task[Any]] = {}
        self._stopped: asyncio.Task[Any] | None = None

    def take(self) -> dict[str, list[Any]]:
        got: dict[str, list[Any]] = {}
        for name, q in self.queues.items():
            items = []
            getter = self._getters.get(name)
            if getter is not None and getter.done():
                del self._getters[name]
                items.append(getter.result())  # it took the oldest item
            while not q.empty():
                items.append(q.get_nowait())
            got[name] = items
        return got

    async def wait(self, timeout: float) -> None:
        for name, q in self.queues.items():
            if name not in self._getters:
                self._getters[name] = asyncio.ensure_future(q.get())
        if self._stopped is None:
            self._stopped = asyncio.ensure_future(self.stop.wait())
        await asyncio.wait([*self._getters.values(), self._stopped], timeout=max(0.0, timeout),
                           return_when=asyncio.FIRST_COMPLETED)

    def close(self) -> None:
        for task in [*self._getters.values(), self._stopped]:
            if task is not None:
                task.cancel()


def _rows(state: RobotState | None) -> list[float]:
    s = state or RobotState()
    return [s.x_mm, s.y_mm, s.z_mm, float(s.grip), float(s.holding), float(s.crushed),
            float(s.busy)]


class _Shell:
    """The parts of one live session and the wiring between them and the session."""

    def __init__(self, config: Any, key: bytes | None, settings: LoopSettings,
                 clock: Callable[[], float], result: SessionResult) -> None:
        from telegrasp.commander.gui.compositor import Compositor

        self.config, self.key, self.settings, self.clock = config, key, settings, clock
        self.result = result
        self.comp = Compositor(config.gui)
        self.closers: list[Callable[[], Any]] = []
        self.aloop = asyncio.get_running_loop()
        self.eeg: asyncio.Queue[object] = asyncio.Queue()
        self.onsets: asyncio.Queue[tuple[int, float]] = asyncio.Queue()
        self.client: Any = None
        self.src: Any = None
        self.gui: Any = None
        self.runner: Any = None
        self.presenters: list[Any] = []
        self.rec: Any = None
        self.streams: dict[str, int] = {}
        self.receiver: Any = None
        self.source: Any = None
        self.subject: Any = None
        self.outlet: Any = None
        self.recorder: Any = None
        self._worker: Any = None  # the session's worker thread (filtering, decoding)
        self._video_latencies: deque[float] = deque(maxlen=VIDEO_LATENCIES)
        self.on_status: Callable[[str | None], None] | None = None
        self._last_scene: Any = None
        self._last_robot_push = -1.0

    def close_all(self) -> None:
        for fn in reversed(self.closers):
            try:
                fn()
            except Exception:  # close everything even if one part fails
                log.exception("closing %s failed", fn)

    # -- opening the parts ---------------------------------------------------------------
    def open_eeg(self) -> Any:
        """The EEG source (opened) and the decider on its signal buffer."""
        from telegrasp.commander.decoding.config import build_stopper, check_calibration
        from telegrasp.commander.decoding.online import GazeDecider
        from telegrasp.commander.eeg.registry import open_source
        from telegrasp.commander.signal.online import SignalBuffer

        cfg = self.config
        if cfg.eeg.source == "virtual":
            src = open_source(cfg.eeg, realtime=True, clock=self.clock, stimulus=None)
        else:
            src = open_source(cfg.eeg)
        src.open()
        self.closers.append(src.close)
        self.src = src
        self.subject = getattr(src, "subject", None)
        info = src.info
        log.info("EEG source: %s (%r, %d channels at %g Hz, sent in %s)", cfg.eeg.source,
                 info.name, info.n_channels, info.rate, getattr(info, "unit_in", "volts"))
        buffer = SignalBuffer(src.info, cfg.eeg.filters, cfg.eeg.quality,
                              expected_channels=cfg.eeg.expected_channels,
                              expected_rate=cfg.eeg.expected_rate_hz)
        freqs = np.array([b.freq_hz for b in cfg.gui.blocks.block])
        stopper = build_stopper(cfg.decoder, freqs, buffer.rate, src.info.ch_names)
        check_calibration(stopper, cfg.decoder)  # never drive the robot near chance
        self.result.pretrained_from = tuple(getattr(stopper.decoder, "groups_", ()))
        if self.result.pretrained_from:
            log.info("decoder %s pretrained on %d other people (%s): no calibration of this "
                     "user; their EEG is recentred as it comes", cfg.decoder.method,
                     len(self.result.pretrained_from), ", ".join(self.result.pretrained_from))
        return GazeDecider(buffer, stopper, latency_s=cfg.decoder.latency_s)

    def open_recording(self, record_dir: Path, labels: RunLabels | None) -> None:
        """The run's XDF file (the next free run in ``record_dir``): the EEG, markers,
        commands and the robot state."""
        from telegrasp.shared.naming import claim_run
        from telegrasp.shared.recorder import SessionRecorder, StreamInfo, eeg_stream_info

        session_id = uuid.uuid4().hex[:16]
        files, rec = claim_run(record_dir, lambda path: SessionRecorder(
            path, session_id, clock=self.clock), labels)
        self.rec = rec
        self.closers.append(rec.close)
        self.result.run = files
        self.result.files["session"] = str(files.xdf)
        self.streams["eeg"] = rec.add_stream(eeg_stream_info(self.src.info))
        self.streams["markers"] = rec.add_stream(StreamInfo(
            "telegrasp-markers", "Markers", 1, 0.0, "string", ("event",), types=("Markers",)))
        self.streams["commands"] = rec.add_stream(StreamInfo(
            "telegrasp-commands", "Commands", 1, 0.0, "string", ("command",),
            types=("Markers",)))
        self.streams["robot"] = rec.add_stream(StreamInfo(
            "telegrasp-robot", "RobotState", 7, 0.0, "float32",
            ("x_mm", "y_mm", "z_mm", "grip", "holding", "crushed", "busy"),
            units=("millimetres",) * 3 + ("level",) + ("boolean",) * 3))
        log.info("recording to %s", files.xdf)

    def open_markers(self) -> None:
        """The LSL marker stream, unless ``[commander.markers] enabled = false``."""
        from telegrasp.commander import markers

        settings = getattr(self.config, "markers", None)
        enabled = settings.enabled if settings is not None else True
        self.outlet = markers.open_marker_outlet(markers.screen_layout(self.config.gui),
                                                 "commander", enabled=enabled)
        if self.outlet is not None:
            self.closers.append(self.outlet.close)

    def mark(self, stream: str, text: str, t: float) -> None:
        """One marker, to the recording's ``stream`` and to the LSL stream."""
        if self.rec is not None:
            self.rec.marker(self.streams[stream], text, t)
        if self.outlet is not None:
            self.outlet.push(text, t)

    def open_video(self) -> None:
        from telegrasp.commander.gui.sources import ReceiverSource
        from telegrasp.commander.video.receiver import VideoReceiver

        cfg = self.config
        self.receiver = VideoReceiver(cfg.video, cfg.video.resolve(cfg.executor), key=self.key)
        latencies = self._video_latencies

        def note(frame: Any) -> None:  # on the receiver's thread: one append
            if frame.latency_s == frame.latency_s:  # NaN: no capture time
                latencies.append(frame.latency_s)

        self.receiver.add_listener(note)
        self.receiver.start()
        self.closers.append(self.receiver.close)
        self.source = ReceiverSource(self.receiver)

    def open_gui(self, display: Any, run: RunFiles | None, first: Any) -> None:
        """The GUI thread: software vsync (or ``display``), the virtual subject's eyes,
        the recording; it shows ``first`` (the mode's state) until the session speaks."""
        from telegrasp.commander.gui.compositor import TrialView
        from telegrasp.commander.gui.framelog import FrameLogWriter
        from telegrasp.commander.gui.presenters import Presenter, SoftwareVsyncPresenter
        from telegrasp.commander.gui.runner import GuiRunner, Scene, framelog_meta
        from telegrasp.commander.gui.thread import GuiThread

        presenters: list[Presenter] = [
            display if display is not None else
            SoftwareVsyncPresenter(self.config.gui.refresh_hz, clock=self.clock)]
        if display is not None:
            self.closers.append(display.close)
        if self.subject is not None:
            from telegrasp.commander.gui.probe import ProbePresenter

            presenters.append(ProbePresenter(self.config.gui, self.subject))
        logw = None
        if run is not None:
            from telegrasp.commander.gui.recorder import RecorderPresenter

            if self.config.recorder.enabled:
                recorder = RecorderPresenter(self.config.gui, run.gui_video,
                                             self.config.recorder)
                presenters.append(recorder)
                self.recorder = recorder
                self.closers.append(recorder.close)
                self.result.files["gui_video"] = str(run.gui_video)
            logw = FrameLogWriter(run.frame_log, framelog_meta(self.comp, "recorder"))
            self.closers.append(logw.close)
            self.result.files["frame_log"] = str(run.frame_log)
        self.presenters = presenters
        self.runner = GuiRunner(self.comp, presenters, logw, t0=self.clock() + 0.05)
        self.gui = GuiThread(self.runner, Scene(first, TrialView(), "starting"), self.source)
        self.gui.start()
        self.closers.append(self.gui.close)

    def start_pump(self) -> None:
        def deliver(item: object) -> None:
            try:
                self.aloop.call_soon_threadsafe(self.eeg.put_nowait, item)
            except RuntimeError:  # the event loop has closed: nobody reads any more
                pass

        pump = _EEGPump(self.src, deliver)
        pump.start()
        self.closers.append(pump.close)

    # -- the session's inputs and effects -------------------------------------------------
    def feed_eeg(self, session: CommanderSession[Any], chunks: list[Any], now: float) -> None:
        """Hand the session the samples that came in (filtered and judged there: this is
        the work :meth:`drive` runs off the event loop) and record them."""
        for item in chunks:
            if isinstance(item, _SourceStopped):
                session.eeg_failed(item.reason, now)
                continue
            session.receive_eeg(item, now)
            if self.rec is not None and item.n_samples:
                self.rec.push(self.streams["eeg"], item.data.T, item.timestamps)

    def intake(self, session: CommanderSession[Any], got: dict[str, list[Any]],
               now: float) -> None:
        """Hand the session what came in but the samples: link events, onset flips, video."""
        for ev in got["link"]:
            self.perform(session, session.handle_link_event(ev, now), now)
        robot = self.client.core.state
        if self.rec is not None and robot is not None and \
                now - self._last_robot_push >= _ROBOT_EVERY_S:
            self.rec.push(self.streams["robot"], [_rows(robot)], [now])
            self._last_robot_push = now
        for trial, t in got["onsets"]:
            self.perform(session, session.frame_shown(trial, t, now), now)
        rx = self.receiver
        if rx is not None and rx.latest() is not None and not rx.stale:
            session.video_frame(now)

    def perform(self, session: CommanderSession[Any], effects: list[Effect[Any]],
                now: float) -> None:
        for e in effects:
            if isinstance(e, Mark):
                self.mark(e.stream, e.text, e.t)
            elif isinstance(e, LookAt):
                if self.subject is not None:
                    self.subject.look_at(to_index(e.block), e.t)
            elif isinstance(e, ShowOnset):
                self.gui.set_scene(self._onset_scene(e.trial, e.state))
            elif isinstance(e, Submit):
                seq = self.client.submit(e.command)
                self.perform(session, session.submitted(seq, e.command, now), now)
            elif isinstance(e, StatusChanged):
                if self.on_status is not None:
                    self.on_status(e.status)
            elif isinstance(e, ShowScreen):
                self._show(e)

    def _onset_scene(self, trial: int, state: Any) -> Callable[[float], Any]:
        from telegrasp.commander.gui.compositor import TrialPhase, TrialView
        from telegrasp.commander.gui.runner import Scene

        def at(t: float) -> Scene:
            # runs on the display thread, at the flip time of the onset frame
            self.aloop.call_soon_threadsafe(self.onsets.put_nowait, (trial, t))
            return Scene(state, TrialView(t, TrialPhase.ONSET), None)
        return at

    def _show(self, screen: ShowScreen[Any]) -> None:
        from telegrasp.commander.gui.runner import Scene

        video_status = self.source.status() if self.source is not None else None
        failing = self.rec.failure if self.rec is not None else None  # the session goes on
        shown = "\n".join(line for line in (
            screen.status or video_status, failing and f"recording failed: {failing}") if line)
        scene = Scene(screen.state, screen.view, shown or None)
        if scene != self._last_scene:
            self.gui.set_scene(scene)
            self._last_scene = scene

    # -- the loop ------------------------------------------------------------------------
    async def _off_loop(self, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` on the session's worker thread (one thread: calls stay in order)."""
        if self._worker is None:
            from concurrent.futures import ThreadPoolExecutor

            self._worker = ThreadPoolExecutor(1, thread_name_prefix="commander-session")
            self.closers.append(lambda: self._worker.shutdown(wait=True)
                                if self._worker is not None else None)
        return await self.aloop.run_in_executor(self._worker, fn, *args)

    async def drive(self, session: CommanderSession[Any], stop: asyncio.Event,
                    max_s: float | None) -> None:
        """Run until ``stop``, ``max_s``, the operator's end or the display's."""
        inputs = _Inputs({"eeg": self.eeg, "link": self.client.events, "onsets": self.onsets},
                         stop)
        deadline = float("inf") if max_s is None else self.clock() + max_s
        self.result.ended_by = "stopped"
        try:
            while not stop.is_set():
                now = self.clock()
                if now > deadline:
                    self.result.error = f"time limit of {max_s} s reached"
                    self.result.ended_by = "time_limit"
                    break
                got = inputs.take()
                # Filtering and decoding run on the session's worker thread while this
                # loop keeps the heartbeats and replies going; only this coroutine touches
                # the session, and it waits for the worker, so the session is never used
                # from two threads at once.
                if got["eeg"]:
                    await self._off_loop(self.feed_eeg, session, got["eeg"], now)
                self.intake(session, got, now)
                if got["link"] and self.receiver is not None:  # heartbeat answers came
                    self.receiver.set_clock_offset(self.client.core.clock.offset_s)
                self.perform(session, await self._off_loop(session.handle_timer, now), now)
                if session.finished:
                    self.result.ended_by = "operator_done"
                    break
                if self.gui.error is not None:
                    raise RuntimeError(f"display loop failed: {self.gui.error}")
                if getattr(self.presenters[0], "closed", False):
                    log.info("the display was closed: ending the session")
                    self.result.error = "display closed"
                    self.result.ended_by = "display_closed"
                    break
                wake = min(session.next_deadline(), deadline) - self.clock() + _SLACK_S
                await inputs.wait(min(wake, self.settings.watch_s))
        finally:
            inputs.close()


def _clock_fields(clock: dict[str, Any] | None) -> str:
    """The end marker's record of the executor's clock offset (when one was estimated)."""
    if not clock or clock.get("offset_ms") is None:
        return ""
    return (f" clock_offset_ms={clock['offset_ms']:.3f}"
            f" clock_uncertainty_ms={clock['uncertainty_ms']:.3f}")


def _settings(config: Any, eeg_stale_s: float | None, video_lost_s: float | None
              ) -> LoopSettings:
    given = {k: v for k, v in (("eeg_stale_s", eeg_stale_s), ("video_lost_s", video_lost_s))
             if v is not None}
    base: LoopSettings = getattr(config, "loop", None) or LoopSettings()
    return LoopSettings.model_validate({**base.model_dump(), **given}) if given else base


async def run_commander(
    config: Any,
    key: bytes | None,
    *,
    loop_config: LoopConfig | None = None,
    operator: Operator[Any] | None = None,
    record_dir: Path | None = None,
    stop: asyncio.Event | None = None,
    max_s: float | None = None,
    use_video: bool = True,
    eeg_stale_s: float | None = None,
    video_lost_s: float | None = None,
    clock: Callable[[], float] = time.perf_counter,
    on_status: Callable[[str | None], None] | None = None,
    mode: Mode[Any] | str | None = None,
    display: Any = None,
    labels: RunLabels | None = None,
) -> SessionResult:
    """Run the commander until ``stop`` is set, ``max_s`` has passed or the operator is done.

    Parameters
    ----------
    config : CommanderConfig
        Executor address, network, video, EEG, decoder, GUI, recorder and loop settings.
    key : bytes or None
        The pre-shared HMAC key.
    loop_config : LoopConfig, optional
        Trial timing (default: ``gaze_s`` = the decoder's longest step).
    operator : Operator, optional
        Chooses the gaze before each trial: the in-process virtual subject looks
        there (``eeg.source = "virtual"``), and the choice is published as an
        ``intent`` marker (with any source: a virtual subject outside the
        process, watching the screen, follows it).
    record_dir : Path, optional
        Folder for the run's recording, GUI video and frame log: the next free
        run there (:func:`telegrasp.shared.naming.claim_run`; ``session.xdf``,
        ``gui.mkv`` and ``gui.framelog.csv`` for the first without ``labels``).
    use_video : bool
        Receive and show the executor's video (and require it to be live).
    eeg_stale_s, video_lost_s : float, optional
        No EEG samples, or no fresh video frame, for this long is a lost link, s
        (default: ``config.loop``'s).  There is no polling period any more: the
        shell sleeps until the next input or the session's next deadline.
    clock : callable
        The flip and EEG clock, s (``time.perf_counter``, which is the same
        monotonic clock as ``pylsl.local_clock`` on Linux).
    on_status : callable, optional
        Called with each new status line (None when all is well again).
    mode : Mode or str, optional
        The machine behind the blocks (default: ``config.loop.mode``): ``"substep"``
        (Kim et al. 2023) or ``"select"`` (object selection, Reichert et al. 2015; the
        executor must report markers, else the GUI says so and nothing is sent).
    display : Presenter, optional
        The presenter that paces the display (a vsync window for a person,
        :func:`telegrasp.commander.gui.presenters.make_display_presenter`); default: the
        headless software-vsync pacer.  When it reports ``closed`` (the person
        closed the window or pressed Escape) the session ends.
    labels : RunLabels, optional
        With ``record_dir``: BIDS names, ``sub-…_ses-…_task-…_run-K_eeg.xdf`` etc.

    Returns
    -------
    SessionResult
    """
    from telegrasp.protocol.aio import CommandClient
    from telegrasp.shared.config import parse_host_port

    settings = _settings(config, eeg_stale_s, video_lost_s)
    result = SessionResult(started=clock())
    shell = _Shell(config, key, settings, clock, result)
    shell.on_status = on_status
    chosen = mode if mode is not None else settings.mode
    mode_ = make_mode(chosen, shell.comp.table) if isinstance(chosen, str) else chosen
    timing = loop_config or LoopConfig(gaze_s=config.decoder.steps_s[-1])
    result.mode = mode_.name
    session: CommanderSession[Any] | None = None
    started = False
    try:
        decider = shell.open_eeg()
        if record_dir is not None:
            shell.open_recording(record_dir, labels)
        shell.open_markers()
        lay = shell.comp.layout
        shell.mark("markers", f"session mode={mode_.name} decoder={config.decoder.method} "
                   f"eeg={config.eeg.source} canvas={lay.width}x{lay.height} "
                   f"refresh_hz={config.gui.refresh_hz:g} operator="
                   f"{'simulated' if operator is not None else 'none'}", clock())
        started = True
        host, port = parse_host_port(config.executor)
        shell.client = await CommandClient.connect(host, port, config.network, key)
        if use_video:
            shell.open_video()
        shell.open_gui(display, result.run, mode_.initial_state())
        session = CommanderSession(mode_, decider, timing, settings, operator=operator,
                                   video=use_video, now=clock())
        shell.start_pump()
        await shell.drive(session, stop or asyncio.Event(), max_s)
        result.robot = shell.client.core.state
        result.frames = shell.runner.presented
        result.dropped_frames = shell.presenters[0].dropped_frames
        if shell.recorder is not None:
            result.recorder_dropped_frames = shell.recorder.dropped
    except BaseException:
        result.ended_by = "error"
        raise
    finally:
        result.ended = clock()
        result.video_latency_s = list(shell._video_latencies)
        if shell.client is not None:
            result.heartbeats = shell.client.core.heartbeats
            result.clock_offset = shell.client.core.clock.as_dict()
        if session is not None:
            result.fsm = session.state.fsm
            result.trials, result.commands = session.trials, session.commands
            result.status_seen, result.waited_s = session.status_seen, session.waited_s
        try:
            if started:
                shell.mark("markers", f"end by={result.ended_by or 'error'} trials="
                           f"{len(result.trials)} commands={len(result.commands)} "
                           f"session_s={result.ended - result.started:.1f}"
                           f"{_clock_fields(result.clock_offset)}", result.ended)
        finally:
            if shell.client is not None:
                await shell.client.close()
            shell.close_all()
    return result
