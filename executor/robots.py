"""Robot backends by name, imported lazily so a broken optional one breaks only itself."""

from __future__ import annotations

from concurrent.futures import Future
from typing import TYPE_CHECKING, Callable, Protocol, runtime_checkable

from telegrasp.protocol.robot_port import Robot

if TYPE_CHECKING:
    from telegrasp.executor.config import ExecutorConfig
    from telegrasp.executor.robot.world import WorldState


@runtime_checkable
class KeepsWorld(Protocol):
    """A robot whose world can be kept in a state file (``telegrasp executor --state``)."""

    def capture_world(self) -> Future[WorldState]:
        """The world as the robot finds it next, without waiting for it.

        Taken after every command submitted before the call has been decided
        and before any submitted after it, so that the sequence numbers read
        at the same moment name exactly the commands it has seen.
        """
        ...


def _pybullet(config: ExecutorConfig, world: WorldState | None) -> Robot:
    from telegrasp.executor.robot.pybullet_robot import PyBulletRobot

    # The perception renders from the video camera's pose and projects its
    # marker pixels into the stream's frame, so that they land on the objects
    # in the stream.
    return PyBulletRobot(config.robot, camera=config.camera,
                         stream_size=(config.video.width, config.video.height), world=world)


#: name -> factory taking the ExecutorConfig and a world to go on with (or None); a
#: backend that cannot take a world raises ValueError when it is given one
BACKENDS: dict[str, Callable[[ExecutorConfig, WorldState | None], Robot]] = {
    "pybullet": _pybullet
}


def create_robot(config: ExecutorConfig, world: WorldState | None = None) -> Robot:
    """Build the robot named by ``config.backend``, going on with ``world`` if given.

    Raises
    ------
    ValueError
        For an unknown backend name, listing the known ones; for a world that
        does not fit the scene.
    """
    factory = BACKENDS.get(config.backend)
    if factory is None:
        raise ValueError(
            f"executor.backend {config.backend!r} is unknown; known: {', '.join(BACKENDS)}"
        )
    return factory(config, world)
