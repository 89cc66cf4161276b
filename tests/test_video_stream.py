"""Executor encoder + TCP server and commander receiver over loopback, with faults."""

from __future__ import annotations

import logging
import socket
import threading
import time
from typing import Callable, Iterator

import numpy as np
import pytest
from telegrasp.commander.video.config import VideoReceiverConfig
from telegrasp.commander.video.receiver import DecodedFrame, VideoReceiver
from telegrasp.executor.video.config import VideoConfig
from telegrasp.executor.video.encoder import EncoderThread, HevcTsEncoder
from telegrasp.executor.video.server import TsServer

FPS = 30.0


def pattern(i: int, w: int = 640, h: int = 480) -> np.ndarray:
    """A moving bar over a gradient; every frame differs."""
    img = np.empty((h, w, 3), np.uint8)
    img[..., 0] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
    img[..., 1] = np.linspace(0, 255, h, dtype=np.uint8)[:, None]
    img[..., 2] = 80
    x = (i * 12) % (w - 40)
    img[:, x : x + 40] = 255
    return img


PATTERNS = [pattern(i) for i in range(50)]


def wait_for(cond: Callable[[], object], timeout: float = 10.0, every: float = 0.01) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(every)
    return bool(cond())


@pytest.fixture(autouse=True)
def _video_threads_end() -> Iterator[None]:
    yield
    assert wait_for(
        lambda: not [t for t in threading.enumerate() if t.name.startswith("video-")], 3.0
    ), [t.name for t in threading.enumerate()]


class Executor:
    """Encoder thread + TS server + a feeder thread submitting frames at 30 Hz."""

    def __init__(self, config: VideoConfig, port: int = 0) -> None:
        self.encoder = EncoderThread(config)
        self.server = TsServer(config, "127.0.0.1", port, on_join=self.encoder.request_keyframe)
        self.encoder.add_sink(self.server)
        self.encoder.start()
        self.server.start()
        self.port = self.server.address[1]
        self.submitted: dict[int, np.ndarray] = {}
        self._stop = threading.Event()
        self._feeder = threading.Thread(target=self._feed, name="video-test-feeder")
        self._feeder.start()

    def _feed(self) -> None:
        i = 0
        while not self._stop.wait(1 / FPS):
            self.encoder.submit(PATTERNS[i % len(PATTERNS)], time.time())
            i += 1

    def close(self) -> None:
        self._stop.set()
        self._feeder.join()
        self.encoder.close()
        self.server.close()


@pytest.fixture
def executor() -> Iterator[Executor]:
    ex = Executor(VideoConfig())
    yield ex
    ex.close()


RX = VideoReceiverConfig(reconnect_s=0.05)


def receiver(port: int, config: VideoReceiverConfig = RX) -> VideoReceiver:
    rx = VideoReceiver(config, ("127.0.0.1", port))
    rx.start()
    return rx


def best_match(rgb: np.ndarray) -> float:
    """Mean absolute difference to the closest source pattern."""
    return min(float(np.abs(rgb.astype(int) - p.astype(int)).mean()) for p in PATTERNS)


def test_frames_arrive_in_order_with_latency_and_true_colours(executor: Executor) -> None:
    rx = receiver(executor.port)
    got: list[DecodedFrame] = []
    rx.add_listener(got.append)
    try:
        assert wait_for(lambda: len(got) >= 20)
    finally:
        rx.close()
    seqs = [f.seq for f in got]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # nothing lost on TCP
    assert got[0].key
    f = got[-1]
    assert f.rgb.shape == (480, 640, 3) and f.rgb.dtype == np.uint8
    assert not f.rgb.flags.writeable
    assert best_match(f.rgb) < 8.0  # the image survived encode/decode
    assert 0.0 < f.latency_s < 2.0
    st = rx.stats()
    assert st.frames_decoded >= 20 and st.lost == 0 and st.decode_errors == 0
    assert st.latency_ms is not None and st.latency_ms["p50"] > 0
    assert executor.encoder.stats().forced_keyframes >= 1


async def test_event_loop_gets_the_newest_frame(executor: Executor) -> None:
    rx = receiver(executor.port)
    try:
        first = await rx.next_frame(timeout=10)
        assert first is not None
        newer = await rx.next_frame(after=first.index, timeout=10)
        assert newer is not None and newer.index > first.index
        assert newer.capture_time > first.capture_time
        assert await rx.next_frame(after=10**9, timeout=0.05) is None  # times out cleanly
        seen = []
        async for frame in rx.frames():
            seen.append(frame.index)
            if len(seen) == 3:
                break
        assert seen == sorted(seen) and seen[0] > newer.index
    finally:
        rx.close()


async def test_close_ends_a_pending_next_frame() -> None:
    import asyncio

    rx = receiver(free_port())  # nothing there: no frame will ever come
    waiting = asyncio.ensure_future(rx.next_frame())  # no timeout
    await asyncio.sleep(0.05)
    assert not waiting.done()
    rx.close()
    # Before, the waiter was left pending forever.
    assert await asyncio.wait_for(waiting, 2.0) is None
    assert await asyncio.wait_for(rx.next_frame(), 2.0) is None  # and after close, at once


@pytest.mark.parametrize("gop_cache", [True, False])
def test_second_viewer_joins_mid_stream_quickly(gop_cache: bool) -> None:
    ex = Executor(VideoConfig(gop_cache=gop_cache))
    rx1 = receiver(ex.port)
    try:
        assert wait_for(lambda: rx1.latest() is not None)
        time.sleep(0.5)  # mid-GOP
        t0 = time.monotonic()
        rx2 = VideoReceiver(RX, ("127.0.0.1", ex.port))
        got: list[DecodedFrame] = []
        rx2.add_listener(got.append)
        rx2.start()
        try:
            assert wait_for(lambda: got, 5.0)
            join = time.monotonic() - t0
            assert join < 2.0  # the benchmark measures it; this only catches a missing keyframe
            st = rx2.stats()
            assert st.skipped_waiting_key <= 1 and st.decode_errors == 0
            if gop_cache:
                # It decoded the replayed GOP (from its half-second-old keyframe) and
                # caught up: a fresh frame is shown at once. On a quiet machine that is
                # the very first frame shown; on a loaded one the keyframe may arrive
                # alone and be shown first, so the test asks for catching up quickly
                # (CI once read the stats when 4 of the replayed frames were in).
                assert wait_for(lambda: rx2.stats().frames_received > 5, 2.0)
                assert wait_for(lambda: any(f.latency_s < 0.4 for f in got), 1.0)
            else:
                assert got[0].key  # it started at the forced keyframe
            # One forced keyframe per join either way, as DESIGN §2 asks.
            assert wait_for(lambda: ex.encoder.stats().forced_keyframes >= 2, 3.0)
        finally:
            rx2.close()
    finally:
        rx1.close()
        ex.close()


def test_executor_restart_is_survived(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="telegrasp.commander.video.receiver")
    ex = Executor(VideoConfig())
    port = ex.port
    rx = receiver(port)
    try:
        assert wait_for(lambda: rx.latest() is not None)
        ex.close()
        assert wait_for(lambda: rx.stale, 3.0)
        old = rx.latest()
        time.sleep(0.3)
        assert rx.latest() is old and rx.stale  # frozen on the last good frame
        ex = Executor(VideoConfig(), port=port)
        t0 = time.monotonic()
        assert wait_for(lambda: rx.latest().stream_id != old.stream_id, 5.0)
        assert time.monotonic() - t0 < 3.0
        st = rx.stats()
        # a loaded machine may add a silence reconnect; what matters is that the
        # receiver moved on to the restarted executor's stream
        assert st.connects >= 2 and st.streams >= 2 and not st.stale
        assert "reconnecting" in caplog.text
    finally:
        rx.close()
        ex.close()


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_port_where_nothing_listens_keeps_trying(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="telegrasp.commander.video.receiver")
    port = free_port()
    rx = receiver(port, VideoReceiverConfig(reconnect_s=0.05, retry_log_every_s=0.2))
    try:
        assert wait_for(lambda: rx.stats().connect_failures >= 5, 5.0)
        st = rx.stats()
        assert not st.connected and st.stale and "refused" in (st.last_error or "").lower()
        assert wait_for(lambda: "still trying" in caplog.text, 3.0)
        ex = Executor(VideoConfig(), port=port)
        try:
            assert wait_for(lambda: rx.latest() is not None, 5.0)
            assert "connected to" in caplog.text
        finally:
            ex.close()
    finally:
        rx.close()


def test_a_server_that_hangs_up_at_once_is_not_hammered() -> None:
    """Accept-and-close (a full executor): the receiver backs off, not reconnecting at once."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(16)
    srv.settimeout(0.05)
    accepted = [0]
    stop = threading.Event()

    def run() -> None:
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            accepted[0] += 1
            conn.close()

    cfg = VideoReceiverConfig(reconnect_s=0.05, reconnect_max_s=0.4)
    t = threading.Thread(target=run, name="video-test-hangup")
    t.start()
    try:
        rx = receiver(srv.getsockname()[1], cfg)
        try:
            time.sleep(1.0)
            st = rx.stats()
        finally:
            rx.close()
    finally:
        stop.set()
        t.join()
        srv.close()
    # 0.05, 0.1, 0.2, 0.4, 0.4 s apart: about 5 in a second (before: over 10 000 in 0.5 s).
    assert 2 <= st.connects <= 10 and accepted[0] <= 10, (st.connects, accepted[0])
    assert st.connect_failures == 0 and "closed" in (st.last_error or "")


def test_a_full_server_refuses_quietly_and_the_viewer_backs_off(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO, logger="telegrasp.executor.video.server")
    ex = Executor(VideoConfig(max_viewers=1))
    rx1 = receiver(ex.port)
    rx2: VideoReceiver | None = None
    try:
        assert wait_for(lambda: rx1.latest() is not None)
        rx2 = receiver(ex.port, VideoReceiverConfig(reconnect_s=0.05, reconnect_max_s=0.4))
        assert wait_for(lambda: ex.server.stats().refused >= 1, 5.0)
        time.sleep(1.0)
        refused = ex.server.stats().refused
        assert rx2.latest() is None
    finally:
        if rx2 is not None:
            rx2.close()
        rx1.close()
        ex.close()
    assert refused <= 12, refused
    warnings = [r for r in caplog.records if "refusing viewer" in r.getMessage()]
    assert len(warnings) == 1, len(warnings)  # rate-limited: one per REFUSAL_LOG_EVERY_S


def serve_once(chunks: list[bytes]) -> tuple[int, threading.Thread]:
    """A one-shot TCP server that sends ``chunks`` (one per frame, paced) and closes."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def run() -> None:
        conn, _ = srv.accept()
        for chunk in chunks:
            conn.sendall(chunk)
            time.sleep(0.02)  # paced like a live stream, so every frame is shown
        time.sleep(0.3)
        conn.close()
        srv.close()

    t = threading.Thread(target=run, name="video-test-once")
    t.start()
    return srv.getsockname()[1], t


def encode_stream(n: int, key_at: tuple[int, ...] = ()) -> list:
    enc = HevcTsEncoder(VideoConfig(keyint=30), stream_id=5)
    t0 = time.time()
    try:
        out = []
        for i in range(n):
            out += enc.encode(PATTERNS[i], t0 + i / FPS, force_key=i in key_at)
        return out
    finally:
        enc.close()


def test_stream_cut_mid_frame_never_shows_the_partial_frame() -> None:
    frames = encode_stream(12, key_at=(10,))
    cut = frames[10].ts[: len(frames[10].ts) // 2]
    port, t = serve_once([f.ts for f in frames[:10]] + [cut])
    rx = receiver(port, VideoReceiverConfig(reconnect_s=5.0))
    shown: list[DecodedFrame] = []
    rx.add_listener(shown.append)
    try:
        assert wait_for(lambda: rx.stats().damaged >= 1, 5.0)
    finally:
        rx.close()
        t.join()
    assert [f.seq for f in shown] == list(range(10))
    assert rx.latest().seq == 9


def test_damage_freezes_until_the_next_keyframe() -> None:
    frames = encode_stream(20, key_at=(12,))
    packets = frames[5].ts
    broken = packets[:188] + packets[376:] if len(packets) > 376 else b""  # frame 5 loses data
    port, t = serve_once([f.ts for f in frames[:5]] + [broken] + [f.ts for f in frames[6:]])
    rx = receiver(port, VideoReceiverConfig(reconnect_s=5.0))
    shown: list[DecodedFrame] = []
    rx.add_listener(shown.append)
    try:
        assert wait_for(lambda: len(shown) >= 13, 5.0)
    finally:
        rx.close()
        t.join()
    assert [f.seq for f in shown] == [0, 1, 2, 3, 4] + list(range(12, 20))
    st = rx.stats()
    assert st.skipped_waiting_key >= 6 and (st.damaged + st.gaps) >= 1


def test_a_corrupt_frame_while_catching_up_keeps_the_good_one_before_it() -> None:
    """Decoded good frame waiting to be shown, then the decoder flags the next corrupt."""
    from telegrasp.commander.video.ts import TsDemuxer

    units = list(TsDemuxer().feed(b"".join(f.ts for f in encode_stream(2))))  # one per frame
    rx = VideoReceiver(RX, ("127.0.0.1", 9))  # not started: its thread's steps by hand
    decoder = rx._handle(units[0], None)  # the keyframe: decoded, pending (catching up)
    assert rx._pending is not None and decoder is not None

    class CorruptFrame:
        is_corrupt = True

    class FlagsCorrupt:
        def decode(self, packet: object) -> list:
            return [CorruptFrame()]

    assert rx._handle(units[1], FlagsCorrupt()) is None  # type: ignore[arg-type]
    # Before, the pending good frame was thrown away, neither shown nor counted.
    shown = rx.latest()
    assert shown is not None and shown.seq == 0 and shown.key
    st = rx.stats()
    assert st.rejected_corrupt == 1 and st.frames_decoded == 1 and st.dropped == 0


def test_garbage_before_the_stream_is_skipped() -> None:
    """Whatever answers on the port first (junk, another protocol), the TS is found in it."""
    frames = encode_stream(8)
    rng = np.random.default_rng(3)
    junk = [b"HTTP/1.1 400 Bad Request\r\n\r\n", rng.integers(0, 256, 5000, np.uint8).tobytes()]
    port, t = serve_once(junk + [f.ts for f in frames])
    rx = receiver(port, VideoReceiverConfig(reconnect_s=5.0))
    shown: list[DecodedFrame] = []
    rx.add_listener(shown.append)
    try:
        assert wait_for(lambda: len(shown) >= 8, 5.0)
    finally:
        rx.close()
        t.join()
    assert [f.seq for f in shown] == list(range(8))
    assert rx.stats().decode_errors == 0


def test_bad_viewers_do_not_disturb_a_good_one(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="telegrasp.executor.video.server")
    ex = Executor(VideoConfig(viewer_queue_bytes=64 * 1024, viewer_sndbuf_bytes=4096))
    rx = receiver(ex.port)
    hog: socket.socket | None = None
    try:
        assert wait_for(lambda: rx.latest() is not None)
        # Connects and vanishes.
        for _ in range(3):
            socket.create_connection(("127.0.0.1", ex.port)).close()
        # Sends garbage (and keeps reading nothing).
        junk = socket.create_connection(("127.0.0.1", ex.port))
        junk.sendall(b"GET / HTTP/1.1\r\n\r\n" + bytes(range(256)) * 40)
        # Never reads: tiny receive buffer so the server's queue fills.
        hog = socket.socket()
        hog.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        hog.connect(("127.0.0.1", ex.port))
        n0 = rx.stats().frames_decoded
        assert wait_for(lambda: ex.server.stats().dropped_slow >= 1, 15.0)
        junk.close()
        time.sleep(0.5)
        n1 = rx.stats().frames_decoded
        st = ex.server.stats()
        assert st.garbage_bytes > 0 and st.closed_by_peer >= 3
        assert "too slow" in caplog.text
        # The good viewer kept receiving at the frame rate all along.
        assert n1 - n0 >= 10 and rx.stats().lost == 0 and rx.stats().decode_errors == 0
    finally:
        if hog is not None:
            hog.close()
        rx.close()
        ex.close()


def test_an_error_in_the_servers_io_loop_is_logged_and_serving_goes_on(
    caplog: pytest.LogCaptureFixture,
) -> None:
    ex = Executor(VideoConfig())
    rx = receiver(ex.port)
    try:
        assert wait_for(lambda: rx.latest() is not None)
        check = ex.server._fanout.check
        failed = []

        def check_once(now: float) -> list:
            if not failed:
                failed.append(now)
                raise RuntimeError("injected fault")
            return check(now)

        ex.server._fanout.check = check_once  # type: ignore[method-assign]
        assert wait_for(lambda: failed, 5.0)
        n0 = rx.stats().frames_decoded
        # Before, the I/O thread died here and the viewer got nothing more.
        assert wait_for(lambda: rx.stats().frames_decoded >= n0 + 10, 10.0)
        assert ex.server.stats().io_errors == 1
        assert "injected fault" in caplog.text
    finally:
        rx.close()
        ex.close()


def test_the_servers_inbox_is_bounded_when_its_thread_does_not_drain() -> None:
    from telegrasp.executor.video.server import INBOX_FRAMES

    srv = TsServer(VideoConfig(), "127.0.0.1", 0)  # not started: nothing drains the inbox
    try:
        for i in range(1000):
            srv.publish(bytes(188), key=i % 30 == 0)
        assert len(srv._inbox) == INBOX_FRAMES  # before: all 1000 kept
        assert srv.stats().inbox_dropped == 1000 - INBOX_FRAMES
    finally:
        srv.close()


def test_bad_frames_are_refused_with_a_clear_error() -> None:
    enc = EncoderThread(VideoConfig())
    enc.start()
    try:
        with pytest.raises(ValueError, match=r"\(480, 640, 3\) uint8.*\(240, 320, 3\)"):
            enc.submit(np.zeros((240, 320, 3), np.uint8), time.time())
        with pytest.raises(ValueError, match="float32"):
            enc.submit(np.zeros((480, 640, 3), np.float32), time.time())
        with pytest.raises(TypeError):
            enc.submit("frame", time.time())  # type: ignore[arg-type]
        enc.submit(PATTERNS[0], time.time())
        assert wait_for(lambda: enc.stats().skipped_idle == 1)  # nobody watches: not encoded
        assert enc.stats().submitted == 1 and enc.stats().encoded == 0
    finally:
        enc.close()


def test_encoder_keeps_the_newest_frame_when_busy() -> None:
    gate = threading.Event()

    class SlowSink:
        def wants_frames(self) -> bool:
            return True

        def on_frame(self, frame: object) -> None:
            gate.wait(5)

    enc = EncoderThread(VideoConfig(), sinks=[SlowSink()])
    enc.start()
    try:
        t0 = time.time()
        for i in range(10):
            enc.submit(PATTERNS[i], t0 + i / FPS)  # never blocks even though the sink does
        assert time.time() - t0 < 1.0
        gate.set()
        assert wait_for(lambda: enc.stats().encoded + enc.stats().dropped_busy == 10)
        st = enc.stats()
        # At most the first frame and the newest one are encoded; the rest were stale.
        assert st.dropped_busy >= 8 and st.submitted == 10 and 1 <= st.encoded <= 2
    finally:
        gate.set()
        enc.close()
