"""A source at another rate or with another montage than configured stops the session at once.

The decoder's references and filters are built for one rate: a 250 Hz amplifier
run with ``eeg.expected_rate_hz = 500`` must not start a session at all.
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
from pathlib import Path

import pytest
from robot_double import RecordingRobot
from telegrasp.commander.config import CommanderConfig
from telegrasp.commander.loop import run_commander
from telegrasp.commander.signal.online import StreamMismatch
from telegrasp.protocol.aio import start_server
from telegrasp.protocol.config import NetworkConfig

ROOT = Path(__file__).resolve().parents[1]
KEY = b"0123456789abcdef0123"


def _config(port: int, **eeg: object) -> CommanderConfig:
    return CommanderConfig.model_validate({
        "executor": f"127.0.0.1:{port}",
        "decoder": {"method": "cca", "steps_s": [1.0]},
        "gui": {"width": 320, "height": 180},
        "eeg": eeg,
    })


async def _session(**eeg: object):
    robot = RecordingRobot()
    server = await start_server(robot, "127.0.0.1", 0, NetworkConfig(), KEY)
    try:
        return await asyncio.wait_for(
            run_commander(_config(server.address[1], **eeg), KEY, use_video=False, max_s=3.0),
            timeout=30.0)
    finally:
        server.close()
        robot.close()


def test_a_source_at_another_rate_stops_the_session() -> None:
    # The virtual subject streams at 250 Hz; before the fix expected_rate_hz was never
    # looked at and the session ran its 3 s with 500 Hz configured.
    with pytest.raises(StreamMismatch, match=r"250\.0 Hz.*500\.0 Hz"):
        asyncio.run(_session(expected_rate_hz=500.0))


def test_a_source_with_another_montage_stops_the_session() -> None:
    with pytest.raises(StreamMismatch, match="channel count"):
        asyncio.run(_session(expected_channels=["Oz", "O1"]))


def test_the_commander_cli_says_so_in_one_line() -> None:
    env = dict(os.environ, TELEGRASP_COMMANDER__EEG__EXPECTED_RATE_HZ="500")
    out = subprocess.run(
        [sys.executable, "-m", "telegrasp.lab", "commander", "--no-video", "--display",
         "headless", "--executor", "127.0.0.1:9", "--max-s", "3", "--log-level", "error"],
        capture_output=True, text=True, cwd=ROOT, env=env, timeout=120)
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), out.stderr
    assert "250.0 Hz" in lines[0] and "500.0 Hz" in lines[0] and "Traceback" not in out.stderr
