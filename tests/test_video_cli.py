"""``telegrasp video-view`` and ``telegrasp bench video``."""

from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from telegrasp.commander.video.relay import TsRelay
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


# -- the relay behind ``video-view --serve`` ---------------------------------------------


def _connect(relay: TsRelay) -> socket.socket:
    sock = socket.create_connection(relay.address, timeout=5)
    sock.settimeout(5)
    return sock


def _read_exactly(sock: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            break
        data += chunk
    return data


def _wait(cond, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def test_the_relay_starts_a_client_at_a_start_piece() -> None:
    relay = TsRelay("127.0.0.1", 0)
    relay.start()
    try:
        relay.publish(b"before", False)  # no start yet: nobody would get this
        early = _connect(relay)
        assert _wait(lambda: relay.clients == 1)
        relay.publish(b"middle", False)
        relay.publish(b"KEY1", True)
        relay.publish(b"d1", False)
        assert _read_exactly(early, 6) == b"KEY1d1"
        late = _connect(relay)  # joins mid-GOP: gets the GOP so far at once
        assert _read_exactly(late, 6) == b"KEY1d1"
        relay.publish(b"d2", False)
        assert _read_exactly(early, 2) == b"d2" and _read_exactly(late, 2) == b"d2"
    finally:
        relay.close()
    assert early.recv(10) == b"" and late.recv(10) == b""  # closed cleanly
    early.close()
    late.close()


def test_the_relay_drops_a_client_that_does_not_read() -> None:
    relay = TsRelay("127.0.0.1", 0, max_queue_bytes=64 * 1024, max_lag_s=30)
    relay.start()
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.connect(relay.address)
    reader = _connect(relay)
    got = bytearray()
    piece = bytes(188 * 20)
    try:
        assert _wait(lambda: relay.clients == 2)
        relay.publish(b"K" * 188, True)
        for _ in range(400):  # ~1.5 MB: far beyond the stalled client's buffers and queue
            relay.publish(piece, False)
            while True:
                try:
                    reader.settimeout(0.0)
                    chunk = reader.recv(1 << 16)
                except BlockingIOError:
                    break
                got += chunk
            time.sleep(0.001)
        assert _wait(lambda: relay.dropped_slow == 1 and relay.clients == 1)
        reader.settimeout(5)
        total = 188 + 400 * len(piece)
        got += _read_exactly(reader, total - len(got))
        assert len(got) == total and got.startswith(b"K" * 188)
    finally:
        relay.close()
        stalled.close()
        reader.close()


def test_the_relay_serves_on_loopback_only() -> None:
    with pytest.raises(ValueError, match="loopback"):
        TsRelay("0.0.0.0", 0)


def test_the_relay_feeder_re_serves_the_received_bytes_from_a_keyframe() -> None:
    from telegrasp.commander.video.ts import PACKET
    from telegrasp.executor.video.encoder import HevcTsEncoder

    frames = []

    def encode() -> None:
        enc = HevcTsEncoder(VideoConfig(), stream_id=0x5EED)
        try:
            for i in range(5):
                img = np.zeros((480, 640, 3), np.uint8)
                img[:, 40 * i:][:, :40] = 200
                frames.extend(enc.encode(img, time.time() + i / 30, force_key=(i == 3)))
        finally:
            enc.close()

    # On a thread of its own, as the executor does: x265 on the main thread leaves
    # numpy's LAPACK failing ("SVD did not converge") in later tests of this process.
    worker = threading.Thread(target=encode, name="video-test-encoder")
    worker.start()
    worker.join()
    assert [f.key for f in frames] == [True, False, False, True, False]
    stream = b"".join(f.ts for f in frames)
    pat = next(k for k in range(0, len(stream), PACKET) if stream[k + 1:k + 3] == b"\x40\x00")
    relay = TsRelay("127.0.0.1", 0)
    relay.start()
    feed = relay.feeder()
    split = len(frames[0].ts) + len(frames[1].ts) + 100  # mid-packet, before the second key
    feed(stream[:split], True)
    try:
        client = _connect(relay)  # joins mid-GOP: gets it from the first keyframe's PAT
        assert _wait(lambda: relay.clients == 1)
        feed(stream[split:], False)
        got = _read_exactly(client, len(stream) - pat)
        assert got == stream[pat:]
    finally:
        relay.close()
        client.close()
