"""The CLI around the protocol: sys-info, send against a live executor, bench protocol."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "telegrasp.lab"]


def _run(*args, timeout=120, env=None):
    return subprocess.run(
        [*CLI, *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_sys_info_json():
    out = _run("sys-info", "--json", "-")
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)  # the whole of standard output: no library's greeting
    for key in ("telegrasp", "python", "numpy", "pybullet", "av", "optional"):
        assert key in info
    assert "pylsl" in info["optional"]
    version = _run("--version")
    assert version.returncode == 0 and version.stdout == f"telegrasp {info['telegrasp']}\n"


def test_send_refuses_bad_body_locally():
    out = _run("send", "127.0.0.1:9", "[O,T,x,500]")
    assert out.returncode == 2 and "OUT_OF_RANGE" in out.stderr


def test_send_reports_no_answer():
    out = _run("send", f"127.0.0.1:{_free_udp_port()}", "[S]", "--timeout", "2")
    # which deadline passed: the acknowledgement's, not --timeout (the completion's)
    assert out.returncode == 3 and "no acknowledgement" in out.stdout
    assert "within the command deadline of 1 s" in out.stdout


@pytest.fixture
def live_executor(tmp_path):
    """A real `telegrasp executor` process (PyBullet robot, no video) with a key."""
    key = tmp_path / "key"
    key.write_text("cli-test-key-0123456789")
    key.chmod(0o600)
    port = _free_udp_port()
    proc = subprocess.Popen(
        [*CLI, "executor", "--bind", f"127.0.0.1:{port}", "--no-video", "--key-file", str(key)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.monotonic() + 90
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if "executor ready" in line or time.monotonic() > deadline:
            break
    if proc.poll() is not None or "executor ready" not in "".join(lines):
        proc.kill()
        pytest.fail("executor did not start:\n" + "".join(lines))
    yield port, key
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0, proc.stdout.read()


def test_send_drives_live_executor(live_executor):
    port, key = live_executor
    out = _run("send", f"127.0.0.1:{port}", "[O,T,x,50]", "[O,T,y,-50]", "--key-file", str(key))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "[O,T,x,50]: done; at (50.0, 0.0, 200.0)" in out.stdout
    assert "[O,T,y,-50]: done; at (50.0, -50.0, 200.0)" in out.stdout
    # the wrong key gets no answer and does not move the robot
    bad = key.parent / "bad"
    bad.write_text("not-the-key-at-all-0123456789")
    bad.chmod(0o600)
    out = _run("send", f"127.0.0.1:{port}", "[O,T,x,-50]", "--key-file", str(bad))
    assert out.returncode == 3
    out = _run("send", f"127.0.0.1:{port}", "[S]", "--key-file", str(key))
    assert "at (50.0, -50.0, 200.0)" in out.stdout


def test_bench_protocol_prints_json_last(tmp_path):
    path = tmp_path / "p.json"
    out = _run("bench", "protocol", "--commands", "50", "--json", str(path))
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result == json.loads(path.read_text())
    for key in ("rtt_ms", "rtt_auth_ms"):
        assert set(result[key]) >= {"p50", "p99", "max"}
        assert 0 < result[key]["p50"] <= result[key]["p99"] <= result[key]["max"]
    assert result["parse_per_s"] > 1000
