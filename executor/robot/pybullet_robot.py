"""The real-time shell: :class:`PyBulletRobot` runs a :class:`Simulation` on its thread.

PyBullet clients are not thread-safe, so one *physics thread* makes every
PyBullet call: it drains a queue of requests from the command server's event
loop, steps the simulation at ``physics_hz`` paced against the wall clock, and
publishes a :class:`~telegrasp.protocol.robot_port.RobotState` snapshot that ``state()``
returns without locking (replacing a reference is atomic in CPython).

A command's verdict (accepted or a refusal code) depends on inverse
kinematics, which is PyBullet work, so ``submit`` queues the command's
:class:`~telegrasp.protocol.robot_port.Ticket` and returns at once; the physics thread
decides it, normally within one physics step (about 4 ms), and only if it can
claim it: a ticket the server cancelled meanwhile (its verdict overdue, a
watchdog hold, a stop) is skipped, so a command refused while the physics
thread was stalled never runs when it comes back.  ``Stop`` needs no answer
from the physics: it is accepted at once, cancels what is still pending, and
takes effect at the next step, as ``hold`` does.
"""

from __future__ import annotations

import logging
import queue
import re
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Callable, Union

from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.sim import PeriodicFn, Simulation
from telegrasp.executor.robot.world import WorldState
from telegrasp.executor.video.config import CameraConfig
from telegrasp.executor.video.render import RenderSource
from telegrasp.protocol.commands import Command, Stop
from telegrasp.protocol.reasons import Reason
from telegrasp.protocol.robot_port import (
    DoneCallback,
    Outcome,
    Robot,
    RobotState,
    Ticket,
    TicketState,
    VerdictCallback,
)
from telegrasp.shared.scenario import Scenario

log = logging.getLogger(__name__)

#: Longest wait of ``add_periodic`` and ``call`` for the physics thread, s.
ANSWER_TIMEOUT_S = 2.0
#: When the physics thread falls this far behind the wall clock it stops
#: trying to catch up (no burst of steps after a stall), s.
MAX_LAG_S = 0.1


@dataclass(frozen=True, slots=True)
class _Execute:
    ticket: Ticket


@dataclass(frozen=True, slots=True)
class _Hold:
    pass


@dataclass(frozen=True, slots=True)
class _Periodic:
    hz: float
    fn: PeriodicFn
    answer: Future[None]


@dataclass(frozen=True, slots=True)
class _Call:
    fn: Callable[[Simulation], object]
    answer: Future[object]


_Request = Union[_Execute, _Hold, _Periodic, _Call]


#: The physics clock's log line (``[executor.robot] clock_log_s``): parse it with
#: :data:`CLOCK_LINE`.
CLOCK_FORMAT = "physics clock sim_s=%.4f wall_s=%.4f rtf=%.3f"
CLOCK_LINE = re.compile(r"physics clock sim_s=(?P<sim>[0-9.]+) wall_s=(?P<wall>[0-9.]+)")


class PhysicsClockLog:
    """Logs the physics clock every ``every_s`` of wall time (0: never): simulated and
    wall-clock (monotonic) time and the real-time factor since the last line."""

    def __init__(self, every_s: float, sim_t: float, wall_t: float) -> None:
        self.every_s = every_s
        self._last = (sim_t, wall_t)

    def tick(self, sim_t: float, wall_t: float) -> None:
        if self.every_s <= 0 or wall_t - self._last[1] < self.every_s:
            return
        sim0, wall0 = self._last
        log.info(CLOCK_FORMAT, sim_t, wall_t, (sim_t - sim0) / (wall_t - wall0))
        self._last = (sim_t, wall_t)


class PyBulletRobot(Robot):
    """The simulated robot for the command server.

    Parameters
    ----------
    config : RobotConfig
        Physics, pacing and scene settings.
    scenario : Scenario, optional
        The scene (default: ``config.scenario``).
    camera : CameraConfig, optional
        The video camera's pose; the autonomous mode's perception renders
        from it so that its marker pixels match the stream.
    stream_size : (int, int)
        (width, height) of the video stream the marker pixels refer to.
    world : WorldState, optional
        A world to go on with (a state file's): put into the scene before the
        physics thread takes its first step
        (:meth:`~telegrasp.executor.robot.sim.Simulation.restore_world`).

    The constructor returns once the scene is built and the physics thread
    runs; a scene that cannot be built, or a world that does not fit it,
    raises here.
    """

    def __init__(self, config: RobotConfig, scenario: Scenario | None = None,
                 camera: CameraConfig | None = None,
                 stream_size: tuple[int, int] = (640, 480),
                 world: WorldState | None = None) -> None:
        self.config = config
        self._requests: queue.SimpleQueue[_Request] = queue.SimpleQueue()
        self._stop = threading.Event()
        # Tickets queued but not yet taken up, for a stop or a hold to cancel.
        # The lock also orders submit() against the physics thread's last drain,
        # so that no ticket is queued after it and left without a verdict.
        self._lock = threading.Lock()
        self._pending: list[Ticket] = []
        self._closed = False
        # Set when a request is queued: the physics thread, sleeping until its
        # next step, wakes and answers at once instead of at the next step.
        self._wake = threading.Event()
        self._state = RobotState()
        self._sim_time = 0.0
        self._sim_start = 0.0  # a restored world's clock does not start at 0
        self._wall_start = 0.0
        ready: Future[None] = Future()
        self._thread = threading.Thread(
            target=self._run, args=(scenario, ready, camera, stream_size, world),
            name="pybullet-physics",
            daemon=False
        )
        self._thread.start()
        try:
            ready.result()
        except BaseException:
            self._thread.join()
            raise

    # ------------------------------------------------------------ event-loop side

    def state(self) -> RobotState:
        """The latest snapshot (updated at ``state_hz`` and at each command)."""
        return self._state

    @property
    def sim_time(self) -> float:
        """Simulated seconds since start (as of the last snapshot)."""
        return self._sim_time

    def submit(self, command: Command, on_verdict: VerdictCallback,
               on_done: DoneCallback) -> Ticket:
        """Queue ``command`` for the physics thread; its verdict comes through ``on_verdict``.

        Refusal codes: see ``REASONS``; ``CLOSED`` once the robot is closing.
        """
        ticket = Ticket(command, on_verdict, on_done)
        with self._lock:
            if self._closed or self._stop.is_set():
                ticket.refuse(Reason.CLOSED)
                return ticket
            if isinstance(command, Stop):
                # always accepted; halts at the next physics step, and nothing
                # queued before it may start after it
                self._cancel_pending(Reason.STOPPED)
                ticket.claim()
                ticket.accept()
            else:
                self._pending.append(ticket)
            self._requests.put(_Execute(ticket))
        self._wake.set()
        return ticket

    def hold(self) -> None:
        """Halt motion at once, keep the grip (the command-link watchdog).

        Commands still waiting for the physics thread are cancelled ``WATCHDOG``.
        """
        with self._lock:
            self._cancel_pending(Reason.WATCHDOG)
            self._requests.put(_Hold())
        self._wake.set()

    def _cancel_pending(self, reason: str) -> None:
        # with self._lock held
        for ticket in self._pending:
            ticket.cancel(reason)
        self._pending.clear()

    def add_periodic(self, hz: float, fn: PeriodicFn) -> None:
        """Run ``fn(client_id, sim_time)`` on the physics thread every ``1/hz`` s sim time.

        This is how a camera renders: PyBullet may only be called from the
        physics thread.  Blocks until registered.
        """
        answer: Future[None] = Future()
        self._requests.put(_Periodic(hz, fn, answer))
        self._wake.set()
        answer.result(timeout=ANSWER_TIMEOUT_S)

    def call(self, fn: Callable[[Simulation], object], timeout_s: float = ANSWER_TIMEOUT_S
             ) -> object:
        """Run ``fn(simulation)`` on the physics thread and return its result.

        For set-up and measurement (tests, benchmarks, a camera's first
        frame); not for anything the command protocol does.
        """
        return self.post(fn).result(timeout=timeout_s)

    def post(self, fn: Callable[[Simulation], object]) -> Future[object]:
        """Run ``fn(simulation)`` on the physics thread; returns at once.

        The future holds its result (or exception; ``RuntimeError`` once the
        robot has closed).  ``fn`` runs after every command submitted before
        this call has been decided, and before any submitted after it.
        """
        answer: Future[object] = Future()
        self._requests.put(_Call(fn, answer))
        self._wake.set()
        return answer

    def capture_world(self) -> Future[WorldState]:
        """The world as the physics thread finds it next (see :meth:`post`); returns at once."""
        return self.post(lambda sim: sim.capture_world())  # type: ignore[return-value]

    def render_source(self) -> RenderSource:
        """The simulation's video render source (see
        :meth:`~telegrasp.executor.robot.sim.Simulation.render_source`); its ``capture``
        runs only on the physics thread (from a periodic hook)."""
        return self.call(lambda sim: sim.render_source())  # type: ignore[return-value]

    def realtime_factor(self) -> float:
        """Simulated seconds per wall-clock second since the thread started."""
        wall = time.monotonic() - self._wall_start
        return (self._sim_time - self._sim_start) / wall if wall > 0 else 0.0

    def close(self) -> None:
        """Stop the physics thread, cancel any motion, disconnect (idempotent)."""
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join()

    # ------------------------------------------------------------ physics side

    def _run(self, scenario: Scenario | None, ready: Future[None],
             camera: CameraConfig | None = None,
             stream_size: tuple[int, int] = (640, 480),
             world: WorldState | None = None) -> None:
        try:
            sim = Simulation(self.config, scenario, camera, stream_size)
        except BaseException as exc:
            ready.set_exception(exc)
            return
        if world is not None:
            try:
                sim.restore_world(world)
            except BaseException as exc:
                sim.close()
                ready.set_exception(exc)
                return
        try:
            self._state = sim.state()
            self._sim_time = self._sim_start = sim.time
            dt = self.config.dt
            self._wall_start = time.monotonic()
            next_wall = self._wall_start
            if self.config.raise_priority and self.config.realtime:
                from telegrasp.shared.priority import raise_priority

                raise_priority("physics", fifo=False)
            ready.set_result(None)
            clock_log = PhysicsClockLog(self.config.clock_log_s, sim.time, self._wall_start)
            while not self._stop.is_set():
                self._drain(sim)
                sim.step()
                self._state = sim.state()
                self._sim_time = sim.time
                if clock_log.every_s > 0:  # off by default: no clock read per step
                    clock_log.tick(sim.time, time.monotonic())
                if self.config.realtime:
                    next_wall += dt
                    self._sleep_until(next_wall, sim)
                    if time.monotonic() - next_wall > MAX_LAG_S:
                        next_wall = time.monotonic()
        except BaseException:
            log.exception("physics thread failed")
            raise
        finally:
            with self._lock:
                self._closed = True
            self._drain(sim, refuse=True)
            sim.close()
            self._state = sim.state()

    def _sleep_until(self, wall: float, sim: Simulation) -> None:
        """Sleep until ``wall`` (monotonic s), answering requests as they arrive."""
        while not self._stop.is_set():
            delay = wall - time.monotonic()
            if delay <= 0:
                return
            if self._wake.wait(delay):
                self._wake.clear()
                self._drain(sim)
                self._state = sim.state()

    def _publishing(self, sim: Simulation, on_done: DoneCallback) -> DoneCallback:
        """``on_done`` after publishing the final state, so the completion reply carries it.

        The callback runs on the physics thread inside ``sim.step()``, before the
        loop refreshes the snapshot; without this the server's reply could read
        the state from before the motion ended.
        """

        def done(outcome: Outcome) -> None:
            self._state = sim.state()
            on_done(outcome)

        return done

    def _decide(self, sim: Simulation, ticket: Ticket, refuse: bool) -> None:
        """Decide one queued ticket on the physics thread (skipped if it was cancelled)."""
        with self._lock:
            if ticket in self._pending:
                self._pending.remove(ticket)
            # a close that came while the thread was busy: nothing new starts now
            closing = refuse or self._stop.is_set()
            # Claimed in the same locked step that takes it off the list: a stop
            # or a hold either still finds it there and cancels it, or comes
            # after the claim and halts its motion; none can slip in between.
            claimed = not closing and ticket.claim()
        if closing:
            if ticket.state is TicketState.RUNNING:  # an accepted stop
                ticket.finish(Outcome(True, None, "stopped (robot closing)"))
            else:
                ticket.refuse(Reason.CLOSED)
            return

        def start(command: Command, on_done: DoneCallback) -> str | None:
            verdict = sim.start(command, self._publishing(sim, on_done))
            # published before the verdict, so that its reply carries the new state
            self._state = sim.state()
            return verdict

        if claimed:
            ticket.decide(start)
            return
        if ticket.state is not TicketState.RUNNING:
            return  # cancelled while it waited
        try:  # a stop, accepted in submit()
            start(ticket.command, ticket.finish)
        except Exception as exc:  # a bug must not kill the physics thread
            log.exception("%s failed", ticket.command)
            ticket.finish(Outcome(False, Reason.INTERNAL, f"stop failed: {exc}"))

    def _drain(self, sim: Simulation, refuse: bool = False) -> None:
        while True:
            try:
                req = self._requests.get_nowait()
            except queue.Empty:
                return
            if isinstance(req, _Execute):
                self._decide(sim, req.ticket, refuse)
            elif isinstance(req, _Hold):
                if not refuse:
                    sim.halt(Reason.WATCHDOG, "command link silent")
                    self._state = sim.state()
            elif isinstance(req, _Periodic):
                if refuse:
                    req.answer.set_exception(RuntimeError("robot closed"))
                else:
                    sim.add_periodic(req.hz, req.fn)
                    req.answer.set_result(None)
            elif isinstance(req, _Call):
                if refuse:
                    req.answer.set_exception(RuntimeError("robot closed"))
                    continue
                try:
                    req.answer.set_result(req.fn(sim))
                except Exception as exc:
                    req.answer.set_exception(exc)
