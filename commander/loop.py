"""The trial loop of Kim et al. 2023 §3.2: gaze, decision, command, motion, repeated.

Two layers:

* a pure core, :func:`step`, that takes the loop's state, one input
  (:class:`Tick`, :class:`OnsetShown`, :class:`Decided`, :class:`Replied`) and
  ``now`` and returns the new state and what to do (:class:`BeginTrial`,
  :class:`SendCommand`, :class:`TrialEnded`, :class:`SubstepShown`).  What a
  decision does is the :class:`Mode`'s: the substep mode of
  :mod:`telegrasp.commander.fsm` (:class:`SubstepMode`, the default) or the object
  selection mode of :mod:`telegrasp.commander.select` (:class:`SelectMode`); the core
  only sequences trials and refuses to act while a link is down;
* a thin asyncio shell, :func:`run_commander`, that joins the EEG source, the
  signal buffer and decoder, the FSM, the protocol client, the GUI thread
  (pacing, probe and recorder presenters), the video receiver and the session
  recorder around the core.

One trial
---------
``PrepareTrial`` announces the next trial (the operator looks at a block),
``gaze_shift_s`` later ``BeginTrial`` asks the GUI for its onset; the display thread calls back
with the flip time of its first frame (:class:`OnsetShown`, the flicker phase
is zero there and the time is recorded as the EEG marker).  During the gaze
the shell asks the decoder every ``poll_s``; dynamic stopping may decide
before the longest window ``gaze_s``.  The decision goes through the FSM; a
command it emits is sent at once.  The result is shown for at least
``motion_s`` (the paper's 1 s of motion) and the next trial starts when that
time has passed and the robot has answered the command (a grasp answers after
its automatic ascent, so the loop waits for it).

Modes
-----
A :class:`Mode` is the machine behind the blocks: its state (``LoopState.fsm``),
what a decision and a reply do to it, what the robot's reported state does to
it (the selection mode takes its markers from it; :class:`Tick` and
:class:`Replied` carry it) and whether a trial may begin (the substep mode
waits for the robot's answer; the selection mode keeps running trials while
the robot grasps or places on its own, so its stop block can be chosen).  A
decision is applied only to the screen it was made for: when the mode's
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

import asyncio
import enum
import logging
import queue
import threading
import time
import uuid
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Protocol, Union

import numpy as np
from telegrasp.commander import fsm, select
from telegrasp.commander.fsm import BlockTable, FsmState, Substep
from telegrasp.commander.gui.compositor import TrialPhase, TrialView, state_label, trial_phase
from telegrasp.protocol.commands import Command
from telegrasp.protocol.state import RobotState

log = logging.getLogger(__name__)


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


@dataclass(frozen=True, slots=True)
class LoopState:
    """Everything the loop remembers.

    Attributes
    ----------
    phase : Phase
    fsm : FsmState or SelectState
        The mode's state (the substep machine's by default).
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
        When the command the FSM awaits was sent, s.
    health : Health
        The links as last reported.
    shown : object
        The mode's screen when the current trial was announced (its decision
        applies only to that screen).
    """

    phase: Phase = Phase.WAITING
    fsm: Any = field(default_factory=fsm.initial_state)
    trial: int = 0
    onset: float = 0.0
    since: float = 0.0
    decided: int | None = None
    outcome: str = ""
    motion_until: float = 0.0
    awaiting_since: float = 0.0
    health: Health = field(default_factory=lambda: Health(False, False, False, "not started"))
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
class PrepareTrial:
    """Trial ``trial`` is next, in the substep of ``fsm``: the operator chooses a block now."""

    trial: int
    fsm: FsmState


@dataclass(frozen=True, slots=True)
class BeginTrial:
    """Show trial ``trial``'s onset on the next frame (and report its flip time)."""

    trial: int
    fsm: FsmState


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
    """The FSM changed substep (or the selection mode its screen)."""

    old: Substep | select.Screen
    new: Substep | select.Screen


LoopOutput = Union[PrepareTrial, BeginTrial, SendCommand, TrialEnded, SubstepShown]


@dataclass(frozen=True, slots=True)
class LoopStep:
    """The new state and the outputs of one input, in order."""

    state: LoopState
    outputs: tuple[LoopOutput, ...] = ()


# --------------------------------------------------------------------------
# Modes.


class ModeStep(Protocol):
    """What a mode's transition returns (``fsm.Step``, ``select.Step``)."""

    @property
    def state(self) -> Any: ...

    @property
    def emissions(self) -> tuple[Any, ...]: ...


@dataclass(frozen=True, slots=True)
class _Same:
    state: Any
    emissions: tuple[Any, ...] = ()


class Mode(Protocol):
    """The machine behind the blocks (see the module's "Modes")."""

    @property
    def name(self) -> str:
        """"substep" or "select"."""

    def initial_state(self) -> Any:
        """The state at start."""

    def decide(self, state: Any, decision: fsm.Decision) -> ModeStep:
        """Apply a decoder outcome."""

    def on_reply(self, state: Any, reply: fsm.Reply) -> ModeStep:
        """Apply an executor reply."""

    def observe(self, state: Any, robot: RobotState) -> ModeStep:
        """Take in the robot's reported state."""

    def ready(self, state: Any) -> bool:
        """Whether a new trial may be announced (time aside)."""

    def screen(self, state: Any) -> object:
        """What the blocks mean now: a decision applies only to the screen it was made on."""

    def costly(self, state: Any) -> frozenset[int]:
        """Blocks (1..6) whose action cannot be undone now: they need a surer decision."""


@dataclass(frozen=True)
class SubstepMode:
    """Kim et al. 2023: the substep FSM of :mod:`telegrasp.commander.fsm`, block table ``table``."""

    table: BlockTable = field(default_factory=lambda: fsm.BLOCK_TABLE)
    name: str = "substep"

    def initial_state(self) -> FsmState:
        return fsm.initial_state()

    def decide(self, state: FsmState, decision: fsm.Decision) -> fsm.Step:
        return fsm.decide(state, decision, self.table)

    def on_reply(self, state: FsmState, reply: fsm.Reply) -> fsm.Step:
        return fsm.on_reply(state, reply)

    def observe(self, state: FsmState, robot: RobotState) -> ModeStep:
        return _Same(state)  # the operator reads the robot's state; the FSM does not

    def ready(self, state: FsmState) -> bool:
        return state.awaiting is None  # the robot answered (a grasp after its ascent)

    def screen(self, state: FsmState) -> object:
        return state.substep

    def costly(self, state: FsmState) -> frozenset[int]:
        """Blocks (1..6) whose action cannot be undone now: the release over the box
        substep (a wrong one drops the object wherever the hand is)."""
        return costly_blocks(state, self.table)


def costly_blocks(state: FsmState, table: BlockTable = fsm.BLOCK_TABLE) -> frozenset[int]:
    """The substep mode's blocks whose action cannot be undone in ``state`` (1..6)."""
    if state.substep is not Substep.TO_BOX:
        return frozenset()
    return frozenset(b for b in fsm.BLOCKS
                     if isinstance(fsm.action_for(state.substep, b, table), fsm.ReleaseHeld))


@dataclass(frozen=True)
class SelectMode:
    """Reichert et al. 2015: object selection and autonomous grasps (:mod:`~.select`)."""

    name: str = "select"

    def initial_state(self) -> select.SelectState:
        return select.initial_state()

    def decide(self, state: select.SelectState, decision: fsm.Decision) -> select.Step:
        return select.decide(state, decision)

    def on_reply(self, state: select.SelectState, reply: fsm.Reply) -> select.Step:
        return select.on_reply(state, reply)

    def observe(self, state: select.SelectState, robot: RobotState) -> select.Step:
        return select.observe(state, robot)

    def ready(self, state: select.SelectState) -> bool:
        # trials go on while the robot works on its own: the stop block is offered
        return state.awaiting is None or state.screen in (select.Screen.GRASPING,
                                                          select.Screen.PLACING)

    def screen(self, state: select.SelectState) -> object:
        if state.screen not in (select.Screen.OBJECTS, select.Screen.BOXES):
            # stop and go on keep their blocks while the robot works, whatever the markers
            return state.screen
        return (state.screen, state.page, state.object_slots if state.screen is
                select.Screen.OBJECTS else state.box_slots)

    def costly(self, state: select.SelectState) -> frozenset[int]:
        """The box blocks on the boxes screen: the object put into a wrong box stays there
        (a stop comes too late more often than not: a place takes 5-8 s, a trial 3-4 s)."""
        if state.screen is not select.Screen.BOXES:
            return frozenset()
        return frozenset(b for b in fsm.BLOCKS
                         if isinstance(select.action_for(state, b), select.PickBox))


MODES: dict[str, Callable[[BlockTable], Mode]] = {
    "substep": lambda table: SubstepMode(table),
    "select": lambda table: SelectMode(),
}


def make_mode(name: str, table: BlockTable = fsm.BLOCK_TABLE) -> Mode:
    """The mode called ``name`` ("substep" or "select").

    Raises
    ------
    ValueError
        Naming the unknown mode.
    """
    try:
        return MODES[name](table)
    except KeyError:
        raise ValueError(f"mode {name!r} is not one of {', '.join(MODES)}") from None


# --------------------------------------------------------------------------
# The pure core.


def _prepare(state: LoopState, now: float, mode: Mode) -> LoopStep:
    trial = state.trial + 1
    new = replace(state, phase=Phase.PREPARE, trial=trial, since=now, decided=None, outcome="",
                  shown=mode.screen(state.fsm))
    return LoopStep(new, (PrepareTrial(trial, state.fsm),))


def _begin(state: LoopState, now: float) -> LoopStep:
    new = replace(state, phase=Phase.STARTING, since=now)
    return LoopStep(new, (BeginTrial(state.trial, state.fsm),))


def _fsm_outputs(step: ModeStep) -> tuple[LoopOutput, ...]:
    out: list[LoopOutput] = []
    for e in step.emissions:
        if isinstance(e, (fsm.SubstepChanged, select.ScreenChanged)):
            out.append(SubstepShown(e.old, e.new))
        else:
            out.append(SendCommand(e))
    return tuple(out)


def _ready_for_trial(state: LoopState, now: float, mode: Mode) -> bool:
    return mode.ready(state.fsm) and now >= state.motion_until


def step(state: LoopState, event: LoopInput, now: float, config: LoopConfig,
         table: BlockTable = fsm.BLOCK_TABLE, mode: Mode | None = None) -> LoopStep:
    """Apply one input at time ``now`` (the flip clock, s).

    Parameters
    ----------
    state : LoopState
    event : Tick, OnsetShown, Decided or Replied
    now : float
    config : LoopConfig
    table : mapping
        The FSM's block table (the compositor's, so commands match the arrows).
    mode : Mode, optional
        The machine behind the blocks (default: the substep mode with ``table``).

    Returns
    -------
    LoopStep
    """
    if mode is None:
        mode = SubstepMode(table)
    if isinstance(event, Replied):
        outputs: tuple[LoopOutput, ...] = ()
        ms = state.fsm
        if event.robot is not None:
            seen = mode.observe(ms, event.robot)
            ms, outputs = seen.state, _fsm_outputs(seen)
        answered = mode.on_reply(ms, event.reply)
        return LoopStep(replace(state, fsm=answered.state), outputs + _fsm_outputs(answered))

    if isinstance(event, OnsetShown):
        if state.phase is not Phase.STARTING or event.trial != state.trial:
            return LoopStep(state)  # a trial abandoned while its onset was on the way
        return LoopStep(replace(state, phase=Phase.GAZE, onset=event.t, since=now))

    if isinstance(event, Decided):
        if state.phase is not Phase.GAZE or event.trial != state.trial or not state.health.ok:
            return LoopStep(state)  # abandoned (a link went down): send nothing
        gaze = max(0.0, now - state.onset)
        ended = TrialEnded(event.trial, event.outcome, event.block, gaze, event.reason)
        new = replace(state, phase=Phase.MOTION, since=now, decided=event.block,
                      outcome=event.outcome, motion_until=now + config.motion_s)
        fs: ModeStep
        if state.shown is not None and mode.screen(state.fsm) != state.shown:
            # the robot ended its motion during the trial and the blocks mean something
            # else now: the gaze was for the old screen
            fs = _Same(replace(state.fsm, notice="the screen changed during the trial: "
                                                 "decision dropped"))
        elif event.outcome == "block" and event.block is not None:
            fs = mode.decide(state.fsm, fsm.BlockDecided(event.block))
        elif event.outcome == "no_control":
            fs = mode.decide(state.fsm, fsm.NoControl())
        else:  # a bad signal decides nothing; say why
            fs = _Same(replace(state.fsm, notice=f"no decision: {event.reason}"))
        if fs.state.awaiting is not None and fs.state.awaiting != state.fsm.awaiting:
            new = replace(new, awaiting_since=now)
        return LoopStep(replace(new, fsm=fs.state), (ended, *_fsm_outputs(fs)))

    # Tick
    health = event.health
    state = replace(state, health=health)
    outputs = ()
    if event.robot is not None:
        seen = mode.observe(state.fsm, event.robot)
        if seen.state != state.fsm or seen.emissions:
            state, outputs = replace(state, fsm=seen.state), _fsm_outputs(seen)
    if not health.ok:
        if state.phase is Phase.WAITING:
            return LoopStep(state, outputs)
        return LoopStep(replace(state, phase=Phase.WAITING, since=now, decided=None), outputs)
    if state.fsm.awaiting is not None and now - state.awaiting_since > config.reply_timeout_s:
        # the answer never came (an executor restart lost it): the robot did not report
        # the motion ended, so the FSM treats it as failed and the operator goes on
        done = fsm.CommandDone(state.fsm.awaiting, ok=False, reason="NO_REPLY")
        fs = mode.on_reply(state.fsm, done)
        state, outputs = replace(state, fsm=fs.state), outputs + _fsm_outputs(fs)
    if state.phase is Phase.WAITING:
        if _ready_for_trial(state, now, mode):
            s = _prepare(state, now, mode)
            return LoopStep(s.state, outputs + s.outputs)
        return LoopStep(state, outputs)
    if state.phase is Phase.PREPARE:
        if now >= state.since + config.gaze_shift_s:
            s = _begin(state, now)
            return LoopStep(s.state, outputs + s.outputs)
        return LoopStep(state, outputs)
    if state.phase is Phase.STARTING:
        if now - state.since > config.onset_timeout_s:
            # the onset frame never came: announce the trial again (a new number, so a
            # late onset of this one is ignored)
            s = _prepare(state, now, mode)
            return LoopStep(s.state, outputs + s.outputs)
        return LoopStep(state, outputs)
    if state.phase is Phase.GAZE:
        if now > state.onset + config.gaze_s + config.decide_grace_s:
            ended = TrialEnded(state.trial, "undecided", None, now - state.onset,
                               "no decision in time")
            new = replace(state, phase=Phase.MOTION, since=now, decided=None,
                          outcome="undecided", motion_until=now,
                          fsm=replace(state.fsm, notice="no decision in time"))
            return LoopStep(new, (*outputs, ended))
        return LoopStep(state, outputs)
    # MOTION
    if _ready_for_trial(state, now, mode):
        s = _prepare(state, now, mode)
        return LoopStep(s.state, outputs + s.outputs)
    return LoopStep(state, outputs)


def trial_view(state: LoopState, now: float, config: LoopConfig) -> TrialView:
    """What the GUI's indicator shows for ``state`` at ``now``."""
    if state.phase is Phase.GAZE:
        phase = trial_phase(now - state.onset, config.gaze_s)
        if phase is TrialPhase.RESULT:  # the window is over but the decision is not in
            phase = TrialPhase.GAZE
        return TrialView(state.onset, phase)
    if state.phase is Phase.MOTION:
        return TrialView(state.onset, TrialPhase.RESULT, state.decided)
    return TrialView(state.onset, TrialPhase.IDLE)


def next_deadline(state: LoopState, config: LoopConfig) -> float:
    """The latest time the core needs a :class:`Tick` (inf: only on events)."""
    if state.phase is Phase.GAZE:
        return state.onset + config.gaze_s + config.decide_grace_s
    if state.phase is Phase.MOTION:
        return state.motion_until
    if state.phase is Phase.STARTING:
        return state.since + config.onset_timeout_s
    if state.phase is Phase.PREPARE:
        return state.since + config.gaze_shift_s
    return float("inf")


# --------------------------------------------------------------------------
# The asyncio shell.


class Operator:
    """Who decides where the eyes go (a person, or :class:`~.operator.SimulatedOperator`).

    The shell calls :meth:`choose` when a trial begins and :meth:`observe` when
    it ends; ``finished`` ends the run.
    """

    finished: bool = False

    def choose(self, fsm_state: FsmState, robot: RobotState | None, now: float) -> int | None:
        """The block (1..6) to look at in the trial about to begin, or None for none."""
        return None

    def observe(self, ended: TrialEnded, fsm_state: FsmState, robot: RobotState | None) -> None:
        """A trial ended with ``ended``; ``fsm_state`` is the machine after it."""


@dataclass
class TrialRecord:
    """One trial as the session saw it."""

    trial: int
    onset: float
    substep: str
    intended: int | None
    outcome: str
    decided: int | None
    gaze_s: float


@dataclass
class CommandRecord:
    """One command and how the executor answered it."""

    t: float
    command: str
    answer: str = ""
    t_answer: float | None = None
    done: str = ""
    t_done: float | None = None


@dataclass
class SessionResult:
    """What :func:`run_commander` did, for the summary and the tests."""

    started: float
    ended: float = 0.0
    trials: list[TrialRecord] = field(default_factory=list)
    commands: list[CommandRecord] = field(default_factory=list)
    robot: RobotState | None = None
    fsm: FsmState = field(default_factory=fsm.initial_state)
    waited_s: float = 0.0
    status_seen: list[str] = field(default_factory=list)
    frames: int = 0
    dropped_frames: int = 0
    files: dict[str, str] = field(default_factory=dict)
    error: str | None = None

    @property
    def wrong_decisions(self) -> int:
        """Trials that decided a block other than the one looked at."""
        return sum(1 for t in self.trials
                   if t.intended is not None and t.outcome == "block" and t.decided != t.intended)


class _EEGPump:
    """Reads the EEG source in its own thread (``read`` blocks) and queues the chunks."""

    def __init__(self, source: Any) -> None:
        self.source = source
        self.chunks: queue.Queue[Any] = queue.Queue()
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="eeg-pump", daemon=False)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                chunk = self.source.read(timeout=0.1)
            except Exception as exc:  # the source has stopped for good
                self.error = f"{type(exc).__name__}: {exc}"
                log.error("EEG source stopped: %s", self.error)
                return
            if chunk is not None:
                self.chunks.put(chunk)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()


def _rows(state: RobotState | None) -> list[float]:
    s = state or RobotState()
    return [s.x_mm, s.y_mm, s.z_mm, float(s.grip), float(s.holding), float(s.crushed),
            float(s.busy)]


async def run_commander(
    config: Any,
    key: bytes | None,
    *,
    loop_config: LoopConfig | None = None,
    operator: Operator | None = None,
    record_dir: Path | None = None,
    stop: asyncio.Event | None = None,
    max_s: float | None = None,
    use_video: bool = True,
    poll_s: float = 0.02,
    eeg_stale_s: float = 1.0,
    video_lost_s: float = 1.0,
    clock: Callable[[], float] = time.perf_counter,
    on_status: Callable[[str | None], None] | None = None,
    mode: Mode | str = "substep",
    display: Any = None,
) -> SessionResult:
    """Run the commander until ``stop`` is set, ``max_s`` has passed or the operator is done.

    Parameters
    ----------
    config : CommanderConfig
        Executor address, network, video, EEG, decoder, GUI and recorder settings.
    key : bytes or None
        The pre-shared HMAC key.
    loop_config : LoopConfig, optional
        Trial timing (default: ``gaze_s`` = the decoder's longest step).
    operator : Operator, optional
        Chooses the gaze of a virtual subject (with ``eeg.source = "virtual"``).
    record_dir : Path, optional
        Folder for ``session.xdf``, ``gui.mkv`` and ``gui.framelog.csv``.
    use_video : bool
        Receive and show the executor's video (and require it to be live).
    poll_s : float
        Period of the loop's polling (EEG, replies, decoder), s.
    eeg_stale_s, video_lost_s : float
        No EEG samples, or no fresh video frame, for this long is a lost link, s.
    clock : callable
        The flip and EEG clock, s (``time.perf_counter``, which is the same
        monotonic clock as ``pylsl.local_clock`` on Linux).
    on_status : callable, optional
        Called with each new status line (None when all is well again).
    mode : Mode or str
        The machine behind the blocks: ``"substep"`` (Kim et al. 2023, the
        default) or ``"select"`` (object selection, Reichert et al. 2015; the
        executor must report markers, else the GUI says so and nothing is sent).
    display : Presenter, optional
        The presenter that paces the display (a vsync window for a person,
        :func:`telegrasp.commander.gui.presenters.make_display_presenter`); default: the
        headless software-vsync pacer.  When it reports ``closed`` (the person
        closed the window or pressed Escape) the session ends.

    Returns
    -------
    SessionResult
    """
    from telegrasp.commander.decoding.base import Outcome
    from telegrasp.commander.decoding.config import build_stopper
    from telegrasp.commander.decoding.online import GazeDecider
    from telegrasp.commander.eeg.registry import open_source
    from telegrasp.commander.gui.compositor import Compositor
    from telegrasp.commander.gui.framelog import FrameLogWriter
    from telegrasp.commander.gui.presenters import Presenter, SoftwareVsyncPresenter
    from telegrasp.commander.gui.runner import GuiRunner, Scene, framelog_meta
    from telegrasp.commander.gui.thread import GuiThread
    from telegrasp.commander.signal.online import SignalBuffer
    from telegrasp.protocol.aio import CommandClient
    from telegrasp.protocol.client_core import (
        Acked,
        Completed,
        ExecutorBack,
        ExecutorLost,
        Lost,
        Refused,
    )
    from telegrasp.shared.config import parse_host_port
    from telegrasp.shared.recorder import SessionRecorder, StreamInfo

    aloop = asyncio.get_running_loop()
    stop = stop or asyncio.Event()
    comp = Compositor(config.gui)
    table = comp.table
    mode_ = make_mode(mode, table) if isinstance(mode, str) else mode
    freqs = np.array([b.freq_hz for b in config.gui.blocks.block])
    lc = loop_config or LoopConfig(gaze_s=config.decoder.steps_s[-1])
    result = SessionResult(started=clock())
    closers: list[Callable[[], Any]] = []
    client: Any = None

    def close_all() -> None:
        for fn in reversed(closers):
            try:
                fn()
            except Exception:  # close everything even if one part fails
                log.exception("closing %s failed", fn)

    try:
        # EEG, filters, decoder
        if config.eeg.source == "virtual":
            src = open_source(config.eeg, realtime=True, clock=clock, stimulus=None)
        else:
            src = open_source(config.eeg)
        src.open()
        closers.append(src.close)
        subject = getattr(src, "subject", None)
        buffer = SignalBuffer(src.info, config.eeg.filters, config.eeg.quality,
                              expected_channels=config.eeg.expected_channels,
                              expected_rate=config.eeg.expected_rate_hz)
        stopper = build_stopper(config.decoder, freqs, buffer.rate, src.info.ch_names)
        decider = GazeDecider(buffer, stopper, latency_s=config.decoder.latency_s)

        # session recording
        rec = None
        streams: dict[str, int] = {}
        if record_dir is not None:
            record_dir.mkdir(parents=True, exist_ok=True)
            xdf = record_dir / "session.xdf"
            rec = SessionRecorder(xdf, uuid.uuid4().hex[:16], clock=clock)
            closers.append(rec.close)
            result.files["session"] = str(xdf)
            info = src.info
            streams["eeg"] = rec.add_stream(StreamInfo(
                info.name or "EEG", "EEG", info.n_channels, info.rate, "float32",
                tuple(info.ch_names), "volts", info.source_id))
            streams["markers"] = rec.add_stream(StreamInfo(
                "telegrasp-markers", "Markers", 1, 0.0, "string"))
            streams["commands"] = rec.add_stream(StreamInfo(
                "telegrasp-commands", "Commands", 1, 0.0, "string"))
            streams["robot"] = rec.add_stream(StreamInfo(
                "telegrasp-robot", "RobotState", 7, 0.0, "float32",
                ("x_mm", "y_mm", "z_mm", "grip", "holding", "crushed", "busy"), "mm"))

        def mark(name: str, text: str, t: float) -> None:
            if rec is not None:
                rec.marker(streams[name], text, t)

        # command link
        host, port = parse_host_port(config.executor)
        client = await CommandClient.connect(host, port, config.network, key)

        # video
        receiver = None
        source = None
        if use_video:
            from telegrasp.commander.gui.sources import ReceiverSource
            from telegrasp.commander.video.receiver import VideoReceiver

            receiver = VideoReceiver(
                config.video, config.video.resolve(config.executor), key=key
            )
            receiver.start()
            closers.append(receiver.close)
            source = ReceiverSource(receiver)

        # GUI: software vsync, the virtual subject's eyes, the recording
        presenters: list[Presenter] = [
            display if display is not None else
            SoftwareVsyncPresenter(config.gui.refresh_hz, clock=clock)]
        if display is not None:
            closers.append(display.close)
        if subject is not None:
            from telegrasp.commander.gui.probe import ProbePresenter

            presenters.append(ProbePresenter(config.gui, subject))
        recorder = None
        logw = None
        if record_dir is not None:
            from telegrasp.commander.gui.recorder import RecorderPresenter

            recorder = RecorderPresenter(config.gui, record_dir / "gui.mkv", config.recorder)
            presenters.append(recorder)
            closers.append(recorder.close)
            logw = FrameLogWriter(record_dir / "gui.framelog.csv", framelog_meta(comp, "recorder"))
            closers.append(logw.close)
            result.files["gui_video"] = str(record_dir / "gui.mkv")
            result.files["frame_log"] = str(record_dir / "gui.framelog.csv")
        runner = GuiRunner(comp, presenters, logw, t0=clock() + 0.05)
        state = LoopState(since=clock(), fsm=mode_.initial_state())
        gui = GuiThread(runner, Scene(state.fsm, TrialView(), "starting"), source)
        gui.start()
        closers.append(gui.close)

        pump = _EEGPump(src)
        pump.start()
        closers.append(pump.close)

        onsets: asyncio.Queue[tuple[int, float]] = asyncio.Queue()
        last_chunk = clock()
        last_scene: Scene | None = None
        intended: dict[int, int | None] = {}
        substep_of: dict[int, str] = {}
        sent: dict[int, CommandRecord] = {}
        last_robot_push = -1.0
        waiting_since: float | None = None
        last_status: str | None = "starting"
        video_seen: float | None = None
        connected = False

        def present_onset(trial: int, fs: FsmState, status: str | None) -> Callable[[float], Any]:
            def at(t: float) -> Scene:
                # runs on the display thread, at the flip time of the onset frame
                aloop.call_soon_threadsafe(onsets.put_nowait, (trial, t))
                return Scene(fs, TrialView(t, TrialPhase.ONSET), status)
            return at

        def perform(outputs: tuple[LoopOutput, ...], now: float) -> None:
            for out in outputs:
                if isinstance(out, PrepareTrial):
                    robot = client.core.state
                    choice = operator.choose(out.fsm, robot, now) if operator else None
                    intended[out.trial] = choice
                    substep_of[out.trial] = state_label(out.fsm)
                    if subject is not None:
                        subject.look_at(None if choice is None else choice - 1, now)
                elif isinstance(out, BeginTrial):
                    gui.set_scene(present_onset(out.trial, out.fsm, None))
                elif isinstance(out, SendCommand):
                    seq = client.submit(out.command)
                    sent[seq] = CommandRecord(now, str(out.command))
                    result.commands.append(sent[seq])
                    mark("commands", f"send seq={seq} {out.command}", now)
                    log.info("trial %d: sent %s", state.trial, out.command)
                elif isinstance(out, TrialEnded):
                    if subject is not None:
                        subject.look_at(None, now)  # watch the robot move
                    rec_ = TrialRecord(out.trial, state.onset, substep_of.get(out.trial, ""),
                                       intended.get(out.trial), out.outcome, out.block,
                                       out.gaze_s)
                    result.trials.append(rec_)
                    if operator is not None:
                        operator.observe(out, state.fsm, client.core.state)
                    mark("markers", f"decision trial={out.trial} outcome={out.outcome} "
                         f"block={out.block} intended={rec_.intended} gaze_s={out.gaze_s:.3f}",
                         now)
                    log.info("trial %d (%s): looked at %s, decided %s %s in %.2f s",
                             out.trial, rec_.substep, rec_.intended, out.outcome, out.block,
                             out.gaze_s)
                elif isinstance(out, SubstepShown):
                    mark("markers", f"substep {out.old.value} -> {out.new.value}", now)

        deadline = None if max_s is None else clock() + max_s
        while not stop.is_set():
            now = clock()
            if deadline is not None and now > deadline:
                result.error = f"time limit of {max_s} s reached"
                break
            # EEG
            while True:
                try:
                    chunk = pump.chunks.get_nowait()
                except queue.Empty:
                    break
                buffer.feed(chunk)
                last_chunk = now
                if rec is not None and chunk.n_samples:
                    rec.push(streams["eeg"], chunk.data.T, chunk.timestamps)
            # executor events
            while not client.events.empty():
                ev = client.events.get_nowait()
                reply: fsm.Reply | None = None
                carried: RobotState | None = None
                if isinstance(ev, Acked):
                    r = sent.get(ev.seq)
                    if r is not None:
                        r.answer, r.t_answer = "acked", now
                    mark("commands", f"acked seq={ev.seq} {ev.command} rtt_ms="
                         f"{1000 * ev.rtt_s:.1f}", now)
                elif isinstance(ev, Refused):
                    r = sent.get(ev.seq)
                    if r is not None:
                        r.answer, r.t_answer = f"refused {ev.reason}", now
                    mark("commands", f"refused seq={ev.seq} {ev.command} {ev.reason}", now)
                    reply = fsm.CommandRefused(ev.command, ev.reason)
                    carried = ev.state
                elif isinstance(ev, Completed):
                    r = sent.get(ev.seq)
                    if r is not None:
                        r.done, r.t_done = "ok" if ev.ok else f"failed {ev.reason}", now
                    mark("commands", f"done seq={ev.seq} {ev.command} "
                         f"{'ok' if ev.ok else ev.reason}", now)
                    reply = fsm.CommandDone(ev.command, ev.ok, ev.reason)
                    carried = ev.state
                elif isinstance(ev, Lost):
                    r = sent.get(ev.seq)
                    if r is not None:
                        r.answer, r.t_answer = f"lost {ev.reason}", now
                    mark("commands", f"lost seq={ev.seq} {ev.command} {ev.reason}", now)
                    reply = fsm.CommandDone(ev.command, ok=False, reason="LOST")
                elif isinstance(ev, ExecutorLost):
                    mark("markers", f"executor lost (silent {ev.silent_s:.1f} s)", now)
                elif isinstance(ev, ExecutorBack):
                    mark("markers", f"executor back (restarted={ev.restarted})", now)
                if reply is not None:
                    s = step(state, Replied(reply, carried), now, lc, table, mode_)
                    state = s.state
                    perform(s.outputs, now)
            robot = client.core.state
            if rec is not None and robot is not None and now - last_robot_push >= 0.1:
                rec.push(streams["robot"], [_rows(robot)], [now])
                last_robot_push = now
            # onsets from the display thread
            while not onsets.empty():
                trial, t = onsets.get_nowait()
                s = step(state, OnsetShown(trial, t), now, lc, table, mode_)
                if s.state.phase is Phase.GAZE and state.phase is not Phase.GAZE:
                    mark("markers", f"onset trial={trial} substep={state_label(state.fsm)} "
                         f"intended={intended.get(trial)}", t)
                state = s.state
            # links
            eeg_ok = pump.error is None and now - last_chunk < eeg_stale_s
            eeg_reason = pump.error or (
                "" if eeg_ok else f"no samples for {now - last_chunk:.1f} s")
            # a frame late by a few hundred ms on a busy machine is "stale" (shown in the GUI)
            # but not lost; lost is no new frame for video_lost_s
            if receiver is None or (receiver.latest() is not None and not receiver.stale):
                video_seen = now
            video_ok = receiver is None or (video_seen is not None
                                            and now - video_seen < video_lost_s)
            health = Health(robot is not None and not client.core.lost, video_ok, eeg_ok,
                            eeg_reason, connected)
            connected = connected or health.ok
            s = step(state, Tick(health, robot), now, lc, table, mode_)
            state = s.state
            perform(s.outputs, now)
            # the gaze: ask the decoder
            if state.phase is Phase.GAZE:
                costly = frozenset(b - 1 for b in mode_.costly(state.fsm))
                d = decider.decide(state.onset, now, costly)
                if d.outcome is not Outcome.UNDECIDED:
                    block = None if d.block is None else d.block + 1
                    s = step(state, Decided(state.trial, d.outcome.value, block, d.reason),
                             now, lc, table, mode_)
                    state = s.state
                    perform(s.outputs, now)
            # status
            status = health.status()
            if status is not None:
                if waiting_since is None:
                    waiting_since = now
            elif waiting_since is not None:
                result.waited_s += now - waiting_since
                waiting_since = None
            if status != last_status:
                if status is not None:
                    log.log(logging.WARNING if connected else logging.INFO, "%s", status)
                    result.status_seen.append(status)
                    mark("markers", f"status {status}", now)
                elif last_status is not None:
                    log.info("all links up")
                    mark("markers", "status ok", now)
                last_status = status
                if on_status is not None:
                    on_status(status)
            if state.phase is not Phase.STARTING:
                video_status = source.status() if source is not None else None
                failing = rec.failure if rec is not None else None  # the session goes on
                shown = "\n".join(line for line in (
                    status or video_status, failing and f"recording failed: {failing}") if line)
                scene = Scene(state.fsm, trial_view(state, now, lc), shown or None)
                if scene != last_scene:
                    gui.set_scene(scene)
                    last_scene = scene
            if operator is not None and operator.finished and \
                    state.phase in (Phase.PREPARE, Phase.STARTING):
                break
            if gui.error is not None:
                raise RuntimeError(f"display loop failed: {gui.error}")
            if getattr(presenters[0], "closed", False):
                log.info("the display was closed: ending the session")
                result.error = "display closed"
                break
            await asyncio.sleep(poll_s)
        result.robot = client.core.state
        result.fsm = state.fsm
        result.frames = runner.presented
        result.dropped_frames = presenters[0].dropped_frames
    finally:
        result.ended = clock()
        if client is not None:
            await client.close()
        close_all()
    return result
