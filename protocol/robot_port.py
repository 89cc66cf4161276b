"""The robot port the command server drives.

The command server (``telegrasp.protocol.aio.CommandServer``) knows robots only through
:class:`Robot`.  The PyBullet robot implements it; tests use doubles, the
protocol benchmark an instant robot.

A command goes through a robot as a :class:`Ticket`.  The server never waits
for the robot: :meth:`Robot.submit` returns the ticket at once, and the
robot's verdict (accepted, or a refusal code) arrives later through the
ticket's ``on_verdict`` callback.  A ticket still waiting for its verdict can
be cancelled (a verdict that is overdue, a watchdog hold, a stop); the robot
only starts a command it can claim first, under the ticket's lock, so whoever
moves the ticket out of ``PENDING`` decides, and the other side sees it::

    PENDING --claim()--> STARTING --accept()--> RUNNING --finish()--> ENDED
       |  \\                  \\
       |   refuse()            refuse()
       |      \\                  \\
       |       --> REFUSED  <------
       +--cancel()--> CANCELLED

The promises every robot keeps (``tests/test_robot_contract.py`` runs them
against every implementation):

1. ``submit`` returns without waiting for the robot to decide.
2. ``on_verdict`` is called exactly once per ticket: ``None`` (accepted, the
   motion has begun) or a reason code (refused, or cancelled).
3. A refusal is final: a ticket that was refused or cancelled never runs;
   the robot does not move for it and ``on_done`` is never called for it.
4. An accepted ticket's ``on_done`` is called exactly once, after its
   ``on_verdict``: ``ok``, or with a reason (``STOPPED``, ``WATCHDOG``,
   ``CLOSED``, ...).
5. Tickets are decided in the order they were submitted.
6. ``Stop`` is accepted at once and cancels every ticket still pending
   (``STOPPED``); :meth:`Robot.hold` cancels them too (``WATCHDOG``); both end
   a running motion with that reason.
7. After :meth:`Robot.close`, a submitted ticket is refused ``CLOSED``; one
   pending at the close is refused ``CLOSED``, a running motion ends ``CLOSED``.

Threading contract: ``submit``, ``hold`` and ``state`` are called from the
server's event-loop thread and never block on the robot.  ``on_verdict`` and
``on_done`` may be called from any thread (a physics thread, say), also from
inside ``submit`` itself; they are called with the ticket's lock held, so that
a verdict always comes before its completion, and must return quickly without
waiting for another thread (the server's only hand the call to its loop).
"""

from __future__ import annotations

import abc
import enum
import logging
import threading
from dataclasses import dataclass
from typing import Callable, Optional

from telegrasp.protocol.commands import Command
from telegrasp.protocol.state import RobotState

__all__ = [
    "DoneCallback",
    "ImmediateRobot",
    "Outcome",
    "Robot",
    "RobotState",
    "Ticket",
    "TicketState",
    "VerdictCallback",
]

log = logging.getLogger(__name__)

#: How long the blocking :meth:`Robot.execute` waits for a verdict before it
#: cancels the ticket and answers ``STALLED``, s.
EXECUTE_TIMEOUT_S = 2.0


@dataclass(frozen=True, slots=True)
class Outcome:
    """How a motion ended.

    Attributes
    ----------
    ok : bool
        The motion completed as commanded.
    reason : str or None
        A reason code from ``protocol/PROTOCOL.md`` when ``ok`` is false
        (``STOPPED``, ``WATCHDOG``, ``GRASP_EMPTY``, ...).
    detail : str
        Free text for logs and humans.
    """

    ok: bool
    reason: Optional[str] = None
    detail: str = ""


DoneCallback = Callable[[Outcome], None]
#: Called with ``None`` (accepted) or a reason code (refused or cancelled).
VerdictCallback = Callable[[Optional[str]], None]
#: What a robot's own start does: start the command, return ``None`` or a refusal code.
StartFn = Callable[[Command, DoneCallback], Optional[str]]


class TicketState(enum.Enum):
    PENDING = "pending"  # submitted, not yet taken up by the robot
    STARTING = "starting"  # claimed by the robot, which is deciding now
    RUNNING = "running"  # accepted; on_done follows
    ENDED = "ended"  # accepted and finished
    REFUSED = "refused"  # refused by the robot
    CANCELLED = "cancelled"  # cancelled before the robot took it up


_DECIDED = (TicketState.RUNNING, TicketState.ENDED, TicketState.REFUSED, TicketState.CANCELLED)


class Ticket:
    """One command on its way through a robot (see the module docstring).

    The robot side calls :meth:`claim`, then :meth:`accept` or :meth:`refuse`,
    then :meth:`finish`; or :meth:`run`, which does all of that around a start
    function.  Any side may call :meth:`cancel`.
    """

    def __init__(self, command: Command, on_verdict: VerdictCallback, on_done: DoneCallback):
        self.command = command
        self._on_verdict = on_verdict
        self._on_done = on_done
        # re-entrant: a callback may look at its own ticket
        self._lock = threading.RLock()
        self._state = TicketState.PENDING
        self._verdict: str | None = None
        self._early: Outcome | None = None  # a finish() that came before accept()

    @property
    def state(self) -> TicketState:
        return self._state

    @property
    def decided(self) -> bool:
        """The verdict has been given (accepted, refused or cancelled)."""
        return self._state in _DECIDED

    @property
    def verdict(self) -> str | None:
        """The refusal code once refused or cancelled; ``None`` otherwise."""
        return self._verdict

    def cancel(self, reason: str) -> bool:
        """Refuse the ticket with ``reason`` if the robot has not taken it up yet.

        Returns True when this call decided it (then ``on_verdict(reason)`` has
        been called and the command never runs); False when the robot had
        already claimed or decided it (its own verdict stands).
        """
        with self._lock:
            if self._state is not TicketState.PENDING:
                return False
            self._state, self._verdict = TicketState.CANCELLED, reason
            self._call(self._on_verdict, reason)
            return True

    # -- the robot's side ------------------------------------------------------------
    def claim(self) -> bool:
        """Take the ticket up to decide it; False if it was cancelled (skip it then)."""
        with self._lock:
            if self._state is not TicketState.PENDING:
                return False
            self._state = TicketState.STARTING
            return True

    def accept(self) -> None:
        """The claimed command has started: ``on_verdict(None)`` (then any early finish)."""
        with self._lock:
            if self._state is not TicketState.STARTING:
                raise RuntimeError(f"accept() of a {self._state.value} ticket")
            self._state = TicketState.RUNNING
            self._call(self._on_verdict, None)
            early, self._early = self._early, None
            if early is not None:
                self.finish(early)

    def refuse(self, reason: str) -> bool:
        """Refuse a pending or claimed ticket; False (and nothing) if already decided."""
        with self._lock:
            if self._state not in (TicketState.PENDING, TicketState.STARTING):
                return False
            if self._early is not None:
                log.error("robot refused %s after finishing it: %s", self.command, reason)
                self._early = None
            self._state, self._verdict = TicketState.REFUSED, reason
            self._call(self._on_verdict, reason)
            return True

    def finish(self, outcome: Outcome) -> None:
        """The accepted motion ended: ``on_done(outcome)``, exactly once."""
        with self._lock:
            if self._state is TicketState.STARTING and self._early is None:
                self._early = outcome  # finished inside its own start: after the verdict
            elif self._state is TicketState.RUNNING:
                self._state = TicketState.ENDED
                self._call(self._on_done, outcome)
            else:
                log.error("ignored a completion of a %s ticket (%s): %s",
                          self._state.value, self.command, outcome)

    def run(self, start: StartFn) -> None:
        """Decide the ticket with ``start(command, on_done)`` unless it was cancelled.

        ``start`` returns ``None`` (started) or a refusal code; an exception is
        logged and refuses the ticket ``ROBOT_ERROR``.
        """
        if self.claim():
            self.decide(start)

    def decide(self, start: StartFn) -> None:
        """:meth:`run` for a ticket the caller has claimed already.

        A robot that keeps its own list of waiting tickets claims one in the
        same locked step that takes it off the list, so that a stop or a hold
        never finds a ticket that is neither waiting nor claimed.
        """
        if self._state is not TicketState.STARTING:
            raise RuntimeError(f"decide() of a {self._state.value} ticket")
        try:
            refusal = start(self.command, self.finish)
        except Exception:
            log.exception("robot failed to start %s", self.command)
            refusal = "ROBOT_ERROR"
        except BaseException:
            # A thread dying (SystemExit, KeyboardInterrupt, ...) still gives a
            # verdict: a claimed ticket left without one is waited for forever.
            log.exception("robot failed to start %s", self.command)
            self.refuse("ROBOT_ERROR")
            raise
        if refusal is None:
            self.accept()
        else:
            self.refuse(refusal)

    def _call(self, fn: Callable[..., object], arg: object) -> None:
        # A listener's failure must not break the robot that reports to it.
        try:
            fn(arg)
        except Exception:
            log.exception("ticket callback for %s failed", self.command)

    def __repr__(self) -> str:
        return f"Ticket({self.command}, {self._state.value}, verdict={self._verdict})"


class Robot(abc.ABC):
    """A robot that executes Table 2 commands (the promises: see the module docstring)."""

    @abc.abstractmethod
    def state(self) -> RobotState:
        """Return the current state (cheap; called for every reply)."""

    @abc.abstractmethod
    def submit(
        self, command: Command, on_verdict: VerdictCallback, on_done: DoneCallback
    ) -> Ticket:
        """Hand ``command`` to the robot; returns its ticket without waiting for a verdict.

        ``on_verdict`` is called exactly once: ``None`` when the command was
        accepted and motion begins (then ``on_done`` is called exactly once
        when it ends), or a reason code (``WORKSPACE``, ``IK_MISS``, ``BUSY``,
        or the code a :meth:`Ticket.cancel` gave) when it was refused (then the
        robot has not moved for it and never will, and ``on_done`` is never
        called).  ``Stop`` is always accepted.
        """

    @abc.abstractmethod
    def hold(self) -> None:
        """Halt any motion at once and hold position and grip (the watchdog).

        Tickets still pending are cancelled ``WATCHDOG``; a running motion ends
        ``WATCHDOG``.
        """

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources (physics clients, threads)."""

    def execute(
        self, command: Command, on_done: DoneCallback, timeout_s: float = EXECUTE_TIMEOUT_S
    ) -> str | None:
        """Submit ``command`` and wait for the verdict: ``None`` (accepted) or a reason code.

        For scripts, benchmarks and tests; the command server never calls it,
        since it blocks the calling thread.  A verdict not given within
        ``timeout_s`` cancels the ticket and returns ``STALLED``: the command
        then never runs.  If the robot had already taken it up, its verdict is
        on its way and is waited for another ``timeout_s``; when even that
        passes, the robot is held and :class:`TimeoutError` is raised.
        """
        given = threading.Event()
        verdicts: list[str | None] = []

        def on_verdict(refusal: str | None) -> None:
            verdicts.append(refusal)
            given.set()

        ticket = self.submit(command, on_verdict, on_done)
        if not given.wait(timeout_s):
            ticket.cancel("STALLED")
            if not given.wait(timeout_s):
                log.error("the robot took up %s but gave no verdict within %.1f s: holding it",
                          command, 2 * timeout_s)
                self.hold()
                raise TimeoutError(f"the robot gave no verdict on {command} "
                                   f"within {2 * timeout_s:.1f} s; it is held")
        return verdicts[0]


class ImmediateRobot(Robot):
    """A robot that decides every command on the caller's thread, inside ``submit``.

    Subclasses implement :meth:`start`; this class turns it into tickets.
    Nothing is ever pending, so there is nothing for a stop or a hold to cancel.
    """

    @abc.abstractmethod
    def start(self, command: Command, on_done: DoneCallback) -> str | None:
        """Start ``command``: ``None`` if accepted (``on_done`` follows, possibly at once),
        else a reason code (nothing moved, ``on_done`` never called)."""

    def submit(
        self, command: Command, on_verdict: VerdictCallback, on_done: DoneCallback
    ) -> Ticket:
        ticket = Ticket(command, on_verdict, on_done)
        ticket.run(self.start)
        return ticket
