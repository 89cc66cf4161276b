"""The commander's TS depacketiser holds at most one bounded access unit, whatever it is fed.

A hostile or broken sender can open a PES with length 0 ("unbounded") and
follow it with continuation packets for ever; the receiver must drop that unit
once it passes the bound and start again at the next keyframe, not buffer it.
"""

from __future__ import annotations

import random
import socket
import threading
import time
from typing import Iterator

import av
import numpy as np
import psutil
import pytest
from telegrasp.commander.video.config import VideoReceiverConfig
from telegrasp.commander.video.receiver import VideoReceiver
from telegrasp.commander.video.ts import (
    MAX_UNIT_BYTES,
    PACKET,
    AccessUnit,
    Gap,
    TsDemuxer,
    TsSegmenter,
)
from telegrasp.executor.video.config import VideoConfig
from telegrasp.executor.video.encoder import EncodedFrame, HevcTsEncoder
from telegrasp.protocol.video_stamp import is_irap

MB = 1 << 20


def pattern(i: int) -> np.ndarray:
    img = np.full((480, 640, 3), 60, np.uint8)
    img[:, (16 * i) % 600 :][:, :40] = 230
    return img


@pytest.fixture(scope="module")
def frames() -> list[EncodedFrame]:
    """A keyframe, two P-frames, a forced keyframe, a P-frame."""
    enc = HevcTsEncoder(VideoConfig(), stream_id=0x5EED)
    t0 = time.time()
    out: list[EncodedFrame] = []
    try:
        for i in range(5):
            out += enc.encode(pattern(i), t0 + i / 30, force_key=(i == 3))
    finally:
        enc.close()
    assert [f.key for f in out] == [True, False, False, True, False]
    return out


def _pid_cc(ts: bytes, pid: int) -> int:
    """The continuity counter of the last packet of ``pid`` in ``ts``."""
    cc = None
    for k in range(0, len(ts), PACKET):
        p = ts[k : k + PACKET]
        if ((p[1] & 0x1F) << 8) | p[2] == pid:
            cc = p[3] & 0x0F
    assert cc is not None
    return cc


def unbounded_flood(pid: int, cc: int, total_bytes: int, block: int = 64 * 1024) -> Iterator[bytes]:
    """A PES start with length 0 on ``pid``, then continuation packets, in blocks."""
    n_block = block // PACKET
    # PES header: start code, stream id 0xE0, length 0 (unbounded), no PTS.
    pes = b"\x00\x00\x01\xe0\x00\x00\x80\x00\x00" + b"\x00\x00\x00\x01\x26\x01"  # a slice NAL
    cc = (cc + 1) & 0xF
    head = bytes([0x47, 0x40 | (pid >> 8), pid & 0xFF, 0x10 | cc])
    yield head + pes + b"\xaa" * (PACKET - 4 - len(pes))
    sent = PACKET
    payload = b"\xaa" * (PACKET - 4)
    while sent < total_bytes:
        out = bytearray()
        for _ in range(n_block):
            cc = (cc + 1) & 0xF
            out += bytes([0x47, pid >> 8, pid & 0xFF, 0x10 | cc]) + payload
        sent += len(out)
        yield bytes(out)


def test_120_mb_of_continuation_packets_stay_bounded_and_the_next_keyframe_decodes(
    frames: list[EncodedFrame],
) -> None:
    demux = TsDemuxer()
    first = [e for e in demux.feed(frames[0].ts) if isinstance(e, AccessUnit)]
    assert len(first) == 1 and first[0].damaged is None
    pid = demux.video_pid
    assert pid is not None
    proc = psutil.Process()
    rss0 = proc.memory_info().rss
    peak_buffered = peak_rss = 0
    events: list = []
    for k, block in enumerate(unbounded_flood(pid, _pid_cc(frames[0].ts, pid), 120 * MB)):
        events += [e for e in demux.feed(block) if not isinstance(e, Gap) or len(events) < 100]
        peak_buffered = max(peak_buffered, demux.buffered_bytes)
        if k % 64 == 0:
            peak_rss = max(peak_rss, proc.memory_info().rss - rss0)
    assert peak_buffered <= MAX_UNIT_BYTES + 2 * PACKET
    # Wide margin: the unbounded code grew by the whole 120 MB here.
    assert peak_rss < 40 * MB, f"receiver grew by {peak_rss / MB:.0f} MB"
    assert not [e for e in events if isinstance(e, AccessUnit) and len(e.data) > MAX_UNIT_BYTES]
    gaps = [e for e in events if isinstance(e, Gap)]
    assert gaps and "4 MiB" in gaps[0].reason  # said once, not once per packet
    assert len(gaps) < 10
    # The next P-frame is not a place to start; the keyframe after it decodes.
    after = [e for f in frames[1:4] for e in demux.feed(f.ts)]
    units = [e for e in after if isinstance(e, AccessUnit) and e.damaged is None]
    key = [u for u in units if is_irap(u.data)]
    assert len(key) == 1
    ctx = av.CodecContext.create("hevc", "r")
    decoded = ctx.decode(av.Packet(key[0].data)) + ctx.decode(None)
    assert decoded and decoded[0].width == 640 and not decoded[0].is_corrupt


def test_a_bounded_stream_is_untouched_by_the_limit(frames: list[EncodedFrame]) -> None:
    demux = TsDemuxer(max_unit_bytes=64 * 1024)
    units = [e for f in frames for e in demux.feed(f.ts) if isinstance(e, AccessUnit)]
    assert len(units) == len(frames) and all(u.damaged is None for u in units)
    # (the muxer puts an access unit delimiter in front)
    assert all(u.data.endswith(f.data) for u, f in zip(units, frames, strict=True))


def test_a_unit_over_the_limit_is_dropped_whole(frames: list[EncodedFrame]) -> None:
    key_size = min(len(f.data) for f in frames if f.key)
    small = max(PACKET, key_size // 2)
    assert max(len(f.data) for f in frames if not f.key) + 64 < small  # P-frames fit
    demux = TsDemuxer(max_unit_bytes=small)
    events = [e for f in frames for e in demux.feed(f.ts)]
    units = [e for e in events if isinstance(e, AccessUnit)]
    assert all(len(u.data) <= small for u in units)
    assert not [u for u in units if is_irap(u.data)]
    assert any(isinstance(e, Gap) and "dropped" in e.reason for e in events)


@pytest.fixture
def hostile_server(frames: list[EncodedFrame]) -> Iterator[tuple[int, threading.Event]]:
    """Sends one keyframe, 24 MB of an unbounded PES, then good frames for ever."""
    lst = socket.create_server(("127.0.0.1", 0))
    done = threading.Event()

    def serve() -> None:
        lst.settimeout(10)
        try:
            conn, _ = lst.accept()
        except OSError:
            return
        with conn:
            try:
                conn.sendall(frames[0].ts)
                pid = TsDemuxer()
                pid.feed(frames[0].ts)
                vpid = pid.video_pid
                assert vpid is not None
                for block in unbounded_flood(vpid, _pid_cc(frames[0].ts, vpid), 24 * MB):
                    conn.sendall(block)
                while not done.is_set():
                    for f in frames[1:]:
                        conn.sendall(f.ts)
                        time.sleep(1 / 30)
            except OSError:
                pass

    t = threading.Thread(target=serve, name="test-hostile-ts")
    t.start()
    try:
        yield lst.getsockname()[1], done
    finally:
        done.set()
        lst.close()
        t.join()


def test_the_receiver_recovers_after_an_oversized_unit(
    hostile_server: tuple[int, threading.Event],
) -> None:
    port, _ = hostile_server
    rx = VideoReceiver(VideoReceiverConfig(silence_reconnect_s=20), ("127.0.0.1", port))
    rx.start()
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and rx.stats().frames_decoded < 3:
            time.sleep(0.05)
        st = rx.stats()
    finally:
        rx.close()
    assert st.frames_decoded >= 3, st
    assert st.gaps >= 1 and st.connects == 1


def test_the_segmenter_marks_exactly_the_keyframe_starts(frames: list[EncodedFrame]) -> None:
    """What ``video-view --serve`` re-serves: the same bytes, viewers started at keyframes."""
    stream = b"".join(f.ts for f in frames)
    starts = []
    at = 0
    for f in frames:
        if f.key:  # at its PAT (the stream's very first chunk has an SDT before it)
            pat = next(k for k in range(0, len(f.ts), PACKET) if f.ts[k + 1 : k + 3] == b"\x40\x00")
            starts.append(at + pat)
        at += len(f.ts)
    rng = random.Random(3)
    seg = TsSegmenter()
    pieces: list[tuple[bytes, bool]] = []
    i = 0
    while i < len(stream):
        n = rng.randint(1, 5000)
        pieces += seg.feed(stream[i : i + n])
        i += n
    assert b"".join(p for p, _ in pieces) == stream
    offsets, at = [], 0
    for piece, start in pieces:
        if start:
            offsets.append(at)
        at += len(piece)
    assert offsets == starts
    seg.reset()
    assert seg.feed(b"\x00" * 100 + frames[0].ts[:PACKET - 1]) == []  # garbage, partial packet
