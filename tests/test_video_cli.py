"""``telegrasp video-view`` and ``telegrasp bench video``."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from telegrasp.executor.video.config import VideoConfig
from telegrasp.executor.video.encoder import EncoderThread
from telegrasp.executor.video.server import TsServer
from telegrasp.lab.cli import app
from typer.testing import CliRunner


def test_video_view_prints_receiver_stats() -> None:
    cfg = VideoConfig()
    enc = EncoderThread(cfg)
    srv = TsServer(cfg, "127.0.0.1", 0, on_join=enc.request_keyframe)
    enc.add_sink(srv)
    enc.start()
    srv.start()
    stop = threading.Event()

    def feed() -> None:
        i = 0
        while not stop.wait(1 / 30):
            img = np.zeros((480, 640, 3), np.uint8)
            img[:, (8 * i) % 600 :][:, :40] = 200
            enc.submit(img, time.time())
            i += 1

    t = threading.Thread(target=feed, name="video-test-feeder")
    t.start()
    try:
        result = CliRunner().invoke(
            app, ["video-view", f"127.0.0.1:{srv.address[1]}", "--seconds", "1.5", "--every", "0.5"]
        )
    finally:
        stop.set()
        t.join()
        enc.close()
        srv.close()
    assert result.exit_code == 0, result.output
    lines = [json.loads(x) for x in result.stdout.splitlines() if x.startswith("{")]
    assert len(lines) >= 2 and lines[-1]["frames_decoded"] > 0 and lines[-1]["connected"]


def test_video_view_rejects_a_bad_address() -> None:
    result = CliRunner().invoke(app, ["video-view", "nonsense", "--seconds", "0.1"])
    assert result.exit_code != 0
    assert "HOST:PORT" in result.output


@pytest.mark.slow
def test_bench_video_reports_the_required_keys(tmp_path: Path) -> None:
    out = tmp_path / "video.json"
    result = CliRunner().invoke(
        app,
        ["bench", "video", "--frames", "30", "--joins", "1", "--scene", "dev", "--json", str(out)],
    )
    assert result.exit_code == 0, result.output
    last = json.loads(result.stdout.strip().splitlines()[-1])
    assert last == json.loads(out.read_text())
    for key in ("latency_ms", "join_ms", "recovery_ms", "frames_lost", "corrupt_frames_shown"):
        assert key in last
    assert set(last["latency_ms"]) == {"p50", "p95", "p99"}
    assert last["frames_measured"] == 30 and last["corrupt_frames_shown"] == 0
    assert last["recovery_ms"] is not None and last["receiver"]["streams"] == 2
