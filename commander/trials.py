"""The trial loop of Kim et al. 2023 §3.2, pure: gaze, decision, command, motion, repeated.

:func:`step` takes the loop's state, one input (:class:`Tick`,
:class:`OnsetShown`, :class:`Decided`, :class:`Replied`), ``now`` and the
:class:`~telegrasp.commander.modes.Mode` and returns the new state and what to
do (:class:`PrepareTrial`, :class:`BeginTrial`, :class:`SendCommand`,
:class:`TrialEnded`, :class:`SubstepShown`).  What a decision does is the
mode's; this module only sequences trials and refuses to act while a link is
down.  It knows no mode: the state of the mode (``LoopState.fsm``) is opaque to
it and generic (``LoopState[S]``).  :class:`~telegrasp.commander.session.CommanderSession`
joins it with the decoder and the link health; see there and ``docs/loop.md``.

One trial
---------
``PrepareTrial`` announces the next trial (the operator looks at a block),
``gaze_shift_s`` later ``BeginTrial`` asks the GUI for its onset; the display
calls back with the flip time of its first frame (:class:`OnsetShown`, the
flicker phase is zero there and the time is recorded as the EEG marker).
During the gaze the decoder is asked as samples arrive; dynamic stopping may
decide before the longest window ``gaze_s``.  The decision goes through the
mode; a command it emits is sent at once.  The result is shown for at least
``motion_s`` (the paper's 1 s of motion) and the next trial starts when that
time has passed and the mode is ready (the substep mode waits for the robot's
answer: a grasp answers after its automatic ascent).

A decision is applied only to the screen it was made for: when the mode's
screen changed during the trial (the grasp ended and the boxes came up) the
decision is dropped and the operator told.

Links
-----
Every :class:`Tick` carries the :class:`Health` of the executor link, the
video and the EEG.  While any is down the loop is ``WAITING``: the GUI says
why, the trial in progress is abandoned (its decision, if one comes, is
dropped) and nothing is sent.  When all are back a new trial begins.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, replace
from typing import Generic, TypeVar, Union

from telegrasp.commander import fsm
from telegrasp.commander.gui.compositor import TrialPhase, TrialView, trial_phase
from telegrasp.commander.modes.base import Mode, ModeStep, ScreenChange
from telegrasp.protocol.commands import Command
from telegrasp.protocol.state import RobotState

S = TypeVar("S")


# --------------------------------------------------------------------------
# Values.


class Phase(enum.Enum):
    """Where the loop is."""

    WAITING = "waiting"  # a link is down (or the loop has not started): nothing is sent
    PREPARE = "prepare"  # the next trial is announced: the operator moves the eyes to a block
    STARTING = "starting"  # a trial was asked for; its onset frame is not shown yet
    GAZE = "gaze"  # the blocks flicker, the decoder watches
    MOTION = "motion"  # the result is shown while the robot moves


@dataclass(frozen=True, slots=True)
class LoopConfig:
    """Timing of the trial loop, seconds.

    Attributes
    ----------
    gaze_s : float
        The longest gaze window (the decoder's last stopping step; paper: 4 s).
    motion_s : float
        The least time the result is shown before the next trial (paper: 1 s).
    decide_grace_s : float
        How long past ``gaze_s`` (plus the visual latency) a decision may take
        to arrive before the trial is given up as undecided.
    reply_timeout_s : float
        How long the loop waits for the executor's answer to a command before
        it reports the command failed (``NO_REPLY``) and goes on.
    onset_timeout_s : float
        How long a requested trial may wait for its onset frame before it is
        asked for again (the display thread stalled).
    gaze_shift_s : float
        Time between the announcement of a trial (the substep's symbols shown,
        the robot at rest) and its onset, in which the operator's eyes move to
        the block (Kim et al. §3.2: the next block is chosen while watching the
        motion, before the next trial begins).  Without it the first part of
        the window sees a response still building up.
    """

    gaze_s: float = 4.0
    motion_s: float = 1.0
    decide_grace_s: float = 1.5
    reply_timeout_s: float = 30.0
    onset_timeout_s: float = 2.0
    gaze_shift_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("gaze_s", "motion_s", "decide_grace_s", "reply_timeout_s",
                     "onset_timeout_s", "gaze_shift_s"):
            value = getattr(self, name)
            bound = "> 0" if name == "gaze_s" else ">= 0"
            if not value >= 0 or (name == "gaze_s" and value <= 0):
                raise ValueError(f"LoopConfig.{name} must be {bound} seconds, got {value!r}")


@dataclass(frozen=True, slots=True)
class Health:
    """Which links work; a reason per broken one.

    ``connected`` is False until every link has been up once: then a missing
    link is "not up yet" rather than "lost".
    """

    executor: bool = True
    video: bool = True
    eeg: bool = True
    eeg_reason: str = ""
    connected: bool = True

    @property
    def ok(self) -> bool:
        return self.executor and self.video and self.eeg

    def status(self) -> str | None:
        """The GUI's status line: what is lost (None when all is well)."""
        word = "lost" if self.connected else "not up yet"
        parts = []
        if not self.executor:
            parts.append(f"executor {word}")
        if not self.video:
            parts.append(f"video {word}")
        if not self.eeg:
            parts.append(f"EEG {word}" + (f" ({self.eeg_reason})" if self.eeg_reason else ""))
        return ("; ".join(parts) + ": waiting, nothing is sent") if parts else None


#: The links before the loop has heard of any.
NOT_STARTED = Health(False, False, False, "not started")


@dataclass(frozen=True, slots=True)
class LoopState(Generic[S]):
    """Everything the loop remembers.

    Attributes
    ----------
    fsm : S
        The mode's state (the substep machine's, the selection machine's).
    phase : Phase
    trial : int
        Number of the current (or last) trial, 0 before the first.
    onset : float
        Onset of the current trial on the flip clock, s (0 before the first).
    since : float
        When the current phase began, s.
    decided : int or None
        The decided block (1..6) of the current trial; None for none.
    outcome : str
        The decoder's outcome of the current trial ("" before it is decided).
    motion_until : float
        The result is shown until then at least, s.
    awaiting_since : float
        When the command the mode awaits was sent, s.
    health : Health
        The links as last reported.
    shown : object
        The mode's screen when the current trial was announced (its decision
        applies only to that screen; None before the first trial).
    """

    fsm: S
    phase: Phase = Phase.WAITING
    trial: int = 0
    onset: float = 0.0
    since: float = 0.0
    decided: int | None = None
    outcome: str = ""
    motion_until: float = 0.0
    awaiting_since: float = 0.0
    health: Health = field(default_factory=lambda: NOT_STARTED)
    shown: object = None


# Inputs.

@dataclass(frozen=True, slots=True)
class Tick:
    """Time passed; ``health`` is the links' state now, ``robot`` the robot's last
    reported state (None: not known, or the mode does not look at it)."""

    health: Health
    robot: RobotState | None = None


@dataclass(frozen=True, slots=True)
class OnsetShown:
    """The first frame of trial ``trial`` was on the screen at ``t`` (flip clock)."""

    trial: int
    t: float


@dataclass(frozen=True, slots=True)
class Decided:
    """The decoder's outcome for trial ``trial``.

    ``outcome`` is one of ``"block"``, ``"no_control"``, ``"signal_bad"``;
    ``block`` (1..6) only with ``"block"``; ``reason`` explains a bad signal.
    """

    trial: int
    outcome: str
    block: int | None = None
    reason: str = ""


@dataclass(frozen=True, slots=True)
class Replied:
    """The executor answered a command (or it was lost: ``CommandDone(ok=False, 'LOST')``).

    ``robot`` is the state the answer carried (None for a lost one)."""

    reply: fsm.Reply
    robot: RobotState | None = None


LoopInput = Union[Tick, OnsetShown, Decided, Replied]


# Outputs.

@dataclass(frozen=True, slots=True)
class PrepareTrial(Generic[S]):
    """Trial ``trial`` is next, with the mode in ``fsm``: the operator chooses a block now."""

    trial: int
    fsm: S


@dataclass(frozen=True, slots=True)
class BeginTrial(Generic[S]):
    """Show trial ``trial``'s onset on the next frame (and report its flip time)."""

    trial: int
    fsm: S


@dataclass(frozen=True, slots=True)
class SendCommand:
    """Send ``command`` to the executor now."""

    command: Command


@dataclass(frozen=True, slots=True)
class TrialEnded:
    """Trial ``trial`` was decided (``block`` None: nothing chosen) after ``gaze_s``."""

    trial: int
    outcome: str
    block: int | None
    gaze_s: float
    reason: str = ""


@dataclass(frozen=True, slots=True)
class SubstepShown:
    """The mode changed what it shows: the FSM its substep, the selection mode its screen."""

    old: enum.Enum
    new: enum.Enum


LoopOutput = Union[PrepareTrial[S], BeginTrial[S], SendCommand, TrialEnded, SubstepShown]


@dataclass(frozen=True, slots=True)
class LoopStep(Generic[S]):
    """The new state and the outputs of one input, in order."""

    state: LoopState[S]
    outputs: tuple[LoopOutput[S], ...] = ()


# --------------------------------------------------------------------------
# The step.


def _prepare(state: LoopState[S], now: float, mode: Mode[S]) -> LoopStep[S]:
    trial = state.trial + 1
    new = replace(state, phase=Phase.PREPARE, trial=trial, since=now, decided=None, outcome="",
                  shown=mode.screen(state.fsm))
    return LoopStep(new, (PrepareTrial(trial, state.fsm),))


def _begin(state: LoopState[S], now: float) -> LoopStep[S]:
    new = replace(state, phase=Phase.STARTING, since=now)
    return LoopStep(new, (BeginTrial(state.trial, state.fsm),))


def _outputs(step: ModeStep[S]) -> tuple[LoopOutput[S], ...]:
    return tuple(SubstepShown(e.old, e.new) if isinstance(e, ScreenChange) else SendCommand(e)
                 for e in step.emissions)


def _ready_for_trial(state: LoopState[S], now: float, mode: Mode[S]) -> bool:
    return mode.ready(state.fsm) and now >= state.motion_until


def step(state: LoopState[S], event: LoopInput, now: float, config: LoopConfig,
         mode: Mode[S]) -> LoopStep[S]:
    """Apply one input at time ``now`` (the flip clock, s).

    Parameters
    ----------
    state : LoopState
    event : Tick, OnsetShown, Decided or Replied
    now : float
    config : LoopConfig
    mode : Mode
        The machine behind the blocks (its state is ``state.fsm``).

    Returns
    -------
    LoopStep
    """
    if isinstance(event, Replied):
        return _replied(state, event, mode)
    if isinstance(event, OnsetShown):
        if state.phase is not Phase.STARTING or event.trial != state.trial:
            return LoopStep(state)  # a trial abandoned while its onset was on the way
        return LoopStep(replace(state, phase=Phase.GAZE, onset=event.t, since=now))
    if isinstance(event, Decided):
        return _decided(state, event, now, config, mode)
    return _tick(state, event, now, config, mode)


def _replied(state: LoopState[S], event: Replied, mode: Mode[S]) -> LoopStep[S]:
    outputs: tuple[LoopOutput[S], ...] = ()
    ms = state.fsm
    if event.robot is not None:
        seen = mode.observe(ms, event.robot)
        ms, outputs = seen.state, _outputs(seen)
    answered = mode.on_reply(ms, event.reply)
    return LoopStep(replace(state, fsm=answered.state), outputs + _outputs(answered))


def _decided(state: LoopState[S], event: Decided, now: float, config: LoopConfig,
             mode: Mode[S]) -> LoopStep[S]:
    if state.phase is not Phase.GAZE or event.trial != state.trial or not state.health.ok:
        return LoopStep(state)  # abandoned (a link went down): send nothing
    gaze = max(0.0, now - state.onset)
    ended = TrialEnded(event.trial, event.outcome, event.block, gaze, event.reason)
    new = replace(state, phase=Phase.MOTION, since=now, decided=event.block,
                  outcome=event.outcome, motion_until=now + config.motion_s)
    fs: ModeStep[S]
    if state.shown is not None and mode.screen(state.fsm) != state.shown:
        # the robot ended its motion during the trial and the blocks mean something
        # else now: the gaze was for the old screen
        fs = ModeStep(mode.noted(state.fsm, "the screen changed during the trial: "
                                            "decision dropped"))
    elif event.outcome == "block" and event.block is not None:
        fs = mode.decide(state.fsm, fsm.BlockDecided(event.block))
    elif event.outcome == "no_control":
        fs = mode.decide(state.fsm, fsm.NoControl())
    else:  # a bad signal decides nothing; say why
        fs = ModeStep(mode.noted(state.fsm, f"no decision: {event.reason}"))
    awaiting = mode.awaiting(fs.state)
    if awaiting is not None and awaiting != mode.awaiting(state.fsm):
        new = replace(new, awaiting_since=now)
    return LoopStep(replace(new, fsm=fs.state), (ended, *_outputs(fs)))


def _tick(state: LoopState[S], event: Tick, now: float, config: LoopConfig,
          mode: Mode[S]) -> LoopStep[S]:
    health = event.health
    state = replace(state, health=health)
    outputs: tuple[LoopOutput[S], ...] = ()
    if event.robot is not None:
        seen = mode.observe(state.fsm, event.robot)
        if seen.state != state.fsm or seen.emissions:
            state, outputs = replace(state, fsm=seen.state), _outputs(seen)
    if not health.ok:
        if state.phase is Phase.WAITING:
            return LoopStep(state, outputs)
        return LoopStep(replace(state, phase=Phase.WAITING, since=now, decided=None), outputs)
    awaited = mode.awaiting(state.fsm)
    if awaited is not None and now - state.awaiting_since > config.reply_timeout_s:
        # the answer never came (an executor restart lost it): the robot did not report
        # the motion ended, so the mode treats it as failed and the operator goes on
        fs = mode.on_reply(state.fsm, fsm.CommandDone(awaited, ok=False, reason="NO_REPLY"))
        state, outputs = replace(state, fsm=fs.state), outputs + _outputs(fs)
    s = _timed(state, now, config, mode)
    return LoopStep(s.state, outputs + s.outputs)


def _timed(state: LoopState[S], now: float, config: LoopConfig, mode: Mode[S]) -> LoopStep[S]:
    """What time alone does to ``state`` (the links are up)."""
    if state.phase in (Phase.WAITING, Phase.MOTION):
        return _prepare(state, now, mode) if _ready_for_trial(state, now, mode) \
            else LoopStep(state)
    if state.phase is Phase.PREPARE:
        return _begin(state, now) if now >= state.since + config.gaze_shift_s \
            else LoopStep(state)
    if state.phase is Phase.STARTING:
        if now - state.since > config.onset_timeout_s:
            # the onset frame never came: announce the trial again (a new number, so a
            # late onset of this one is ignored)
            return _prepare(state, now, mode)
        return LoopStep(state)
    # GAZE
    if now > state.onset + config.gaze_s + config.decide_grace_s:
        ended = TrialEnded(state.trial, "undecided", None, now - state.onset,
                           "no decision in time")
        new = replace(state, phase=Phase.MOTION, since=now, decided=None,
                      outcome="undecided", motion_until=now,
                      fsm=mode.noted(state.fsm, "no decision in time"))
        return LoopStep(new, (ended,))
    return LoopStep(state)


def trial_view(state: LoopState[S], now: float, config: LoopConfig) -> TrialView:
    """What the GUI's indicator shows for ``state`` at ``now``."""
    if state.phase is Phase.GAZE:
        phase = trial_phase(now - state.onset, config.gaze_s)
        if phase is TrialPhase.RESULT:  # the window is over but the decision is not in
            phase = TrialPhase.GAZE
        return TrialView(state.onset, phase)
    if state.phase is Phase.MOTION:
        return TrialView(state.onset, TrialPhase.RESULT, state.decided)
    return TrialView(state.onset, TrialPhase.IDLE)


def next_deadline(state: LoopState[S], config: LoopConfig) -> float:
    """The time at which the phase's own deadline falls, s (inf: none; it may lie in the
    past when the phase waits for something else too, the robot's answer say)."""
    if state.phase is Phase.GAZE:
        return state.onset + config.gaze_s + config.decide_grace_s
    if state.phase is Phase.MOTION:
        return state.motion_until
    if state.phase is Phase.STARTING:
        return state.since + config.onset_timeout_s
    if state.phase is Phase.PREPARE:
        return state.since + config.gaze_shift_s
    return float("inf")
