"""Assemble and run one executor: robot, command server and video pipeline.

The CLI (``telegrasp executor``), the demo and the benchmarks call
:func:`run_executor`; it returns when ``stop`` is set, after closing every
part in reverse order of starting.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Callable

from telegrasp.executor.config import ExecutorConfig
from telegrasp.executor.robots import create_robot
from telegrasp.protocol.aio import ServerHandle, start_server
from telegrasp.protocol.config import KEY_HOWTO
from telegrasp.shared.config import format_host_port, is_loopback, parse_host_port

log = logging.getLogger(__name__)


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
) -> None:
    """Serve until ``stop`` is set.

    ``on_ready(server, video_address)`` is called once everything listens.
    Without a key, a bind beyond loopback is refused (:func:`check_exposure`)
    before the robot or any server exists, unless ``insecure_no_key``.
    """
    check_exposure(config, key, insecure_no_key)
    host, port = parse_host_port(config.bind)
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
            from telegrasp.executor.video.pipeline import VideoPipeline

            pipeline = VideoPipeline(
                config.video, config.camera, bind=config.video.resolve_bind(config.bind), key=key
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
