"""Assemble and run one executor: robot, command server and video pipeline.

The CLI (``telegrasp executor``), the demo and the benchmarks call
:func:`run_executor`; it returns when ``stop`` is set, after closing every
part in reverse order of starting.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Callable

from executor.config import ExecutorConfig
from executor.robots import create_robot
from protocol.aio import ServerHandle, start_server
from shared.config import format_host_port, is_loopback, parse_host_port

log = logging.getLogger(__name__)


async def run_executor(
    config: ExecutorConfig,
    key: bytes | None,
    stop: asyncio.Event,
    on_ready: Callable[[ServerHandle, tuple[str, int] | None], None] | None = None,
) -> None:
    """Serve until ``stop`` is set.

    ``on_ready(server, video_address)`` is called once everything listens.
    """
    host, port = parse_host_port(config.bind)
    if key is None:
        if is_loopback(host):
            log.warning(
                "no key configured: any local process can move the robot "
                "(set network.key_file or TELEGRASP_KEY)"
            )
        else:
            log.warning(
                "no key configured and bound to %s: ANYONE who can reach this address "
                "can move the robot; configure a pre-shared key",
                host,
            )
    if config.video_enabled and not config.robot.render:
        # the camera renders through PyBullet's EGL plugin, loaded with the scene
        config = config.model_copy(
            update={"robot": config.robot.model_copy(update={"render": True})}
        )
    loop = asyncio.get_running_loop()
    robot = await loop.run_in_executor(None, create_robot, config)
    pipeline = None
    server = None
    try:
        video_address = None
        if config.video_enabled:
            from executor.video.pipeline import VideoPipeline

            pipeline = VideoPipeline(
                config.video, config.camera, bind=config.video.resolve_bind(config.bind)
            )
            pipeline.start()
            pipeline.attach(robot)  # type: ignore[arg-type]  # PyBulletRobot hosts periodic hooks
            video_address = pipeline.address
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
        if pipeline is not None:
            pipeline.close()
        await loop.run_in_executor(None, robot.close)
        log.info("executor stopped")
