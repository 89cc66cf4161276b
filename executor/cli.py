"""``telegrasp executor``: the robot host."""

from __future__ import annotations

import asyncio
import signal
from pathlib import Path

import typer
from telegrasp.shared.config import ConfigError, load_config
from telegrasp.shared.logs import setup_logging


def register(app: typer.Typer, bench: typer.Typer) -> None:
    @app.command("executor")
    def executor(
        config: Path | None = typer.Option(
            None,
            "--config",
            "-c",
            help="TOML file with an [executor] table (default configs/executor.toml).",
        ),
        bind: str | None = typer.Option(
            None, "--bind", help="UDP HOST:PORT for commands [default 127.0.0.1:47800]."
        ),
        video_bind: str | None = typer.Option(
            None,
            "--video-bind",
            help="TCP HOST:PORT for the HEVC stream [default: command port + 1].",
        ),
        no_video: bool = typer.Option(
            False, "--no-video", help="Do not render or stream the camera."
        ),
        scenario: Path | None = typer.Option(
            None, "--scenario", help="Scenario TOML (objects, boxes)."
        ),
        key_file: Path | None = typer.Option(
            None, "--key-file", help="File with the pre-shared HMAC key (or set TELEGRASP_KEY)."
        ),
        log_level: str = typer.Option("info", "--log-level", help="debug, info, warning or error."),
        insecure_no_key: bool = typer.Option(
            False,
            "--insecure-no-key",
            help="Serve beyond loopback without a key: anyone who can reach the ports can move "
            "the robot and watch its camera. An isolated test network only.",
        ),
    ) -> None:
        """Run the executor: PyBullet robot, UDP command server and camera stream.

        Precedence: defaults < TOML file < TELEGRASP_EXECUTOR__* environment < these flags.
        Stop with Ctrl-C (the robot holds, the stream closes).
        """
        from telegrasp.executor.config import ExecutorConfig
        from telegrasp.executor.runner import run_executor

        setup_logging(log_level)
        overrides: dict = {"bind": bind, "video_enabled": False if no_video else None}
        if video_bind is not None:
            overrides["video"] = {"bind": video_bind}
        if scenario is not None:
            overrides["robot"] = {"scenario": str(scenario)}
        if key_file is not None:
            overrides["network"] = {"key_file": str(key_file)}
        try:
            cfg = load_config(ExecutorConfig, "executor", path=config, overrides=overrides)
            key = cfg.network.load_key()
        except (ConfigError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None

        async def main() -> None:
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
            await run_executor(cfg, key, stop, insecure_no_key=insecure_no_key)

        try:
            asyncio.run(main())
        except (ValueError, OSError) as exc:  # bad scenario, port in use, ...
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None
