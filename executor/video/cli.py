"""CLI of the video path: ``telegrasp bench video`` and ``telegrasp video-view``."""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from shared.report import emit_json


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
                help="'robot' (executor.robot's scene; default when importable) or 'dev' "
                "(executor.video.devscene).",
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
        from tqdm import tqdm

        from executor.video.bench import run_bench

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
    ) -> None:
        """Receive an executor's video stream and print the receiver's stats as JSON lines."""
        import logging

        from commander.video.config import VideoReceiverConfig
        from commander.video.receiver import VideoReceiver

        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
        try:
            cfg = VideoReceiverConfig(url=address)
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from None
        rx = VideoReceiver(cfg)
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
