"""An executor without a key stays on loopback unless told, loudly, otherwise.

Without a key anyone who can reach the command port can move the robot, and
anyone who can reach the video port can watch the lab.  So a non-loopback
bind of either port without a key refuses to start, with a one-line error
that says how to set a key, unless ``--insecure-no-key`` is given (then a
banner in the log).  The check runs before the robot or any server exists.
"""

from __future__ import annotations

import asyncio
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
import telegrasp.executor.runner as runner
from telegrasp.executor.config import ExecutorConfig
from telegrasp.protocol.config import KEY_ENV
from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parents[1]
KEY = b"bind-test-key-0123456789abcdef"


def _cfg(bind: str, video_bind: str | None = None, video: bool = True) -> ExecutorConfig:
    return ExecutorConfig(bind=bind, video_enabled=video, video={"bind": video_bind})


@pytest.mark.parametrize(
    "cfg,exposed",
    [
        (_cfg("0.0.0.0:47800"), "udp://0.0.0.0:47800"),
        (_cfg("[::]:47800", video=False), "udp://[::]:47800"),
        (_cfg("robot-host.lan:47800", video=False), "udp://robot-host.lan:47800"),
        (_cfg("127.0.0.1:47800", "0.0.0.0:47801"), "tcp://0.0.0.0:47801"),
    ],
    ids=["ipv4-any", "ipv6-any", "hostname", "video-only"],
)
def test_unkeyed_exposed_bind_is_refused(cfg, exposed):
    with pytest.raises(ValueError) as err:
        runner.check_exposure(cfg, None)
    message = str(err.value)
    assert exposed in message
    for hint in ("--key-file", "TELEGRASP_KEY", "--insecure-no-key", "chmod 600"):
        assert hint in message
    assert "\n" not in message


@pytest.mark.parametrize(
    "cfg",
    [
        _cfg("127.0.0.1:47800"),
        _cfg("localhost:47800", "[::1]:47801"),
        _cfg("127.0.0.1:0", "0.0.0.0:47801", video=False),  # no video server: nothing there
        _cfg("127.0.0.1:47800", ""),  # the TCP server is off
    ],
    ids=["loopback", "localhost-and-v6", "video-off", "tcp-off"],
)
def test_loopback_needs_no_key(cfg, caplog):
    with caplog.at_level(logging.WARNING, logger="telegrasp.executor.runner"):
        runner.check_exposure(cfg, None)
    assert "INSECURE" not in caplog.text


def test_a_key_allows_any_bind():
    runner.check_exposure(_cfg("0.0.0.0:47800", "0.0.0.0:47801"), KEY)


def test_insecure_no_key_starts_with_a_banner(caplog):
    with caplog.at_level(logging.WARNING, logger="telegrasp.executor.runner"):
        runner.check_exposure(_cfg("0.0.0.0:47800"), None, insecure_no_key=True)
    banner = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(banner) >= 3
    assert "INSECURE" in caplog.text and "udp://0.0.0.0:47800" in caplog.text
    assert "tcp://0.0.0.0:47801" in caplog.text


def test_run_executor_refuses_before_the_robot_exists(monkeypatch):
    made = []
    monkeypatch.setattr(runner, "create_robot", lambda config: made.append(config))

    async def main() -> None:
        stop = asyncio.Event()
        stop.set()
        await runner.run_executor(_cfg("0.0.0.0:0", video=False), None, stop)

    with pytest.raises(ValueError, match="no key"):
        asyncio.run(main())
    assert made == [], "the robot was created for an executor that must not start"


def test_cli_flag_reaches_the_runner(monkeypatch):
    """``--insecure-no-key`` is passed through (the runner itself is a stand-in here)."""
    from telegrasp.lab.cli import app

    seen = {}

    async def fake_run(cfg, key, stop, on_ready=None, *, insecure_no_key=False):
        seen.update(bind=cfg.bind, key=key, insecure=insecure_no_key)

    monkeypatch.setattr(runner, "run_executor", fake_run)
    monkeypatch.delenv(KEY_ENV, raising=False)
    out = CliRunner().invoke(app, ["executor", "--bind", "0.0.0.0:47800", "--no-video",
                                   "--insecure-no-key"])
    assert out.exit_code == 0, out.output
    assert seen == {"bind": "0.0.0.0:47800", "key": None, "insecure": True}


def test_cli_refuses_unkeyed_wildcard_bind_in_one_line():
    env = {k: v for k, v in os.environ.items() if k != KEY_ENV}
    out = subprocess.run(
        [sys.executable, "-m", "telegrasp.lab", "executor", "--bind", "0.0.0.0:0", "--no-video"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
    )
    assert out.returncode == 2, out.stdout + out.stderr
    lines = out.stderr.strip().splitlines()
    assert lines[-1].startswith("error: no key configured"), out.stderr
    assert "--insecure-no-key" in lines[-1] and "Traceback" not in out.stderr
    assert "executor ready" not in out.stdout + out.stderr


def test_beside_the_commander_the_executor_yields_the_cpu(monkeypatch):
    """``--beside-commander``: no raised priorities for physics and encoder, and the
    process lowered (the rehearsal rig's executor shares the commander's cores)."""
    from telegrasp.executor import cli as executor_cli
    from telegrasp.lab.cli import app

    seen, yielded = {}, []

    async def fake_run(cfg, key, stop, on_ready=None, *, insecure_no_key=False):
        seen.update(robot=cfg.robot.raise_priority, video=cfg.video.raise_priority,
                    video_bind=cfg.video.bind)

    monkeypatch.setattr(runner, "run_executor", fake_run)
    monkeypatch.setattr(executor_cli, "yield_the_cpu", lambda: yielded.append(True))
    monkeypatch.delenv(KEY_ENV, raising=False)
    out = CliRunner().invoke(app, ["executor", "--bind", "127.0.0.1:47800", "--insecure-no-key",
                                   "--video-bind", "127.0.0.1:47809", "--beside-commander"])
    assert out.exit_code == 0, out.output
    assert seen == {"robot": False, "video": False, "video_bind": "127.0.0.1:47809"}
    assert yielded == [True]
    seen.clear()
    yielded.clear()
    out = CliRunner().invoke(app, ["executor", "--bind", "127.0.0.1:47800", "--insecure-no-key"])
    assert out.exit_code == 0, out.output
    assert seen["robot"] is True and seen["video"] is True and yielded == []


def test_yield_the_cpu_lowers_the_process_and_its_children():
    code = ("import os, subprocess, sys; from telegrasp.executor.cli import yield_the_cpu; "
            "before = os.nice(0); yield_the_cpu(); "
            "child = subprocess.run([sys.executable, '-c', 'import os; print(os.nice(0))'], "
            "capture_output=True, text=True).stdout.strip(); "
            "print(before, os.nice(0), child)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=60, check=True)
    before, now, child = map(int, out.stdout.split())
    assert now == min(19, before + 10) and child == now
