"""The real-time shell: :class:`PyBulletRobot` runs a :class:`Simulation` on its thread.

PyBullet clients are not thread-safe, so one *physics thread* makes every
PyBullet call: it drains a queue of requests from the command server's event
loop, steps the simulation at ``physics_hz`` paced against the wall clock, and
publishes a :class:`~executor.interface.RobotState` snapshot that ``state()``
returns without locking (replacing a reference is atomic in CPython).

``execute`` needs an answer (accepted or a refusal code) before it returns, and
the answer depends on inverse kinematics, which is PyBullet work: the request
goes through the queue and the caller waits for the physics thread's reply,
normally within one physics step (about 4 ms).  ``Stop`` and ``hold`` do not
wait: they are queued ahead of nothing and take effect at the next step.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from typing import Callable, Union

from executor.interface import DoneCallback, Outcome, Robot, RobotState
from executor.robot.config import RobotConfig
from executor.robot.scenario import Scenario
from executor.robot.sim import PeriodicFn, Simulation
from executor.video.config import CameraConfig
from protocol.commands import Command, Stop

log = logging.getLogger(__name__)

#: Longest wait of ``execute`` for the physics thread's verdict, s.
ANSWER_TIMEOUT_S = 2.0
#: When the physics thread falls this far behind the wall clock it stops
#: trying to catch up (no burst of steps after a stall), s.
MAX_LAG_S = 0.1


@dataclass(frozen=True, slots=True)
class _Execute:
    command: Command
    on_done: DoneCallback
    answer: Future[str | None]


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

    The constructor returns once the scene is built and the physics thread
    runs; a scene that cannot be built raises here.
    """

    def __init__(self, config: RobotConfig, scenario: Scenario | None = None,
                 camera: CameraConfig | None = None,
                 stream_size: tuple[int, int] = (640, 480)) -> None:
        self.config = config
        self._requests: queue.SimpleQueue[_Request] = queue.SimpleQueue()
        self._stop = threading.Event()
        # Set when a request is queued: the physics thread, sleeping until its
        # next step, wakes and answers at once instead of at the next step.
        self._wake = threading.Event()
        self._state = RobotState()
        self._sim_time = 0.0
        self._wall_start = 0.0
        ready: Future[None] = Future()
        self._thread = threading.Thread(
            target=self._run, args=(scenario, ready, camera, stream_size),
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

    def execute(self, command: Command, on_done: DoneCallback) -> str | None:
        """Start ``command``; ``None`` if accepted, else a reason code (see ``REASONS``)."""
        if not self._thread.is_alive():
            return "CLOSED"
        answer: Future[str | None] = Future()
        self._requests.put(_Execute(command, on_done, answer))
        self._wake.set()
        if isinstance(command, Stop):
            return None  # always accepted; takes effect at the next physics step
        try:
            return answer.result(timeout=ANSWER_TIMEOUT_S)
        except FutureTimeout:
            # The request stays queued and may still run; its on_done will
            # then be called.  Saying BUSY would be wrong, so report the stall.
            log.error("physics thread did not answer %s within %.1f s", command,
                      ANSWER_TIMEOUT_S)
            return "STALLED"

    def hold(self) -> None:
        """Halt motion at once, keep the grip (the command-link watchdog)."""
        self._requests.put(_Hold())
        self._wake.set()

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
        answer: Future[object] = Future()
        self._requests.put(_Call(fn, answer))
        self._wake.set()
        return answer.result(timeout=timeout_s)

    def realtime_factor(self) -> float:
        """Simulated seconds per wall-clock second since the thread started."""
        wall = time.monotonic() - self._wall_start
        return self._sim_time / wall if wall > 0 else 0.0

    def close(self) -> None:
        """Stop the physics thread, cancel any motion, disconnect (idempotent)."""
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join()

    # ------------------------------------------------------------ physics side

    def _run(self, scenario: Scenario | None, ready: Future[None],
             camera: CameraConfig | None = None,
             stream_size: tuple[int, int] = (640, 480)) -> None:
        try:
            sim = Simulation(self.config, scenario, camera, stream_size)
        except BaseException as exc:
            ready.set_exception(exc)
            return
        try:
            self._state = sim.state()
            dt = self.config.dt
            self._wall_start = time.monotonic()
            next_wall = self._wall_start
            ready.set_result(None)
            while not self._stop.is_set():
                self._drain(sim)
                sim.step()
                self._state = sim.state()
                self._sim_time = sim.time
                if self.config.realtime:
                    next_wall += dt
                    self._sleep_until(next_wall, sim)
                    if time.monotonic() - next_wall > MAX_LAG_S:
                        next_wall = time.monotonic()
        except BaseException:
            log.exception("physics thread failed")
            raise
        finally:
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

    def _drain(self, sim: Simulation, refuse: bool = False) -> None:
        while True:
            try:
                req = self._requests.get_nowait()
            except queue.Empty:
                return
            if isinstance(req, _Execute):
                if refuse:
                    req.answer.set_result("CLOSED")
                    if isinstance(req.command, Stop):
                        req.on_done(Outcome(True, None, "stopped (robot closing)"))
                    continue
                try:
                    verdict = sim.start(req.command, self._publishing(sim, req.on_done))
                except Exception as exc:  # a bug must not kill the physics thread
                    log.exception("command %s failed to start", req.command)
                    req.answer.set_exception(exc)
                    continue
                self._state = sim.state()
                req.answer.set_result(verdict)
            elif isinstance(req, _Hold):
                if not refuse:
                    sim.halt("WATCHDOG", "command link silent")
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
