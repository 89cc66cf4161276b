"""The RTSP push: a minimal RTSP server in the test records what the executor publishes.

No media server is installed here (MediaMTX is not packaged for Debian or PyPI),
so the test plays the server's side of RFC 2326 ``ANNOUNCE``/``SETUP``/``RECORD``
with interleaved RTP over TCP, and checks the SDP and the RTP packets that arrive.
"""

from __future__ import annotations

import logging
import re
import shutil
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
from telegrasp.executor.video.config import VideoConfig
from telegrasp.executor.video.encoder import EncoderThread
from telegrasp.executor.video.rtsp import RtspPusher, ffmpeg_command

pytestmark = pytest.mark.skipif(
    shutil.which("ffmpeg") is None,
    reason="the RTSP push runs ffmpeg, which is not installed (Debian: apt-get install -y ffmpeg)",
)


class FakeRtspServer:
    """Accepts one publisher at a time; records methods, the SDP and RTP packets."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(4)
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.methods: list[str] = []
        self.sdp = ""
        self.rtp: list[bytes] = []
        self.sessions = 0
        self.hang_up_after: int | None = None  # close a session after this many RTP packets
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="video-test-rtsp")
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            self.sessions += 1
            try:
                self._session(conn)
            except OSError:
                pass
            finally:
                conn.close()

    def _session(self, conn: socket.socket) -> None:
        conn.settimeout(0.1)
        buf = b""
        n_rtp = 0
        while not self._stop.is_set():
            try:
                data = conn.recv(65536)
            except TimeoutError:
                continue
            if not data:
                return
            buf += data
            while buf:
                if buf[:1] == b"$":
                    if len(buf) < 4:
                        break
                    size = int.from_bytes(buf[2:4], "big")
                    if len(buf) < 4 + size:
                        break
                    if buf[1] == 0:
                        self.rtp.append(buf[4 : 4 + size])
                        n_rtp += 1
                    buf = buf[4 + size :]
                    if self.hang_up_after is not None and n_rtp >= self.hang_up_after:
                        self.hang_up_after = None
                        return
                    continue
                end = buf.find(b"\r\n\r\n")
                if end < 0:
                    break
                head = buf[:end].decode()
                length = (
                    int(m.group(1))
                    if (m := re.search(r"Content-Length: *(\d+)", head, re.I))
                    else 0
                )
                if len(buf) < end + 4 + length:
                    break
                body = buf[end + 4 : end + 4 + length].decode()
                buf = buf[end + 4 + length :]
                method = head.split(" ", 1)[0]
                cseq = re.search(r"CSeq: *(\d+)", head, re.I).group(1)  # type: ignore[union-attr]
                self.methods.append(method)
                extra = ""
                if method == "OPTIONS":
                    extra = "Public: OPTIONS, ANNOUNCE, SETUP, RECORD, TEARDOWN\r\n"
                elif method == "ANNOUNCE":
                    self.sdp = body
                elif method == "SETUP":
                    extra = "Transport: RTP/AVP/TCP;unicast;interleaved=0-1\r\nSession: 4711\r\n"
                elif method in ("RECORD", "TEARDOWN"):
                    extra = "Session: 4711\r\n"
                conn.sendall(f"RTSP/1.0 200 OK\r\nCSeq: {cseq}\r\n{extra}\r\n".encode())

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


@pytest.fixture
def rtsp_server() -> Iterator[FakeRtspServer]:
    srv = FakeRtspServer()
    yield srv
    srv.close()


def wait_for(cond, timeout: float = 10.0) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return bool(cond())


def run_push(cfg: VideoConfig, until, timeout: float = 15.0) -> RtspPusher:  # type: ignore[no-untyped-def]
    enc = EncoderThread(cfg)
    pusher = RtspPusher(cfg, on_need_key=enc.request_keyframe)
    enc.add_sink(pusher)
    enc.start()
    pusher.start()
    rng = np.random.default_rng(1)
    base = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    try:
        end = time.monotonic() + timeout
        i = 0
        while time.monotonic() < end and not until(pusher):
            enc.submit(np.roll(base, 3 * i, axis=0), time.time())
            i += 1
            time.sleep(1 / 30)
    finally:
        pusher.close()
        enc.close()
    return pusher


def test_push_announces_hevc_and_sends_rtp(rtsp_server: FakeRtspServer) -> None:
    cfg = VideoConfig(rtsp_url=f"rtsp://127.0.0.1:{rtsp_server.port}/telegrasp")
    pusher = run_push(cfg, lambda p: len(rtsp_server.rtp) >= 40)
    assert rtsp_server.methods[:4] == ["OPTIONS", "ANNOUNCE", "SETUP", "RECORD"]
    assert "H265/90000" in rtsp_server.sdp
    pt = int(re.search(r"a=rtpmap:(\d+) H265", rtsp_server.sdp).group(1))  # type: ignore[union-attr]
    assert all(p[0] >> 6 == 2 and p[1] & 0x7F == pt for p in rtsp_server.rtp)  # RTP v2, H.265 PT
    nal_types = {(p[12] >> 1) & 0x3F for p in rtsp_server.rtp}
    assert 39 in nal_types or 49 in nal_types  # the stamp SEI or fragmentation units arrive
    st = pusher.stats()
    assert st.sessions == 1 and st.frames_sent >= 10 and st.failures == 0


def test_push_retries_when_the_server_is_absent_or_hangs_up(
    rtsp_server: FakeRtspServer, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="telegrasp.executor.video.rtsp")
    rtsp_server.hang_up_after = 20
    cfg = VideoConfig(rtsp_url=f"rtsp://127.0.0.1:{rtsp_server.port}/x", rtsp_retry_s=0.2)
    pusher = run_push(cfg, lambda p: rtsp_server.sessions >= 2 and len(rtsp_server.rtp) > 30)
    st = pusher.stats()
    assert st.sessions >= 2 and st.failures >= 1
    assert rtsp_server.sessions >= 2
    assert "retrying" in caplog.text


def test_missing_ffmpeg_is_a_clear_error() -> None:
    cfg = VideoConfig(rtsp_url="rtsp://127.0.0.1:1/x", rtsp_ffmpeg="no-such-ffmpeg")
    with pytest.raises(FileNotFoundError, match="rtsp_ffmpeg 'no-such-ffmpeg'"):
        RtspPusher(cfg)


def test_unreachable_server_never_blocks_the_encoder() -> None:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    cfg = VideoConfig(rtsp_url=f"rtsp://127.0.0.1:{port}/x", rtsp_retry_s=0.1)
    pusher = run_push(cfg, lambda p: p.stats().failures >= 3, timeout=10.0)
    st = pusher.stats()
    assert st.failures >= 3 and "refused" in (st.last_error or "").lower()


def test_close_returns_when_ffmpeg_stops_reading(tmp_path: Path) -> None:
    """An ffmpeg stuck on a stalled server neither reads its input nor obeys SIGTERM."""
    stuck = tmp_path / "stuck-ffmpeg"
    stuck.write_text(
        f"#!{sys.executable}\n"
        "import signal, time\n"
        "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
        "time.sleep(30)\n"
    )
    stuck.chmod(0o755)
    cfg = VideoConfig(rtsp_url="rtsp://127.0.0.1:1/x", rtsp_ffmpeg=str(stuck))
    enc = EncoderThread(cfg)
    pusher = RtspPusher(cfg, on_need_key=enc.request_keyframe)
    enc.add_sink(pusher)
    enc.start()
    pusher.start()
    rng = np.random.default_rng(2)
    try:
        # Noise encodes to far more than the 64 KiB pipe: the first write blocks.
        for _ in range(10):
            enc.submit(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), time.time())
            time.sleep(1 / 30)
        assert wait_for(lambda: pusher.stats().sessions == 1, 5.0)
        time.sleep(0.3)
        assert pusher.stats().frames_sent == 0  # still blocked in the first write
    finally:
        enc.close()
        closer = threading.Thread(target=pusher.close, name="video-test-close", daemon=True)
        t0 = time.monotonic()
        closer.start()
        closer.join(10.0)
    took = time.monotonic() - t0
    # Before, close() waited for the writer's lock forever; now SIGTERM, 1 s grace, SIGKILL.
    assert not closer.is_alive(), "RtspPusher.close() hangs"
    assert took < 5.0, took
    assert not pusher.stats().running


def test_ffmpeg_gets_an_rtsp_io_timeout() -> None:
    cmd = ffmpeg_command("ffmpeg", "rtsp://h:8554/x", timeout_s=2.5)
    assert cmd[cmd.index("-timeout") + 1] == "2500000"  # µs
    assert cmd.index("-timeout") > cmd.index("rtsp") and cmd[-1] == "rtsp://h:8554/x"


def test_an_ffmpeg_that_takes_no_input_is_restarted(tmp_path: Path) -> None:
    """A stalled server stops ffmpeg reading; the push gives up on it and starts afresh."""
    stuck = tmp_path / "stuck-ffmpeg"
    stuck.write_text(f"#!{sys.executable}\nimport time\ntime.sleep(30)\n")  # never reads
    stuck.chmod(0o755)
    cfg = VideoConfig(
        rtsp_url="rtsp://127.0.0.1:1/x",
        rtsp_ffmpeg=str(stuck),
        rtsp_timeout_s=0.3,
        rtsp_retry_s=0.1,
    )
    enc = EncoderThread(cfg)
    pusher = RtspPusher(cfg, on_need_key=enc.request_keyframe)
    enc.add_sink(pusher)
    enc.start()
    pusher.start()
    rng = np.random.default_rng(3)
    base = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)  # noise: big frames
    try:
        end = time.monotonic() + 15.0
        i = 0
        while time.monotonic() < end and pusher.stats().sessions < 2:
            enc.submit(np.roll(base, 5 * i, axis=1), time.time())
            i += 1
            time.sleep(1 / 30)
    finally:
        pusher.close()
        enc.close()
    st = pusher.stats()
    # Before, the first ffmpeg held the push for as long as it lived.
    assert st.sessions >= 2 and st.failures >= 1, st
    assert "exit code -9" in (st.last_error or ""), st.last_error
