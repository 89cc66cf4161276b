"""CLI of the video path: ``telegrasp bench video`` and ``telegrasp video-view``."""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from telegrasp.shared.report import emit_json

if TYPE_CHECKING:
    from telegrasp.commander.video.receiver import VideoReceiver
    from telegrasp.executor.video.server import TsServer


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"{text!r} is not WIDTHxHEIGHT, e.g. 320x240") from None
    if w < 16 or h < 16:
        raise typer.BadParameter(f"{text!r}: at least 16x16")
    return w, h


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add the video commands to the ``telegrasp`` app."""

    @bench.command("video")
    def bench_video(
        json_path: Annotated[
            Path | None, typer.Option("--json", help="Also write the JSON result to this file.")
        ] = None,
        frames: Annotated[
            int,
            typer.Option(
                "--frames", min=30, help="Frames of steady streaming to measure (30 fps)."
            ),
        ] = 300,
        scene: Annotated[
            str | None,
            typer.Option(
                "--scene",
                help="'robot' (telegrasp.executor.robot's scene; default when importable) or 'dev' "
                "(telegrasp.executor.video.devscene).",
            ),
        ] = None,
        render: Annotated[
            str,
            typer.Option(
                "--render", help="Render size WIDTHxHEIGHT, scaled to the 640x480 stream."
            ),
        ] = "320x240",
        joins: Annotated[int, typer.Option("--joins", min=1, help="Mid-stream joins to time.")] = 5,
        verbose: Annotated[
            bool, typer.Option("--verbose", help="Log the two processes' video events (stderr).")
        ] = False,
    ) -> None:
        """Executor (scene, camera, HEVC encoder, TCP server) and commander receiver as two
        processes on loopback: latency, render/encode/decode time, join, restart recovery,
        frames lost, corrupt frames shown, CPU share."""
        from telegrasp.lab.videobench import run_bench
        from tqdm import tqdm

        if scene not in (None, "robot", "dev"):
            raise typer.BadParameter(f"--scene {scene!r}: use 'robot' or 'dev'")
        bar = tqdm(total=None, file=sys.stderr, bar_format="{desc}", leave=False)

        def progress(msg: str) -> None:
            bar.set_description_str(f"bench video: {msg}")

        try:
            result = run_bench(
                frames=frames,
                scene=scene,
                render=_size(render),
                joins=joins,
                progress=progress,
                log_level=logging.INFO if verbose else logging.WARNING,
            )
        finally:
            bar.close()
        lat = result["latency_ms"] or {}
        typer.echo(
            f"latency p50/p95/p99 {lat.get('p50')}/{lat.get('p95')}/{lat.get('p99')} ms, "
            f"join {result['join_ms']} ms, recovery {result['recovery_ms']} ms, "
            f"lost {result['frames_lost']}, corrupt shown {result['corrupt_frames_shown']}"
        )
        emit_json(result, json_path)

    @app.command("video-view")
    def video_view(
        address: Annotated[
            str, typer.Argument(help="The executor's video stream, HOST:PORT or tcp://HOST:PORT.")
        ],
        seconds: Annotated[
            float,
            typer.Option("--seconds", min=0.0, help="Stop after this long (0: until Ctrl-C)."),
        ] = 0.0,
        every: Annotated[
            float, typer.Option("--every", min=0.1, help="Print stats this often, s.")
        ] = 1.0,
        serve: Annotated[
            str | None,
            typer.Option(
                "--serve",
                help="Also re-serve the received stream, plain MPEG-TS with no hello, on this "
                "loopback HOST:PORT (e.g. 127.0.0.1:47811), for ffplay tcp://HOST:PORT.",
            ),
        ] = None,
        key_file: Annotated[
            Path | None,
            typer.Option(
                "--key-file",
                help="Pre-shared key file, when the executor has one (or TELEGRASP_KEY).",
            ),
        ] = None,
    ) -> None:
        """Receive an executor's video stream and print the receiver's stats as JSON lines.

        With a key (--key-file or TELEGRASP_KEY) it passes the video hello as a viewer.
        --serve hands the stream on to standard tools that cannot authenticate.
        """
        import logging

        from telegrasp.commander.video.config import VideoReceiverConfig
        from telegrasp.commander.video.receiver import VideoReceiver
        from telegrasp.protocol.config import NetworkConfig
        from telegrasp.protocol.video_auth import Role
        from telegrasp.shared.config import format_host_port, is_loopback, parse_host_port

        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
        try:
            cfg = VideoReceiverConfig(url=address)
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from None

        def fail(message: str) -> typer.Exit:
            typer.echo(f"error: {message}", err=True)
            return typer.Exit(2)

        try:
            key = NetworkConfig(key_file=key_file).load_key()
        except ValueError as exc:
            raise fail(str(exc)) from None
        try:
            relay_at = None if serve is None else parse_host_port(serve)
        except ValueError as exc:
            raise fail(f"--serve {serve}: {exc}") from None
        if relay_at is not None and not is_loopback(relay_at[0]):
            raise fail(
                f"--serve {serve}: the re-served stream has no authentication, so it is "
                "offered on a loopback address only (127.0.0.1 or ::1)"
            )
        rx = VideoReceiver(cfg, key=key, role=Role.VIEWER)
        relay = None
        if relay_at is not None:
            try:
                relay = _relay(rx, relay_at)
            except OSError as exc:
                raise fail(f"--serve {serve}: {exc.strerror or exc}") from None
            typer.echo(
                f"re-serving the stream as plain MPEG-TS on tcp://{format_host_port(*relay.address)}",
                err=True,
            )
        rx.start()
        end = time.monotonic() + seconds if seconds else float("inf")
        try:
            while time.monotonic() < end:
                time.sleep(min(every, max(0.0, end - time.monotonic())))
                typer.echo(json.dumps(rx.stats().as_dict()))
        except KeyboardInterrupt:
            pass
        finally:
            rx.close()
            if relay is not None:
                relay.close()


def _relay(rx: VideoReceiver, at: tuple[str, int]) -> TsServer:
    """A plain TS server on ``at`` fed with the stream bytes ``rx`` receives (started)."""
    from telegrasp.commander.video.ts import TsSegmenter
    from telegrasp.executor.video.config import VideoConfig
    from telegrasp.executor.video.server import TsServer

    # Without a hello and on loopback: what ffplay and ffprobe read.
    server = TsServer(VideoConfig(), at[0], at[1])
    segmenter = TsSegmenter()

    def on_bytes(data: bytes, fresh: bool) -> None:
        if fresh:
            segmenter.reset()
        for piece, start in segmenter.feed(data):
            server.publish(piece, start)

    rx.add_stream_listener(on_bytes)
    server.start()
    return server
