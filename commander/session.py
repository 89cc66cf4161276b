"""One commander session, sans-IO: inputs and ``now`` in, effects out.

:class:`CommanderSession` is the trial loop's logic, once: the live asyncio
shell (:func:`telegrasp.commander.loop.run_commander`) and the lab's lockstep
simulation (:class:`telegrasp.lab.taskbench.SimulatedSession`) both drive it.
It holds the signal buffer and decoder (:class:`GazeDecider`, with the
quality checks and dynamic stopping), the health of the links (EEG stale,
video lost, executor lost), the trial loop (:func:`telegrasp.commander.trials.step`)
and the mode behind it, the operator who chooses the gaze (a person gives no
such input; a simulated one does), and the records of trials and commands.
It reads no clock, opens nothing and never blocks.

Inputs (methods; each takes ``now``, on the session's clock, s):

* :meth:`receive_eeg` — a chunk of samples; :meth:`eeg_failed` — the source stopped;
* :meth:`handle_link_event` — an event of the command link
  (:mod:`telegrasp.protocol.client_core`: acknowledged, refused, completed, lost,
  executor lost and back, and the robot state of a heartbeat answer);
* :meth:`video_frame` — a fresh video frame was received;
* :meth:`frame_shown` — a trial's onset frame was on the screen at ``t_flip``;
* :meth:`submitted` — a command the session asked for was handed to the link as ``seq``;
* :meth:`handle_timer` — time passed: the health, the loop's timers and the decoder.
  Call it at :meth:`next_deadline` and after every batch of the inputs above
  (the decoder is asked there, once per batch of samples).

The methods that can cause something return the effects, in order, for the
caller to perform: :class:`LookAt`, :class:`ShowOnset`, :class:`Submit`,
:class:`Mark`, :class:`TrialDone`, :class:`StatusChanged`, :class:`ShowScreen`.
Performing one may produce more input (a submitted command's sequence
number, an onset's flip time, a refusal): feed it back at once.

Safety, as in the loop: nothing is sent while any link is down or from a
trial abandoned when one went down, nor from a window that failed a quality
check (the decoder then says ``signal_bad`` and the trial decides nothing); a
refused command is final (the mode is told, nothing is resent).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Generic, TypeVar, Union

from telegrasp.commander import fsm
from telegrasp.commander.blocks import to_block, to_index
from telegrasp.commander.config import LoopSettings
from telegrasp.commander.decoding.base import Outcome
from telegrasp.commander.decoding.online import GazeDecider
from telegrasp.commander.eeg.base import Chunk
from telegrasp.commander.gui.compositor import ONSET_CAPTION_S, TrialView
from telegrasp.commander.modes.base import Mode
from telegrasp.commander.trials import (
    BeginTrial,
    Decided,
    Health,
    LoopConfig,
    LoopInput,
    LoopOutput,
    LoopState,
    OnsetShown,
    Phase,
    PrepareTrial,
    Replied,
    SendCommand,
    SubstepShown,
    Tick,
    TrialEnded,
    next_deadline,
    step,
    trial_view,
)
from telegrasp.protocol.client_core import (
    Acked,
    Completed,
    Event,
    ExecutorBack,
    ExecutorLost,
    Lost,
    Refused,
    StateUpdate,
)
from telegrasp.protocol.commands import Command
from telegrasp.protocol.state import RobotState

log = logging.getLogger(__name__)

S = TypeVar("S")


class Operator(Generic[S]):
    """Who decides where the eyes go (a person, or :class:`~.operator.SimulatedOperator`).

    The session calls :meth:`choose` when a trial is announced and :meth:`observe`
    when it ends; ``finished`` ends the session between trials.
    """

    finished: bool = False

    def choose(self, fsm_state: S, robot: RobotState | None, now: float) -> int | None:
        """The block (1..6) to look at in the trial about to begin, or None for none."""
        return None

    def observe(self, ended: TrialEnded, fsm_state: S, robot: RobotState | None) -> None:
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
    #: When the decoder decided and where the window it decided on ended (onset +
    #: latency + window length), s on the session's clock; None without a decision.
    decided_at: float | None = None
    window_end: float | None = None


@dataclass
class CommandRecord:
    """One command and how the executor answered it."""

    t: float
    command: str
    answer: str = ""
    t_answer: float | None = None
    done: str = ""
    t_done: float | None = None


# --------------------------------------------------------------------------
# Effects.


@dataclass(frozen=True, slots=True)
class LookAt:
    """The operator's eyes go to ``block`` (1..6; None: away, to the robot) at ``t``."""

    block: int | None
    t: float


@dataclass(frozen=True, slots=True)
class ShowOnset(Generic[S]):
    """Show trial ``trial``'s onset on the next frame; report its flip time to
    :meth:`CommanderSession.frame_shown`.  ``intended`` is the block the operator looks at."""

    trial: int
    state: S
    intended: int | None


@dataclass(frozen=True, slots=True)
class Submit:
    """Hand ``command`` to the command link now; report its sequence number to
    :meth:`CommanderSession.submitted`."""

    command: Command


@dataclass(frozen=True, slots=True)
class Mark:
    """Write ``text`` at ``t`` to the session recording's ``stream``
    (``"markers"`` or ``"commands"``)."""

    stream: str
    text: str
    t: float


@dataclass(frozen=True, slots=True)
class TrialDone:
    """A trial ended (its record is in :attr:`CommanderSession.trials` too)."""

    ended: TrialEnded
    record: TrialRecord


@dataclass(frozen=True, slots=True)
class StatusChanged:
    """The links' status line changed (None: every link is up)."""

    status: str | None


@dataclass(frozen=True, slots=True)
class ShowScreen(Generic[S]):
    """What the GUI shows outside a trial's start: the mode's state, the trial
    indicator and the links' status line (the caller adds its own lines, the
    video's and the recorder's, and shows it when it differs from what is shown)."""

    state: S
    view: TrialView
    status: str | None


Effect = Union[LookAt, ShowOnset[S], Submit, Mark, TrialDone, StatusChanged, ShowScreen[S]]


# --------------------------------------------------------------------------
# The session.


class CommanderSession(Generic[S]):
    """The trial loop with its decoder, link health, operator and records (see the module).

    Parameters
    ----------
    mode : Mode
        The machine behind the blocks.
    decider : GazeDecider
        The signal buffer (``decider.buffer``) and the decoder with its stopping rule.
    timing : LoopConfig
        The trial timing.
    settings : LoopSettings
        When the EEG and the video count as lost (``mode`` there is the caller's).
    operator : Operator, optional
        Chooses the gaze of a virtual subject before each trial.
    video : bool
        Whether the session needs the video (else it is never lost).
    initial : S, optional
        The mode's state at start (default: ``mode.initial_state()``).
    now : float
        The time the session starts, s: the EEG counts as stale from here.
    """

    def __init__(self, mode: Mode[S], decider: GazeDecider, timing: LoopConfig,
                 settings: LoopSettings | None = None, *, operator: Operator[S] | None = None,
                 video: bool = False, initial: S | None = None, now: float = 0.0) -> None:
        self.mode = mode
        self.decider = decider
        self.timing = timing
        self.settings = settings or LoopSettings()
        self.operator = operator
        self.video = video
        start = initial if initial is not None else mode.initial_state()
        self.state: LoopState[S] = LoopState(start, since=now)
        #: The robot's state as last reported (None before the executor answered).
        self.robot: RobotState | None = None
        self.trials: list[TrialRecord] = []
        self.commands: list[CommandRecord] = []
        self.status_seen: list[str] = []
        #: Time spent with a link down, s (up to the last time all came back).
        self.waited_s = 0.0
        self._now = now
        self._last_chunk = now
        self._eeg_error: str | None = None
        self._lost = False
        self._video_seen: float | None = None
        self._connected = False
        self._intended: dict[int, int | None] = {}
        self._label: dict[int, str] = {}
        self._sent: dict[int, CommandRecord] = {}
        self._last_status: str | None = "starting"
        self._waiting_since: float | None = None
        self._links_up = {"eeg": True, "video": True}  # as last marked, once connected
        self._decided: dict[int, tuple[float, float]] = {}  # trial -> (when, window end)

    # -- what the caller reads --------------------------------------------------------
    @property
    def finished(self) -> bool:
        """The operator is done and no trial is under way: the session may end."""
        return self.operator is not None and self.operator.finished and \
            self.state.phase in (Phase.PREPARE, Phase.STARTING)

    @property
    def wrong_decisions(self) -> int:
        """Trials that decided a block other than the one looked at."""
        return sum(1 for t in self.trials
                   if t.intended is not None and t.outcome == "block" and t.decided != t.intended)

    def next_deadline(self) -> float:
        """When :meth:`handle_timer` must be called at the latest, s (inf: on inputs only)."""
        st, tm = self.state, self.timing
        times = [next_deadline(st, tm), st.motion_until]
        if self.mode.awaiting(st.fsm) is not None:
            times.append(st.awaiting_since + tm.reply_timeout_s)
        if self._eeg_error is None:
            times.append(self._last_chunk + self.settings.eeg_stale_s)
        if self.video and self._video_seen is not None:
            times.append(self._video_seen + self.settings.video_lost_s)
        if st.phase is Phase.GAZE:
            times.append(st.onset + min(ONSET_CAPTION_S, tm.gaze_s))  # the indicator moves on
        return min((t for t in times if t > self._now), default=float("inf"))

    # -- inputs -----------------------------------------------------------------------
    def receive_eeg(self, chunk: Chunk, now: float) -> None:
        """Samples arrived (filtered and judged at once; decoded at :meth:`handle_timer`).

        Raises
        ------
        StreamMismatch
            When the stream's rate or montage is not the configured one.
        """
        self._now = now
        self.decider.buffer.feed(chunk)
        self._last_chunk = now

    def eeg_failed(self, reason: str, now: float) -> None:
        """The EEG source stopped for good (``reason`` is shown)."""
        self._now = now
        self._eeg_error = reason

    def video_frame(self, now: float) -> None:
        """A fresh video frame was received."""
        self._now = now
        self._video_seen = now

    def frame_shown(self, trial: int, t_flip: float, now: float) -> list[Effect[S]]:
        """Trial ``trial``'s onset frame was on the screen at ``t_flip`` (the flip clock)."""
        self._now = now
        before = self.state
        effects = self._apply(OnsetShown(trial, t_flip), now)
        if self.state.phase is Phase.GAZE and before.phase is not Phase.GAZE:
            effects.insert(0, Mark("markers", f"onset trial={trial} substep="
                                   f"{self.mode.label(before.fsm)} intended="
                                   f"{self._intended.get(trial)}", t_flip))
        return effects

    def submitted(self, seq: int, command: Command, now: float) -> list[Effect[S]]:
        """The link took ``command`` (of a :class:`Submit`) as sequence number ``seq``."""
        self._now = now
        record = CommandRecord(now, str(command))
        self._sent[seq] = record
        self.commands.append(record)
        log.info("trial %d: sent %s", self.state.trial, command)
        return [Mark("commands", f"send seq={seq} {command}", now)]

    def handle_link_event(self, ev: Event, now: float) -> list[Effect[S]]:
        """An event of the command link (:mod:`telegrasp.protocol.client_core`)."""
        self._now = now
        if isinstance(ev, StateUpdate):
            self.robot = ev.state
            return []
        if isinstance(ev, ExecutorLost):
            self._lost = True
            return [Mark("markers", f"link_lost link=executor silent_s={ev.silent_s:.1f}", now)]
        if isinstance(ev, ExecutorBack):
            self._lost = False
            return [Mark("markers", f"link_back link=executor restarted={ev.restarted}", now)]
        return self._answered(ev, now)

    def handle_timer(self, now: float) -> list[Effect[S]]:
        """Time passed (and inputs came): the links' health, the loop's timers, the decoder."""
        self._now = now
        health = self._health(now)
        self._connected = self._connected or health.ok
        effects = self._apply(Tick(health, self.robot), now)
        if self.state.phase is Phase.GAZE:
            effects += self._ask_decoder(now)
        effects += self._status(health.status(), now)
        effects += self._link_marks(health, now)
        if self.state.phase is not Phase.STARTING:  # the onset's own scene is on its way
            effects.append(ShowScreen(self.state.fsm, trial_view(self.state, now, self.timing),
                                      health.status()))
        return effects

    # -- internals --------------------------------------------------------------------
    def _health(self, now: float) -> Health:
        eeg_ok = self._eeg_error is None and now - self._last_chunk < self.settings.eeg_stale_s
        eeg_reason = self._eeg_error or (
            "" if eeg_ok else f"no samples for {now - self._last_chunk:.1f} s")
        # a frame late by a few hundred ms on a busy machine is "stale" (the GUI shows it)
        # but not lost; lost is no fresh frame for video_lost_s
        video_ok = not self.video or (self._video_seen is not None
                                      and now - self._video_seen < self.settings.video_lost_s)
        return Health(self.robot is not None and not self._lost, video_ok, eeg_ok, eeg_reason,
                      self._connected)

    def _answered(self, ev: Acked | Refused | Completed | Lost, now: float) -> list[Effect[S]]:
        """A command's answer: its record, its marker and, but for an ack, the mode's reply."""
        record = self._sent.get(ev.seq)
        reply: fsm.Reply
        carried: RobotState | None = None
        if isinstance(ev, Acked):
            self.robot = ev.state
            if record is not None:
                record.answer, record.t_answer = "acked", now
            return [Mark("commands", f"acked seq={ev.seq} {ev.command} rtt_ms="
                         f"{1000 * ev.rtt_s:.1f}", now)]
        if isinstance(ev, Refused):
            self.robot = carried = ev.state
            if record is not None:
                record.answer, record.t_answer = f"refused {ev.reason}", now
            mark = Mark("commands", f"refused seq={ev.seq} {ev.command} {ev.reason}", now)
            reply = fsm.CommandRefused(ev.command, ev.reason)
        elif isinstance(ev, Completed):
            self.robot = carried = ev.state
            if record is not None:
                record.done, record.t_done = "ok" if ev.ok else f"failed {ev.reason}", now
            mark = Mark("commands", f"done seq={ev.seq} {ev.command} "
                        f"{'ok' if ev.ok else ev.reason}", now)
            reply = fsm.CommandDone(ev.command, ev.ok, ev.reason)
        else:  # Lost: the command never got an answer
            if record is not None:
                record.answer, record.t_answer = f"lost {ev.reason}", now
            mark = Mark("commands", f"lost seq={ev.seq} {ev.command} {ev.reason}", now)
            reply = fsm.CommandDone(ev.command, ok=False, reason="LOST")
        return [mark, *self._apply(Replied(reply, carried), now)]

    def _ask_decoder(self, now: float) -> list[Effect[S]]:
        st = self.state
        costly = frozenset(to_index(b) for b in self.mode.costly(st.fsm))
        d = self.decider.decide(st.onset, now, costly)
        if d.outcome is Outcome.UNDECIDED:
            return []
        self._decided[st.trial] = (now, st.onset + self.decider.latency_s + d.window_s)
        return self._apply(Decided(st.trial, d.outcome.value, to_block(d.block), d.reason),
                           now)

    def _apply(self, event: LoopInput, now: float) -> list[Effect[S]]:
        s = step(self.state, event, now, self.timing, self.mode)
        self.state = s.state
        effects: list[Effect[S]] = []
        for out in s.outputs:
            effects += self._perform(out, now)
        return effects

    def _perform(self, out: LoopOutput[S], now: float) -> list[Effect[S]]:
        """The effects of one output of the loop (the operator is asked here)."""
        if isinstance(out, PrepareTrial):
            choice = self.operator.choose(out.fsm, self.robot, now) if self.operator else None
            self._intended[out.trial] = choice
            self._label[out.trial] = self.mode.label(out.fsm)
            return [LookAt(choice, now), *self._intent(out.trial, choice, now)]
        if isinstance(out, BeginTrial):
            return [ShowOnset(out.trial, out.fsm, self._intended.get(out.trial))]
        if isinstance(out, SendCommand):
            return [Submit(out.command)]
        if isinstance(out, SubstepShown):
            return [Mark("markers", f"substep {out.old.value} -> {out.new.value}", now)]
        return self._ended(out, now)

    def _ended(self, out: TrialEnded, now: float) -> list[Effect[S]]:
        decided_at, window_end = self._decided.pop(out.trial, (None, None))
        record = TrialRecord(out.trial, self.state.onset, self._label.get(out.trial, ""),
                             self._intended.get(out.trial), out.outcome, out.block, out.gaze_s,
                             decided_at, window_end)
        self.trials.append(record)
        if self.operator is not None:
            self.operator.observe(out, self.state.fsm, self.robot)
        log.info("trial %d (%s): looked at %s, decided %s %s in %.2f s", out.trial,
                 record.substep, record.intended, out.outcome, out.block, out.gaze_s)
        return [LookAt(None, now),  # watch the robot move
                *self._intent(out.trial, None, now),
                TrialDone(out, record),
                Mark("markers", f"decision trial={out.trial} outcome={out.outcome} "
                     f"block={out.block} intended={record.intended} gaze_s={out.gaze_s:.3f}",
                     now)]

    def _intent(self, trial: int, block: int | None, now: float) -> list[Effect[S]]:
        """The simulated operator's intention as a marker (none without an operator)."""
        if self.operator is None:
            return []
        return [Mark("markers", f"intent trial={trial} block="
                     f"{'none' if block is None else block}", now)]

    def _link_marks(self, health: Health, now: float) -> list[Effect[S]]:
        """``link_lost`` / ``link_back`` markers for the EEG and the video (the
        executor's come with its link events), once every link has been up."""
        if not health.connected:
            return []
        marks: list[Effect[S]] = []
        for link, up, seen in (("eeg", health.eeg, self._last_chunk),
                               ("video", health.video, self._video_seen)):
            if up == self._links_up[link]:
                continue
            self._links_up[link] = up
            if up:
                marks.append(Mark("markers", f"link_back link={link} restarted=False", now))
            else:
                silent = now - seen if seen is not None else float("nan")
                marks.append(Mark("markers", f"link_lost link={link} silent_s={silent:.1f}",
                                  now))
        return marks

    def _status(self, status: str | None, now: float) -> list[Effect[S]]:
        if status is not None:
            if self._waiting_since is None:
                self._waiting_since = now
        elif self._waiting_since is not None:
            self.waited_s += now - self._waiting_since
            self._waiting_since = None
        if status == self._last_status:
            return []
        effects: list[Effect[S]] = [StatusChanged(status)]
        if status is not None:
            log.log(logging.WARNING if self._connected else logging.INFO, "%s", status)
            self.status_seen.append(status)
            effects.append(Mark("markers", f"status {status}", now))
        elif self._last_status is not None:
            log.info("all links up")
            effects.append(Mark("markers", "status ok", now))
        self._last_status = status
        return effects
