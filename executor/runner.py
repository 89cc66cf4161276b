"""Assemble and run one executor: robot, command server and video pipeline.

The CLI (``telegrasp executor``), the demo and the benchmarks call
:func:`run_executor`; it returns when ``stop`` is set, after closing every
part in reverse order of starting.  With a state file (``--state``) the
world is restored from it at start and checkpointed into it while the
executor runs (:class:`_Keeper`).
"""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from telegrasp.executor.config import ExecutorConfig
from telegrasp.executor.robots import KeepsWorld, create_robot
from telegrasp.protocol.aio import ServerHandle, start_server
from telegrasp.protocol.config import KEY_HOWTO
from telegrasp.protocol.robot_port import DoneCallback, Outcome, Robot, Ticket, VerdictCallback
from telegrasp.shared.config import format_host_port, is_loopback, parse_host_port

if TYPE_CHECKING:
    from telegrasp.executor.checkpoint import (
        Checkpointer,
        ProtocolState,
        Snapshot,
        StateDoc,
        StateStore,
    )
    from telegrasp.executor.robot.world import WorldState
    from telegrasp.protocol.commands import Command
    from telegrasp.protocol.state import RobotState

log = logging.getLogger(__name__)

#: How often the world is checkpointed besides after every command, s of wall-clock
#: time (twice a second, so that the file is never more than a second old).
CHECKPOINT_EVERY_S = 0.5
#: Longest wait for the physics thread's snapshot at start and at shutdown, s.
CAPTURE_TIMEOUT_S = 5.0


def exposed_binds(config: ExecutorConfig) -> list[str]:
    """The listening addresses of ``config`` that are not loopback, as URLs.

    The command port, and the video port when the video server runs.
    """
    exposed = []
    if not is_loopback(parse_host_port(config.bind)[0]):
        exposed.append(f"udp://{config.bind}")
    video = config.video.resolve_bind(config.bind) if config.video_enabled else None
    if video is not None and not is_loopback(video[0]):
        exposed.append(f"tcp://{format_host_port(*video)}")
    return exposed


def check_exposure(
    config: ExecutorConfig, key: bytes | None, insecure_no_key: bool = False
) -> None:
    """Refuse to serve beyond this host without a key (PROTOCOL.md §7.2).

    Without a key anyone who reaches the command port moves the robot and
    anyone who reaches the video port watches the lab, so a non-loopback bind
    of either needs a key, or ``insecure_no_key`` (then a banner is logged).

    Raises
    ------
    ValueError
        No key and a non-loopback bind, not overridden; one line saying how to
        set a key.
    """
    if key is not None:
        return
    exposed = exposed_binds(config)
    if not exposed:
        log.warning("no key configured: any local process can move the robot (%s)", KEY_HOWTO)
        return
    where = " and ".join(exposed)
    if not insecure_no_key:
        raise ValueError(
            f"no key configured and {where} would be reachable from other hosts, so anyone "
            f"there could move the robot: {KEY_HOWTO}; or bind to 127.0.0.1; "
            "--insecure-no-key starts anyway"
        )
    rule = "!" * 78
    for line in (
        rule,
        "!! INSECURE: started with --insecure-no-key and no key.",
        f"!! ANYONE who can reach {where} can move the robot",
        "!! (and watch its camera). Use this on an isolated test network only.",
        rule,
    ):
        log.warning("%s", line)


async def run_executor(
    config: ExecutorConfig,
    key: bytes | None,
    stop: asyncio.Event,
    on_ready: Callable[[ServerHandle, tuple[str, int] | None], None] | None = None,
    *,
    insecure_no_key: bool = False,
    state_path: Path | None = None,
    state_reset: bool = False,
) -> None:
    """Serve until ``stop`` is set.

    ``on_ready(server, video_address)`` is called once everything listens.
    Without a key, a bind beyond loopback is refused (:func:`check_exposure`)
    before the robot or any server exists, unless ``insecure_no_key``.

    With ``state_path`` the world is kept in that file: restored from it at
    start (a new world when there is none, or with ``state_reset``, which
    discards it), written before the server answers anything, after every
    command and every ``CHECKPOINT_EVERY_S``, and once more at shutdown.

    Raises
    ------
    StateFileError
        A state file that cannot be used (one line, naming it), or one that
        cannot be written at start.
    """
    check_exposure(config, key, insecure_no_key)
    host, port = parse_host_port(config.bind)
    if config.video_enabled and not config.robot.render:
        # the camera renders through PyBullet's EGL plugin, loaded with the scene
        config = config.model_copy(
            update={"robot": config.robot.model_copy(update={"render": True})}
        )
    loop = asyncio.get_running_loop()
    store, saved = (_open_state(config, state_path, state_reset) if state_path is not None
                    else (None, None))
    try:
        robot = await loop.run_in_executor(None, _create_robot, config, store, saved)
    except BaseException:
        if store is not None:
            store.unlock()
        raise
    pipeline = None
    server = None
    keeper: _Keeper | None = None
    try:
        if store is not None:
            keeper = await _Keeper.start(robot, store, saved)
        video_address = None
        if config.video_enabled:
            from telegrasp.executor.video.pipeline import VideoPipeline

            pipeline = VideoPipeline(
                config.video, config.camera, bind=config.video.resolve_bind(config.bind), key=key
            )
            pipeline.start()
            pipeline.attach(robot)  # type: ignore[arg-type]  # PyBulletRobot hosts periodic hooks
            video_address = pipeline.address
        if keeper is not None:
            server = await start_server(keeper.robot, host, port, config.network, key,
                                        epoch=keeper.epoch, marks=keeper.marks)
            keeper.serve(server)
        else:
            server = await start_server(robot, host, port, config.network, key)
        bound = format_host_port(*server.address)
        log.info(
            "executor ready: commands on udp://%s (%s), video %s, epoch %s",
            bound,
            "HMAC-SHA256" if key else "no key",
            f"on tcp://{format_host_port(*video_address)}" if video_address else "off",
            server.core.epoch,
        )
        if on_ready is not None:
            on_ready(server, video_address)
        await stop.wait()
    finally:
        if server is not None:
            server.close()
        if keeper is not None:
            await keeper.close()
        if pipeline is not None:
            pipeline.close()
        await loop.run_in_executor(None, robot.close)
        if store is not None:
            store.unlock()
        log.info("executor stopped")


# ------------------------------------------------------------------ the state file


def _open_state(config: ExecutorConfig, path: Path, reset: bool
                ) -> tuple[StateStore, StateDoc | None]:
    """The state file's store, and its checked contents (``None``: a new world)."""
    from telegrasp.executor.checkpoint import MadeFor, StateStore
    from telegrasp.shared.scenario import load_scenario

    store = StateStore(path, MadeFor.of(config, load_scenario(config.robot.scenario)))
    store.lock()
    try:
        for tmp in store.remove_leftovers():
            log.info("removed %s, left by a write that was interrupted", tmp)
        if reset:
            if path.exists():
                log.warning("state file %s: discarded (--state-reset); a new world begins",
                            path)
            return store, None
        saved = store.load()
    except BaseException:
        store.unlock()
        raise
    if saved is None:
        log.info("state file %s does not exist yet: a new world begins", path)
    return store, saved


def _create_robot(config: ExecutorConfig, store: StateStore | None,
                  saved: StateDoc | None) -> Robot:
    """The robot, going on with the saved world; a world that does not fit is refused
    as the state file's fault."""
    if saved is None:
        return create_robot(config)
    assert store is not None
    try:
        return create_robot(config, saved.world)
    except ValueError as exc:
        raise store.refusal(str(exc)) from None


class _Keeper:
    """Keeps the world in the state file while the executor runs.

    A checkpoint reads the sessions' high-water marks on the event loop and,
    in the same step, asks the physics thread for the world; the physics
    thread answers after every command submitted before it and before any
    submitted after it, so the file's world has seen exactly the commands its
    marks name.  The :class:`~telegrasp.executor.checkpoint.Checkpointer`
    writes it on its own thread.  Checkpoints come every
    ``CHECKPOINT_EVERY_S`` and after every completed command (:attr:`robot`
    is the robot the server drives, which asks for one when a motion ends).
    """

    def __init__(self, robot: Robot, world_robot: KeepsWorld, writer: Checkpointer,
                 epoch: str, past: list[str], marks: dict[str, tuple[int, int]]) -> None:
        self.robot = _CheckpointAfterDone(robot, self._checkpoint_soon)
        self.epoch = epoch
        self.marks = marks
        self._world_robot = world_robot
        self._writer = writer
        self._past = past
        self._server: ServerHandle | None = None
        self._loop = asyncio.get_running_loop()
        self._ticker: asyncio.Task[None] | None = None

    @classmethod
    async def start(cls, robot: Robot, store: StateStore, saved: StateDoc | None) -> _Keeper:
        """Draw the new run's epoch and write the first checkpoint (before any answer)."""
        from telegrasp.executor.checkpoint import Checkpointer, StateFileError, new_epoch

        if not isinstance(robot, KeepsWorld):
            raise StateFileError(f"state file {store.path}: this robot backend cannot keep "
                                 "its world in a state file")
        past = saved.protocol.epochs() if saved is not None else []
        epoch = new_epoch(past)
        marks = dict(saved.protocol.sessions) if saved is not None else {}
        keeper = cls(robot, robot, Checkpointer(store), epoch, past, marks)
        if saved is not None:
            w = saved.world
            log.info("state file %s: restored the world written at %s (simulated %.1f s%s%s); "
                     "epoch %s, the last run's %s", store.path, saved.written_at, w.time_s,
                     f", holding {w.held_object or 'an object'} at grip {w.facts.grip}"
                     if w.facts.holding else "",
                     f", {w.running} did not resume" if w.running else "",
                     epoch, saved.protocol.epoch)
        try:
            world = await keeper._capture()
            await keeper._loop.run_in_executor(
                None, store.write, keeper._snapshot(world, marks))
        except OSError as exc:
            keeper._writer.close()
            raise StateFileError(f"state file {store.path} cannot be written "
                                 f"({exc.strerror or exc})") from None
        except BaseException:
            keeper._writer.close()
            raise
        return keeper

    def serve(self, server: ServerHandle) -> None:
        """Checkpoint the world with ``server``'s sessions from now on."""
        self._server = server
        self._ticker = self._loop.create_task(self._tick())

    async def close(self) -> None:
        """The last checkpoint (the server has closed), then stop the writer."""
        if self._ticker is not None:
            self._ticker.cancel()
        last = None
        try:
            last = self._snapshot(await self._capture(), self._marks_now())
        except Exception as exc:  # the physics thread has failed: keep the last good file
            log.error("no last checkpoint: %s", exc)
        await self._loop.run_in_executor(None, self._writer.close, last)
        log.info("state file %s: %d checkpoints written, %d failed", self._writer.store.path,
                 self._writer.writes, self._writer.failures)

    async def _tick(self) -> None:
        while True:
            await asyncio.sleep(CHECKPOINT_EVERY_S)
            self._checkpoint()

    def _checkpoint_soon(self) -> None:
        # called from the physics thread as a motion ends, after its DONE was handed
        # to the loop: the checkpoint follows the reply
        try:
            self._loop.call_soon_threadsafe(self._checkpoint)
        except RuntimeError:  # the loop has closed
            pass

    def _checkpoint(self) -> None:
        """Marks now, the world at the physics thread's next drain, then the writer."""
        marks = self._marks_now()
        future = self._world_robot.capture_world()

        def captured(f: object) -> None:
            try:
                world = future.result()
            except RuntimeError as exc:  # the robot has closed
                log.debug("no checkpoint: %s", exc)
                return
            except Exception as exc:  # NaN in a broken physics step: keep the last good file
                log.error("no checkpoint: the world could not be captured: %s", exc)
                return
            self._writer.offer(self._snapshot(world, marks))

        future.add_done_callback(captured)

    def _marks_now(self) -> dict[str, tuple[int, int]]:
        if self._server is None:
            return self.marks
        return self._server.core.high_water_marks()

    async def _capture(self) -> WorldState:
        future = self._world_robot.capture_world()
        return await asyncio.wait_for(asyncio.wrap_future(future), CAPTURE_TIMEOUT_S)

    def _snapshot(self, world: WorldState, marks: dict[str, tuple[int, int]]) -> Snapshot:
        from telegrasp.executor.checkpoint import PAST_EPOCHS, ProtocolState, Snapshot

        protocol: ProtocolState = ProtocolState(
            epoch=self.epoch, past_epochs=self._past[-PAST_EPOCHS:], sessions=marks)
        return Snapshot(world, protocol)


class _CheckpointAfterDone(Robot):
    """The robot as the server sees it: every motion's end also asks for a checkpoint."""

    def __init__(self, robot: Robot, after_done: Callable[[], None]) -> None:
        self._robot = robot
        self._after_done = after_done

    def state(self) -> RobotState:
        return self._robot.state()

    def submit(self, command: Command, on_verdict: VerdictCallback,
               on_done: DoneCallback) -> Ticket:
        def done(outcome: Outcome) -> None:
            on_done(outcome)
            self._after_done()

        return self._robot.submit(command, on_verdict, done)

    def hold(self) -> None:
        self._robot.hold()

    def close(self) -> None:
        self._robot.close()
