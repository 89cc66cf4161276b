"""The RTSP push against a real RTSP server that was not written here: FFmpeg's listener.

``ffmpeg -rtsp_flags listen -i rtsp://127.0.0.1:PORT/cam -c copy -f mpegts out.ts``
accepts the executor's ANNOUNCE/RECORD and writes what it receives; ``ffprobe``
must read HEVC 640x480 at 30 fps from the file.  Skipped (with the reason) where
ffmpeg is not installed.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from telegrasp.executor.video.config import VideoConfig
from telegrasp.executor.video.encoder import EncoderThread
from telegrasp.executor.video.rtsp import RtspPusher

pytestmark = pytest.mark.skipif(
    shutil.which("ffmpeg") is None or shutil.which("ffprobe") is None,
    reason="needs ffmpeg and ffprobe (Debian: apt-get install -y ffmpeg)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _listening(port: int) -> bool:
    """Whether a socket listens on ``port``: read from /proc, since FFmpeg's listener takes
    exactly one connection and a probing connect would be it."""
    want = f":{port:04X} "
    try:
        rows = Path("/proc/net/tcp").read_text().splitlines()[1:]
    except OSError:  # no /proc: give it time instead
        time.sleep(1.0)
        return True
    return any(want in row.split()[1] + " " and row.split()[3] == "0A" for row in rows)


def _feed(enc: EncoderThread, n: int, seed: int,
          each: Callable[[int], None] | None = None) -> None:
    """``n`` moving noise frames at 30 fps on a fixed grid (as a camera's clock)."""
    base = np.random.default_rng(seed).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    t0 = time.monotonic()
    for i in range(n):
        enc.submit(np.roll(base, 4 * i, axis=1), time.time())
        time.sleep(max(0.0, t0 + (i + 1) / 30 - time.monotonic()))
        if each is not None:
            each(i)


def test_ffmpegs_own_rtsp_listener_receives_the_hevc_push(tmp_path: Path) -> None:
    port = _free_port()
    out = tmp_path / "out.ts"
    listener = subprocess.Popen(
        ["ffmpeg", "-hide_banner", "-loglevel", "error", "-rtsp_flags", "listen",
         "-timeout", "20", "-i", f"rtsp://127.0.0.1:{port}/cam", "-c", "copy", "-f", "mpegts",
         str(out)], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 10
        while not _listening(port):
            assert listener.poll() is None, listener.stderr.read() if listener.stderr else ""
            assert time.monotonic() < deadline, "ffmpeg did not listen"
            time.sleep(0.05)
        cfg = VideoConfig(rtsp_url=f"rtsp://127.0.0.1:{port}/cam")
        enc = EncoderThread(cfg)
        pusher = RtspPusher(cfg, on_need_key=enc.request_keyframe)
        enc.add_sink(pusher)
        enc.start()
        pusher.start()
        try:
            _feed(enc, 90, seed=3)  # 3 s
            # the encoder and the pusher may still be working through the fed frames on a
            # loaded machine (CI counted 39 sent at this point once)
            until = time.monotonic() + 5.0
            while pusher.stats().frames_sent <= 60 and time.monotonic() < until:
                time.sleep(0.05)
            assert pusher.stats().frames_sent > 60, pusher.stats()
        finally:
            pusher.close()
            enc.close()
        listener.wait(timeout=20)  # the push ended: the listener finishes its file
    finally:
        if listener.poll() is None:
            listener.terminate()
            listener.wait(timeout=10)
    probe = subprocess.run(["ffprobe", "-v", "error", "-show_streams", "-count_frames", "-of",
                            "json", str(out)], capture_output=True, text=True, timeout=60)
    assert probe.returncode == 0, probe.stderr
    (video,) = json.loads(probe.stdout)["streams"]
    assert video["codec_name"] == "hevc"
    assert (video["width"], video["height"]) == (640, 480)
    num, den = (int(x) for x in video["avg_frame_rate"].split("/"))
    assert abs(num / den - 30.0) < 1.5, video["avg_frame_rate"]  # frames stamped as captured
    assert int(video["nb_read_frames"]) > 45


@pytest.mark.skipif(shutil.which("mediamtx") is None,
                    reason="no mediamtx binary on PATH (https://github.com/bluenviron/mediamtx)")
def test_mediamtx_serves_the_push_to_a_second_reader(tmp_path: Path) -> None:
    port = _free_port()
    conf = tmp_path / "mediamtx.yml"
    conf.write_text(f"rtspAddress: 127.0.0.1:{port}\nrtmp: no\nhls: no\nwebrtc: no\nsrt: no\n"
                    "paths:\n  all_others:\n")
    server = subprocess.Popen(["mediamtx", str(conf)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 10
        while not _listening(port):
            assert server.poll() is None and time.monotonic() < deadline, "mediamtx is not up"
            time.sleep(0.05)
        cfg = VideoConfig(rtsp_url=f"rtsp://127.0.0.1:{port}/cam")
        enc = EncoderThread(cfg)
        pusher = RtspPusher(cfg, on_need_key=enc.request_keyframe)
        enc.add_sink(pusher)
        enc.start()
        pusher.start()
        readers: list[subprocess.Popen[str]] = []

        def join(i: int) -> None:
            if i == 45:  # a viewer joins the running stream through the server
                readers.append(subprocess.Popen(
                    ["ffprobe", "-v", "error", "-rtsp_transport", "tcp", "-show_streams",
                     "-of", "json", f"rtsp://127.0.0.1:{port}/cam"],
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))

        try:
            _feed(enc, 150, seed=4, each=join)
            (reader,) = readers
            out, err = reader.communicate(timeout=30)
        finally:
            pusher.close()
            enc.close()
        assert reader.returncode == 0, err
        (video,) = json.loads(out)["streams"]
        assert video["codec_name"] == "hevc" and (video["width"], video["height"]) == (640, 480)
    finally:
        server.terminate()
        server.wait(timeout=10)
