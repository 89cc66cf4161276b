"""The rehearsal rig: the whole system on one screen, the subject seeing only its pixels.

As a lab would rehearse a session without a person: an X server (Xvfb :95),
the executor, a virtual subject that watches the screen and follows the
marker stream (``telegrasp simulate-eeg --watch-screen``), then the paper's
calibration in a window with its EEG over LSL, then the commander in a
window on the calibration, its simulated operator publishing the block it
intends.  The calibration must succeed and the commander must finish the
task.  Nothing but pixels and markers reaches the subject; nothing but LSL
reaches the calibration and the commander.

The screen is 1280x720 and both windows have a 960x540 canvas: the windows
fit on the screen unscaled, and compositing, recording and presenting a quarter
of the default canvas's pixels keeps the GUI at its refresh rate on a small
machine (a GUI that drops frames shows the subject a flicker it cannot follow,
as it would show a person).
"""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from telegrasp.lab.demo import free_port_pair
from test_screen_watch import xvfb

ROOT = Path(__file__).resolve().parents[1]
DISPLAY = ":95"


def _tail(path: Path, n: int = 3000) -> str:
    return path.read_text(errors="replace")[-n:] if path.exists() else "(no log)"


class Background:
    """A command in the background, its output in a log file; stopped at the end."""

    def __init__(self, args: list[str], log: Path, env: dict[str, str], cwd: Path) -> None:
        self.log = log
        self._out = open(log, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "telegrasp.lab", *args], cwd=cwd,
                                     env=env, stdout=self._out, stderr=subprocess.STDOUT)

    def wait_for(self, text: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in _tail(self.log, 10**6):
                return
            if self.proc.poll() is not None:
                pytest.fail(f"{self.log.name}: exited with {self.proc.returncode} before "
                            f"{text!r}:\n{_tail(self.log)}")
            time.sleep(0.1)
        pytest.fail(f"{self.log.name}: no {text!r} within {timeout} s:\n{_tail(self.log)}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._out.close()


def _run(args: list[str], log: Path, env: dict[str, str], cwd: Path,
         timeout: float) -> subprocess.CompletedProcess[bytes]:
    with open(log, "wb") as out:
        try:
            return subprocess.run([sys.executable, "-m", "telegrasp.lab", *args], cwd=cwd,
                                  env=env, stdout=out, stderr=subprocess.STDOUT,
                                  timeout=timeout, check=False)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{log.name}: still running after {timeout} s:\n{_tail(log)}")


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.timeout(1200)
def test_rig_calibrates_over_the_screen_then_finishes_the_task(tmp_path: Path) -> None:
    pytest.importorskip("pylsl")
    pytest.importorskip("pygame")
    eeg_name = f"rig-eeg-{uuid.uuid4().hex[:8]}"
    env = dict(os.environ, DISPLAY=DISPLAY, LSLAPICFG=str(ROOT / "configs" / "lsl_api.cfg"),
               PYGAME_HIDE_SUPPORT_PROMPT="1", TELEGRASP_COMMANDER__EEG__LSL__NAME=eeg_name)
    env.pop("SDL_VIDEODRIVER", None)
    key = tmp_path / "key"
    key.write_text(secrets.token_urlsafe(32) + "\n")
    key.chmod(0o600)
    port = free_port_pair()
    canvas = ["--width", "960", "--height", "540"]
    with xvfb(DISPLAY, "1280x720x24"):
        # the executor stands for the robot's host: on this one it yields the CPU to the
        # commander's display (docs/lab.md)
        executor = Background(["executor", "--bind", f"127.0.0.1:{port}", "--key-file", str(key),
                               "--log-level", "info", "--beside-commander"],
                              tmp_path / "executor.log", env, tmp_path)
        subject = Background(["simulate-eeg", "--watch-screen", DISPLAY, "--markers",
                              "telegrasp-markers", "--unit", "microvolts", "--name", eeg_name],
                             tmp_path / "subject.log", env, tmp_path)
        try:
            subject.wait_for("publishing LSL stream", 60)
            executor.wait_for("executor ready", 120)
            cal = _run(["calibrate", "--source", "lsl", "--lsl-name", eeg_name, "--display",
                        "window", *canvas, "--trials", "18", "--out", "cal.npz", "--json",
                        "cal.json"],
                       tmp_path / "calibrate.log", env, tmp_path, timeout=400)
            assert cal.returncode == 0, _tail(tmp_path / "calibrate.log")
            assert (tmp_path / "cal.npz").exists()
            report = json.loads((tmp_path / "cal.json").read_text())
            assert report, report
            com = _run(["commander", "--executor", f"127.0.0.1:{port}", "--key-file", str(key),
                        "--eeg", "lsl", "--display", "window", *canvas, "--calibration",
                        "cal.npz", "--decoder", "tdca",
                        "--operator", "standing_cylinder", "--record", "runs", "--json",
                        "summary.json", "--max-s", "480"],
                       tmp_path / "commander.log", env, tmp_path, timeout=600)
            summary_path = tmp_path / "summary.json"
            assert summary_path.exists(), _tail(tmp_path / "commander.log")
            summary = json.loads(summary_path.read_text())
            assert summary["success"] is True, (summary, _tail(tmp_path / "commander.log"))
            assert com.returncode == 0, _tail(tmp_path / "commander.log")
        finally:
            subject.stop()
            executor.stop()
        # the subject saw both windows (the calibration's, then the commander's)
        # and followed both sessions' marker streams
        log = _tail(tmp_path / "subject.log", 10**6)
        assert "watched the screen" in log, log[-3000:]
        assert log.count("following marker stream") >= 2, log[-3000:]
