"""Standard tools read the executor's stream: ffprobe and ffmpeg see HEVC 640x480 at 30 fps."""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
from telegrasp.executor.video.config import VideoConfig
from telegrasp.executor.video.encoder import EncoderThread
from telegrasp.executor.video.server import TsServer

pytestmark = pytest.mark.skipif(
    shutil.which("ffprobe") is None or shutil.which("ffmpeg") is None,
    reason="ffprobe/ffmpeg not installed (Debian: apt-get install -y ffmpeg)",
)


@pytest.fixture
def stream_port() -> Iterator[int]:
    cfg = VideoConfig()
    enc = EncoderThread(cfg)
    srv = TsServer(cfg, "127.0.0.1", 0, on_join=enc.request_keyframe)
    enc.add_sink(srv)
    enc.start()
    srv.start()
    stop = threading.Event()
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)

    def feed() -> None:
        # Capture times on the exact 30 Hz grid: on a loaded machine the wake-ups
        # jitter, and ffprobe guesses r_frame_rate from the timestamps (28.8 fps once).
        t0 = time.time()
        i = 0
        while not stop.wait(1 / 30):
            enc.submit(np.roll(base, 4 * i, axis=1), t0 + i / 30)
            i += 1

    t = threading.Thread(target=feed, name="video-test-feeder")
    t.start()
    try:
        yield srv.address[1]
    finally:
        stop.set()
        t.join()
        enc.close()
        srv.close()


# A 30 frames/s stream encoded here and decoded by ffprobe and ffmpeg at once: beside
# another busy test it took 72 s instead of 14 s.
@pytest.mark.realtime
def test_ffprobe_and_ffmpeg_read_the_stream(stream_port: int, tmp_path: Path) -> None:
    url = f"tcp://127.0.0.1:{stream_port}"
    probe = subprocess.run(
        ["ffprobe", "-v", "error", "-show_streams", "-show_format", "-of", "json", url],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert probe.returncode == 0, probe.stderr
    info = json.loads(probe.stdout)
    assert info["format"]["format_name"] == "mpegts"
    (video,) = [s for s in info["streams"] if s["codec_type"] == "video"]
    assert video["codec_name"] == "hevc"
    assert (video["width"], video["height"]) == (640, 480)
    assert video["r_frame_rate"] == "30/1"

    out = tmp_path / "out.mp4"
    rec = subprocess.run(
        ["ffmpeg", "-y", "-v", "error", "-i", url, "-frames:v", "30", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert rec.returncode == 0, rec.stderr
    check = subprocess.run(
        ["ffprobe", "-v", "error", "-count_frames", "-show_streams", "-of", "json", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    (saved,) = json.loads(check.stdout)["streams"]
    assert int(saved["nb_read_frames"]) == 30
    assert (saved["width"], saved["height"]) == (640, 480)
