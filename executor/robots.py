"""Robot backends by name, imported lazily so a broken optional one breaks only itself."""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

from telegrasp.protocol.robot_port import Robot

if TYPE_CHECKING:
    from telegrasp.executor.config import ExecutorConfig


def _pybullet(config: ExecutorConfig) -> Robot:
    from telegrasp.executor.robot.pybullet_robot import PyBulletRobot

    # The perception renders from the video camera's pose and projects its
    # marker pixels into the stream's frame, so that they land on the objects
    # in the stream.
    return PyBulletRobot(config.robot, camera=config.camera,
                         stream_size=(config.video.width, config.video.height))


#: name -> factory taking the ExecutorConfig
BACKENDS: dict[str, Callable[[ExecutorConfig], Robot]] = {"pybullet": _pybullet}


def create_robot(config: ExecutorConfig) -> Robot:
    """Build the robot named by ``config.backend``.

    Raises
    ------
    ValueError
        For an unknown backend name, listing the known ones.
    """
    factory = BACKENDS.get(config.backend)
    if factory is None:
        raise ValueError(
            f"executor.backend {config.backend!r} is unknown; known: {', '.join(BACKENDS)}"
        )
    return factory(config)
