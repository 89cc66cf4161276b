"""``telegrasp demo`` when one of its processes dies.

A killed executor ends the demo at once with the reason and a failure exit
status (not after ``--max-s``); a killed demo takes the executor and the
executor's encoder process with it, and their ports are free again.  Each test
starts the real demo (executor subprocess, commander, ``--decoder cca`` so no
calibration runs), about 10-20 s on a loaded 2-core machine: marked slow.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

psutil = pytest.importorskip("psutil", reason="psutil watches the demo's process tree")
ROOT = Path(__file__).resolve().parents[1]
MAX_S = 240.0  # far longer than the demo may take to notice a death


def test_exit_description_names_the_signal_or_the_code():
    from telegrasp.lab.demo import exit_description

    assert exit_description(-9) == "signal 9"
    assert exit_description(3) == "exit code 3"
    assert exit_description(0) == "exit code 0"


class Demo:
    """``telegrasp demo`` in a subprocess; its stderr is collected by a thread."""

    def __init__(self, out: Path) -> None:
        cmd = [sys.executable, "-m", "telegrasp.lab", "demo", "--decoder", "cca", "--gaze-s", "1",
               "--max-s", str(MAX_S), "--out", str(out)]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        self.err: list[str] = []
        self.seen: dict[int, object] = {}
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.err.append(line)
            if "executor ready" in line:
                self._ready.set()

    def wait_ready(self, timeout_s: float = 120.0) -> None:
        if not self._ready.wait(timeout_s):
            raise AssertionError("the demo's executor did not get ready:\n" + "".join(self.err))

    def descendants(self) -> list:
        procs = psutil.Process(self.proc.pid).children(recursive=True)
        self.seen.update((p.pid, p) for p in procs)
        return procs

    def kill_all(self) -> None:
        """Clean up whatever is left (a test that failed must not leave processes behind)."""
        try:
            self.descendants()
        except psutil.NoSuchProcess:
            pass
        # the resource tracker last, once it has had a moment to free the shared memory
        for p in sorted(self.seen.values(), key=_is_tracker):
            try:
                if _is_tracker(p) and not _gone([p], 3.0):
                    continue
                p.kill()  # psutil checks that the pid is still that process
            except psutil.NoSuchProcess:
                pass
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(30)


def _is_tracker(p) -> bool:
    try:
        return "resource_tracker" in " ".join(p.cmdline())
    except psutil.NoSuchProcess:
        return False


def _executor(procs: list):
    return next(p for p in procs if "executor" in " ".join(p.cmdline()))


def _gone(procs: list, timeout_s: float) -> list:
    """The processes of ``procs`` still alive (zombies count as dead) after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    alive = procs
    while time.monotonic() < deadline:
        alive = []
        for p in procs:
            try:
                if p.status() != psutil.STATUS_ZOMBIE:
                    alive.append(p)
            except psutil.NoSuchProcess:
                pass
        if not alive:
            break
        time.sleep(0.2)
    return alive


@pytest.mark.slow
def test_a_killed_executor_ends_the_demo_at_once_with_the_reason(tmp_path):
    demo = Demo(tmp_path / "demo")
    try:
        demo.wait_ready()
        time.sleep(1.0)  # the session is running
        killed = time.monotonic()
        os.kill(_executor(demo.descendants()).pid, signal.SIGKILL)
        try:
            out, _ = demo.proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            pytest.fail("the demo did not notice its executor dying in 60 s")
        took = time.monotonic() - killed
    finally:
        demo.kill_all()
    assert demo.proc.returncode != 0
    assert "executor exited (signal 9)" in out, out + "".join(demo.err)
    assert "time limit" not in out
    assert took < 30.0, f"{took:.1f} s"  # a few seconds; the margin is for a busy machine


@pytest.mark.slow
def test_a_killed_demo_takes_its_executor_and_encoder_with_it(tmp_path):
    demo = Demo(tmp_path / "demo")
    try:
        demo.wait_ready()
        procs = demo.descendants()
        ex = _executor(procs)
        port = int(ex.cmdline()[ex.cmdline().index("--bind") + 1].rsplit(":", 1)[1])
        assert len(procs) >= 2, procs  # the executor and its encoder process (at least)
        demo.proc.kill()
        demo.proc.wait(10)
        alive = _gone(procs, 20.0)
        assert not alive, [" ".join(p.cmdline()) for p in alive]
        # the command (UDP) and video (TCP) ports are free for the next run
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u, \
                socket.socket(socket.AF_INET, socket.SOCK_STREAM) as t:
            u.bind(("127.0.0.1", port))
            t.bind(("127.0.0.1", port + 1))
    finally:
        demo.kill_all()
