"""The presentation shell: compose, present, measure, log — one display frame at a time.

:class:`GuiRunner` is the thin adapter around the pure compositor.  For each
display frame it takes the target flip time, asks the pacing presenter (window
or software vsync, if any) whether a frame started now can still make it
(given the expected compositing time) and otherwise moves the target to the
first flip it can make, so the frame is composed for the time it is shown and
a late frame never carries the phase of a flip it missed (DESIGN §4; the
flips given up are dropped frames).  It asks the caller's scene for what to
show, composes the frame, hands it to the pacing presenter which returns the
real flip time, then to the other presenters (recorder, probe) with that time,
and logs the flip time and the luminance measured from the frame's pixels.

:class:`DemoScript` is a scripted operator for headless demos
(``telegrasp gui-record``): it replays a fixed list of decisions through the
real FSM, five-second trials as in the paper (0.5 s "on", gaze "ing" until 4 s,
then the decided block for 1 s), and answers the grasp and release with a
completion after one trial, so one cycle visits every substep.
"""

from __future__ import annotations

import bisect
import logging
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from telegrasp.commander import fsm
from telegrasp.commander.fsm import BlockDecided, CommandDone, FsmState, NoControl, Substep
from telegrasp.commander.gui.compositor import (
    Compositor,
    ModeState,
    TrialPhase,
    TrialView,
    VideoFrameError,
    state_label,
    trial_phase,
)
from telegrasp.commander.gui.framelog import FrameLogMeta, FrameLogWriter
from telegrasp.commander.gui.layout import measure_luminance
from telegrasp.commander.gui.presenters import Presenter
from telegrasp.commander.gui.sources import FrameSource

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Scene:
    """What the GUI shows at one moment (everything but the video).

    ``state`` is the substep FSM's state or the selection mode's
    (:class:`telegrasp.commander.select.SelectState`).
    """

    state: ModeState
    trial: TrialView
    status: str | None = None


@dataclass(frozen=True, slots=True)
class PresentedFrame:
    """One presented display frame.

    Attributes
    ----------
    index : int
        Display frame number since the start (gaps: dropped frames).
    t_flip : float
        When it was on the screen, s.
    luminance : np.ndarray
        Measured block luminance ``(n_blocks,)``.
    compose_s : float
        Time spent compositing, s (wall clock; 0 when not measured).
    """

    index: int
    t_flip: float
    luminance: np.ndarray
    compose_s: float = 0.0


class ComposeLead:
    """How long composing a frame is expected to take: a high quantile of recent times.

    The 90th percentile of the last ``window`` compositing times, so one slow
    frame does not make the runner give up flips for the next ones.
    """

    def __init__(self, window: int = 32, quantile: float = 0.9) -> None:
        self._times: deque[float] = deque(maxlen=window)
        self.quantile = quantile

    def add(self, seconds: float) -> None:
        """Note one compositing time, s."""
        self._times.append(max(0.0, seconds))

    def estimate(self) -> float:
        """Expected compositing time, s (0 before the first frame)."""
        if not self._times:
            return 0.0
        ordered = sorted(self._times)
        return ordered[int(self.quantile * (len(ordered) - 1))]


def framelog_meta(compositor: Compositor, presenter: str) -> FrameLogMeta:
    """The frame-log header for frames of ``compositor``."""
    cfg = compositor.config
    return FrameLogMeta(
        refresh_hz=cfg.refresh_hz,
        width=cfg.width,
        height=cfg.height,
        freqs_hz=tuple(b.freq_hz for b in cfg.blocks.block),
        phases_deg=tuple(b.phase_deg for b in cfg.blocks.block),
        gamma=cfg.display_gamma,
        presenter=presenter,
    )


class GuiRunner:
    """Drives presenters frame by frame.

    Parameters
    ----------
    compositor : Compositor
    presenters : sequence of Presenter
        At most one that paces; without one, frames are produced in simulated
        time on the exact grid ``t0 + k / refresh_hz``.
    framelog : FrameLogWriter, optional
        Receives every presented frame.
    t0 : float
        Target flip time of the first frame, s.
    timer : callable, optional
        Clock used to measure compositing time, reported as
        :attr:`PresentedFrame.compose_s` (0 without one) and used to predict
        whether the next flip can still be made (``time.perf_counter``
        without one).  It must tick like the pacing presenter's clock.

    Attributes
    ----------
    skipped_flips : int
        Flips given up before composing because the frame could not be ready
        in time (dropped frames).
    late_frames : int
        Frames that missed the flip they were composed for anyway (shown, and
        logged, at the later flip: their luminance is that of the earlier one).
    """

    def __init__(self, compositor: Compositor, presenters: Sequence[Presenter],
                 framelog: FrameLogWriter | None = None, t0: float = 0.0,
                 timer: Callable[[], float] | None = None) -> None:
        pacing = [p for p in presenters if p.paces]
        if len(pacing) > 1:
            raise ValueError(f"at most one pacing presenter, got {[p.name for p in pacing]}")
        self.compositor = compositor
        compositor.prepare()  # every substep's symbols now, not during a frame
        self.pacing = pacing[0] if pacing else None
        self.others = [p for p in presenters if not p.paces]
        self.framelog = framelog
        self.period = 1.0 / compositor.config.refresh_hz
        self.t0 = t0
        self._k = 0
        self._next = t0
        self._timer = timer
        self._lead_timer = timer or time.perf_counter
        self._lead = ComposeLead()
        self._planned: float | None = None
        self.presented = 0
        self.skipped_flips = 0
        self.late_frames = 0
        self.bad_video_frames = 0
        self._good_video: np.ndarray | None = None
        self._warned = False

    @property
    def next_flip(self) -> float:
        """Target flip time of the next frame on the display's grid, s."""
        return self._next

    def plan(self) -> float:
        """The flip time the next frame will be composed for, s.

        :attr:`next_flip`, or, when a frame started now could not be ready by
        then (the loop was held up), the first later flip it can make, as the
        pacing presenter says.  Never earlier than a previous answer for the
        same frame; :meth:`show` asks again just before compositing.
        """
        target = self._next if self._planned is None else self._planned
        if self.pacing is not None:
            target = self.pacing.achievable_flip(target, self._lead.estimate())
        self._planned = target
        return target

    def show(self, video: np.ndarray | None, scene: Scene) -> PresentedFrame:
        """Compose and present the next frame."""
        target = self.plan()
        skipped = max(0, int(round((target - self._next) / self.period)))
        self.skipped_flips += skipped
        k = self._k + skipped
        c0 = self._timer() if self._timer else 0.0
        l0 = self._lead_timer()
        try:
            frame = self.compositor.compose(target, video, scene.state, scene.trial, scene.status)
            self._good_video = video
        except VideoFrameError as exc:
            # A bad frame must not stop the stimulus: keep the last good one.
            if not self._warned:
                log.warning("video frame refused (%s); showing the last good frame", exc)
                self._warned = True
            self.bad_video_frames += 1
            frame = self.compositor.compose(target, self._good_video, scene.state, scene.trial,
                                            scene.status or "bad video frame")
        self._lead.add(self._lead_timer() - l0)
        compose_s = (self._timer() - c0) if self._timer else 0.0
        t_flip = target
        if self.pacing is not None:
            t_flip = self.pacing.present(frame, target, k)
            missed = max(0, int(round((t_flip - target) / self.period)))
            if missed:
                # Composing took longer than expected: it is shown (and logged) when
                # it really was; its pixels are those of the flip it missed.
                self.late_frames += 1
                k += missed
        for p in self.others:
            p.present(frame, t_flip, k)
        lum = measure_luminance(frame, self.compositor.layout, self.compositor.config.display_gamma)
        if self.framelog is not None:
            self.framelog.append(k, t_flip, scene.trial.onset, state_label(scene.state), lum)
        self._k = k + 1
        self._planned = None
        # With a pacing presenter follow the real display; without, stay on the grid.
        self._next = t_flip + self.period if self.pacing is not None else \
            self.t0 + self._k * self.period
        self.presented += 1
        return PresentedFrame(k, t_flip, lum, compose_s)

    def run(self, scene_at: Callable[[float], Scene], source: FrameSource | None,
            n_frames: int, progress: Callable[[int], None] | None = None) -> list[float]:
        """Present until ``n_frames`` display frames have elapsed (or the pacing
        presenter is closed, e.g. its window); returns compose times (s)."""
        times = []
        while self._k < n_frames and not (self.pacing is not None and self.pacing.closed):
            t = self.plan()
            video = source.latest() if source is not None else None
            before = self._k
            shown = self.show(video, scene_at(t))
            times.append(shown.compose_s)
            if progress is not None:
                progress(self._k - before)
        return times


# --------------------------------------------------------------------------
# A scripted operator for demos.

#: One cycle through every substep: move +x, a "no control" trial, +y, next,
#: envelope, next, descend twice, next, grasp at minimum force, (ascent), +x
#: 10 cm, +y 10 cm, release, (release completes).
DEMO_DECISIONS: tuple[int | None, ...] = (3, None, 1, 5, 4, 5, 5, 5, 3, 2, 3, 1, 5)


class DemoScript:
    """A deterministic timeline of FSM states and trials.

    Parameters
    ----------
    decisions : sequence of int or None
        Decided blocks (None: no control), one per trial.
    trial_s : float
        Trial length, s (paper: 4 s gaze + 1 s motion).
    t_start : float
        Onset of the first trial on the flip clock, s.
    table : mapping, optional
        The block table (the compositor's, ``Compositor.table``).
    """

    def __init__(self, decisions: Sequence[int | None] = DEMO_DECISIONS,
                 trial_s: float = 5.0, t_start: float = 0.0,
                 table: fsm.BlockTable = fsm.BLOCK_TABLE) -> None:
        if trial_s < 1.0:
            raise ValueError(f"trial_s must be at least 1 s, got {trial_s}")
        self.trial_s, self.t_start = trial_s, t_start
        self.trials: list[tuple[FsmState, int | None, bool]] = []  # (state, decided, waits)
        state = fsm.initial_state()
        queue = list(decisions)
        while queue or state.substep in (Substep.ASCENDING, Substep.RELEASING):
            if state.substep in (Substep.ASCENDING, Substep.RELEASING):
                # The robot works on its own for one trial, then reports success.
                self.trials.append((state, None, True))
                assert state.awaiting is not None
                state = fsm.on_reply(state, CommandDone(state.awaiting, ok=True)).state
                continue
            block = queue.pop(0)
            self.trials.append((state, block, False))
            decision = NoControl() if block is None else BlockDecided(block)
            state = fsm.decide(state, decision, table).state
        self.cycle_s = len(self.trials) * trial_s
        self._onsets = [k * trial_s for k in range(len(self.trials))]

    @property
    def substeps(self) -> list[Substep]:
        """Substeps in the order the cycle shows them."""
        return [s.substep for s, _, _ in self.trials]

    def scene(self, t: float) -> Scene:
        """What is shown at flip time ``t``."""
        rel = t - self.t_start
        n_cycle = np.floor(rel / self.cycle_s) if rel >= 0 else 0.0
        within = rel - n_cycle * self.cycle_s if rel >= 0 else 0.0
        k = max(0, bisect.bisect_right(self._onsets, within) - 1)
        state, decided, waits = self.trials[k]
        onset = self.t_start + n_cycle * self.cycle_s + self._onsets[k]
        into = t - onset
        # The last second of a trial (a quarter of a short one) shows the result,
        # while the robot moves.
        gaze = self.trial_s - min(1.0, self.trial_s / 4)
        phase = TrialPhase.IDLE if waits else trial_phase(into, gaze)
        trial = TrialView(onset, phase, decided if phase is TrialPhase.RESULT else None)
        return Scene(state, trial)
