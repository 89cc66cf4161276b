"""The calibration session on screen: the hooks of ``run_session`` shown by the GUI.

:class:`CalibrationScreen` shows the session through the commander's own
compositor, runner and display thread (:mod:`telegrasp.commander.gui`): the six
blocks over the live video or a neutral background, steady outside the gaze
periods, with the cue, the feedback and the report question drawn by
:mod:`telegrasp.commander.gui.calibration_view`.

Each hook (:meth:`rest`, :meth:`cue`, :meth:`onset`, :meth:`gaze_end`,
:meth:`feedback`) hands the display thread a scene that waits for its planned
time (``GuiThread.set_scene(..., not_before=...)``), then blocks until the
frame that shows it has been presented, and returns that frame's flip time as
the presenter reported it: the onset is the flip time of the frame on which
the flicker phase restarts, and the session's markers and gaze windows use
it.  Times cross between the flip clock (``time.perf_counter``) and the EEG
clock by a fixed offset (0 for LSL and the virtual subject, whose clocks are
the flip clock; BrainFlow stamps samples with the wall clock).

:meth:`ask` reads a free-selection report from the window's keyboard (``1`` to
``6``, ``0`` = none); :meth:`check` raises :class:`DisplayClosed` once the
window was closed (or Escape pressed), so the session ends there.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

from telegrasp.commander.calibration import FREE
from telegrasp.commander.gui.calibration_view import CalibrationPhase, CalibrationState
from telegrasp.commander.gui.compositor import Compositor, TrialView
from telegrasp.commander.gui.config import GuiConfig
from telegrasp.commander.gui.framelog import FrameLogWriter
from telegrasp.commander.gui.presenters import Presenter
from telegrasp.commander.gui.runner import GuiRunner, PresentedFrame, Scene
from telegrasp.commander.gui.sources import FrameSource
from telegrasp.commander.gui.thread import GuiThread

log = logging.getLogger(__name__)


class DisplayClosed(RuntimeError):
    """The person closed the calibration window (or pressed Escape)."""


@dataclass
class _Waiter:
    """The first presented frame of a scene: set on the display thread."""

    done: threading.Event = field(default_factory=threading.Event)
    planned: float = 0.0
    t_flip: float = 0.0


class CalibrationScreen:
    """The calibration session's display.

    Parameters
    ----------
    gui : GuiConfig
        Canvas, refresh rate and blocks (the commander's ``[commander.gui]``).
    display : Presenter
        The pacing presenter: a window for a person, or the headless software vsync.
    n_trials : int
        Trials in the session (the indicator shows "trial/total").
    others : sequence of Presenter
        Presenters after the display (the virtual subject's probe, a recorder).
    video : FrameSource, optional
        The executor's video under the blocks (None: a neutral background).
    status : callable, optional
        A status line for the screen (a stale video), read at each phase.
    eeg_offset_s : float
        EEG clock minus flip clock, s.
    clock : callable
        The flip clock (the presenters' clock).
    framelog : FrameLogWriter, optional
        Receives every presented frame.
    frame_timeout_s : float
        A scene not shown this long after its time means the display is stuck.
    """

    def __init__(self, gui: GuiConfig, display: Presenter, n_trials: int, *,
                 others: Sequence[Presenter] = (), video: FrameSource | None = None,
                 status: Callable[[], str | None] | None = None, eeg_offset_s: float = 0.0,
                 clock: Callable[[], float] = time.perf_counter,
                 framelog: FrameLogWriter | None = None, frame_timeout_s: float = 2.0) -> None:
        self.gui = gui
        self.display = display
        self.offset = float(eeg_offset_s)
        self.clock = clock
        self.frame_timeout_s = frame_timeout_s
        self._status = status
        self._video = video
        self._base = CalibrationState(n_trials=n_trials, n_blocks=len(gui.blocks.block))
        self._onset = 0.0
        self._armed: _Waiter | None = None
        self.runner = GuiRunner(Compositor(gui, placeholder=None), [display, *others], framelog,
                                t0=clock() + 0.05)
        self.thread = GuiThread(self.runner, Scene(self._base, TrialView(steady=True)), video,
                                on_frame=self._on_frame)
        self.late_onsets = 0

    # -- the display thread ---------------------------------------------------------------
    def start(self) -> None:
        """Start presenting (the "get ready" screen)."""
        self.thread.start()

    def _on_frame(self, shown: PresentedFrame) -> None:
        waiter, self._armed = self._armed, None
        if waiter is not None:
            waiter.t_flip = shown.t_flip
            waiter.done.set()

    def check(self) -> None:
        """Raise when the session cannot go on: the window was closed, the display failed.

        Raises
        ------
        DisplayClosed
            The window was closed or Escape pressed.
        RuntimeError
            The display loop stopped with an error.
        """
        if self.display.closed:
            raise DisplayClosed("the calibration window was closed (or Escape pressed)")
        if self.thread.error is not None:
            raise RuntimeError(f"the display loop failed: {self.thread.error}")
        if not self.thread.running:
            raise RuntimeError("the display loop has stopped")

    def show(self, state: CalibrationState, at: float | None = None,
             onset: bool = False) -> float:
        """Show ``state`` from the frame nearest to ``at`` (EEG clock; None: the next
        frame) and wait for it; returns its flip time on the EEG clock.

        With ``onset`` the flicker phase restarts at that frame.

        Raises
        ------
        DisplayClosed, RuntimeError
            As :meth:`check`; RuntimeError too when no frame came in time.
        """
        waiter = _Waiter()
        status = self._status() if self._status is not None else None

        def scene(t_plan: float) -> Scene:
            # on the display thread, for the frame planned for t_plan
            if onset:
                self._onset = t_plan
            waiter.planned = t_plan
            self._armed = waiter
            return Scene(state, TrialView(self._onset, steady=not state.flickers), status)

        not_before = None if at is None else at - self.offset
        self.thread.set_scene(scene, not_before)
        deadline = self.clock() + max(0.0, (not_before or 0.0) - self.clock()) + \
            self.frame_timeout_s
        while not waiter.done.wait(0.02):
            self.check()
            if self.clock() > deadline:
                raise RuntimeError(f"the display showed no frame for {self.frame_timeout_s} s")
        if onset and abs(waiter.t_flip - waiter.planned) > 0.5 * self.runner.period:
            self.late_onsets += 1
            log.warning("the onset frame was shown %+.1f ms from the flip it was composed for "
                        "(the marker has the time it was shown)",
                        1e3 * (waiter.t_flip - waiter.planned))
        return waiter.t_flip + self.offset

    # -- run_session's hooks (EEG clock) --------------------------------------------------
    def _state(self, phase: CalibrationPhase, target: int = -1, chosen: int | None = None,
               label: int | None = None) -> CalibrationState:
        """The screen of this trial in ``phase`` (blocks 0-based in, 1-based on screen)."""
        return replace(self._base, phase=phase, target=target + 1 if target >= 0 else None,
                       free=target == FREE, chosen=None if chosen is None else chosen + 1,
                       label=None if label is None or label < 0 else label + 1)

    def rest(self, trial: int, t: float) -> float:
        """Trial ``trial`` (0-based) begins: the rest, from the next frame."""
        self._base = replace(self._base, trial=trial + 1)
        return self.show(self._state(CalibrationPhase.REST))

    def cue(self, target: int, t: float) -> float:
        """The cue, from the frame nearest to ``t``."""
        return self.show(self._state(CalibrationPhase.CUE, target), t)

    def onset(self, target: int, t: float) -> float:
        """The gaze: the flicker phase restarts at the frame nearest to ``t``."""
        return self.show(self._state(CalibrationPhase.GAZE, target), t, onset=True)

    def gaze_end(self, target: int, t: float) -> float:
        """The gaze ends: steady blocks from the frame nearest to ``t``."""
        return self.show(self._state(CalibrationPhase.HOLD, target), t)

    def feedback(self, label: int, chosen: int, t: float) -> float:
        """Standard CCA's choice, from the next frame."""
        return self.show(self._state(CalibrationPhase.FEEDBACK, chosen=chosen, label=label))

    @property
    def has_keyboard(self) -> bool:
        """True when the display is a window whose keys can be read."""
        return callable(getattr(self.display, "take_keys", None))

    def ask(self, trial: int, t: float) -> int | None:
        """Free selection: show the question and read the answer from the window's keys.

        Returns the block (0-based), or None for ``0`` (no block).
        """
        take: Callable[[], list[str]] | None = getattr(self.display, "take_keys", None)
        if take is None:
            raise ValueError(f"the {self.display.name} display has no keyboard to answer on")
        take()  # keys pressed before the question are not the answer
        n = self._base.n_blocks
        self.show_report()
        while True:
            self.check()
            for key in take():
                if key.isdigit() and 0 <= int(key) <= n:
                    return None if int(key) == 0 else int(key) - 1
            time.sleep(0.02)

    def show_report(self) -> float:
        """Free selection: the question "which block? press 1-6, 0 = none"."""
        return self.show(self._state(CalibrationPhase.REPORT))

    def finish(self) -> float:
        """The last screen: "calibration complete"."""
        return self.show(self._state(CalibrationPhase.DONE))

    @property
    def frames(self) -> int:
        """Frames presented."""
        return self.runner.presented

    @property
    def dropped_frames(self) -> int:
        """Frames the display missed."""
        return self.display.dropped_frames

    def close(self) -> None:
        """Stop the display thread (an error of its loop is logged, not raised: the
        session's own error, if any, is the one to report)."""
        try:
            self.thread.close()
        except RuntimeError as exc:
            log.error("%s", exc)
