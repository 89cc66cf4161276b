"""The MPEG-TS depacketiser against the real muxer's output, and against damage."""

from __future__ import annotations

import random
import time

import numpy as np
import pytest
from telegrasp.commander.video.ts import PACKET, AccessUnit, Gap, TsDemuxer, crc32_mpeg2
from telegrasp.executor.video.config import VideoConfig
from telegrasp.executor.video.encoder import EncodedFrame, HevcTsEncoder
from telegrasp.protocol.video_stamp import find_stamp, is_irap

N_FRAMES = 36


def pattern(i: int, w: int = 640, h: int = 480) -> np.ndarray:
    """A moving bar over a gradient: every frame differs, a bit like a scene."""
    img = np.empty((h, w, 3), np.uint8)
    img[..., 0] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
    img[..., 1] = np.linspace(0, 255, h, dtype=np.uint8)[:, None]
    img[..., 2] = 80
    x = (i * 12) % (w - 40)
    img[:, x : x + 40] = 255
    return img


@pytest.fixture(scope="module")
def encoded() -> list[EncodedFrame]:
    enc = HevcTsEncoder(VideoConfig(keyint=30), stream_id=0xABCD)
    t0 = time.time()
    out: list[EncodedFrame] = []
    try:
        for i in range(N_FRAMES):
            out += enc.encode(pattern(i), t0 + i / 30, force_key=(i == 12))
    finally:
        enc.close()
    return out


def units(events: list) -> list[AccessUnit]:
    return [e for e in events if isinstance(e, AccessUnit)]


def feed_split(demux: TsDemuxer, data: bytes, rng: random.Random) -> list:
    out, i = [], 0
    while i < len(data):
        n = rng.randint(1, 3000)
        out += demux.feed(data[i : i + n])
        i += n
    return out


def test_crc_of_a_known_section() -> None:
    # A valid section has CRC 0 over itself including its CRC field.
    body = bytes.fromhex("00b00d0001c100000001f000")
    crc = crc32_mpeg2(body).to_bytes(4, "big")
    assert crc32_mpeg2(body + crc) == 0


def test_every_frame_comes_out_whole_in_any_split(encoded: list[EncodedFrame]) -> None:
    stream = b"".join(f.ts for f in encoded)
    demux = TsDemuxer()
    events = feed_split(demux, stream, random.Random(1))
    aus = units(events)
    assert [e for e in events if isinstance(e, Gap)] == []
    assert len(aus) == len(encoded)
    for au, ef in zip(aus, encoded, strict=True):
        # The muxer puts an access unit delimiter in front; the rest is ours.
        assert au.data.endswith(ef.data)
        assert au.pts == ef.pts % (1 << 33)
        assert au.damaged is None
        assert au.random_access == ef.key == is_irap(au.data)
        assert find_stamp(au.data).seq == ef.seq
    assert encoded[12].key and encoded[0].key and not encoded[1].key
    assert demux.cc_errors == 0 and demux.bad_sections == 0


def test_unit_is_released_with_its_last_packet(encoded: list[EncodedFrame]) -> None:
    """No waiting for the next frame: the PES length says where it ends."""
    demux = TsDemuxer()
    for ef in encoded[:5]:
        assert len(units(demux.feed(ef.ts))) == 1


def test_viewer_joining_at_a_keyframe_starts_clean(encoded: list[EncodedFrame]) -> None:
    demux = TsDemuxer()
    events = demux.feed(b"".join(f.ts for f in encoded[12:]))
    assert [e for e in events if isinstance(e, Gap)] == []
    assert len(units(events)) == N_FRAMES - 12


def test_joining_mid_gop_waits_for_tables_then_passes_units(encoded: list[EncodedFrame]) -> None:
    demux = TsDemuxer()
    # Nothing is known before a PAT/PMT arrives (every 0.1 s and before keyframes);
    # after that, P-frames come out (the gate, not the demuxer, skips them).
    aus = units(demux.feed(b"".join(f.ts for f in encoded[5:14])))
    keys = [u.random_access for u in aus]
    assert 1 <= len(aus) <= 9 and keys.count(True) == 1
    assert aus[keys.index(True)].data.endswith(encoded[12].data)


def prefix(encoded: list[EncodedFrame], n: int) -> TsDemuxer:
    """A demuxer that has seen frames 0..n-1 without loss."""
    demux = TsDemuxer()
    assert len(units(demux.feed(b"".join(f.ts for f in encoded[:n])))) == n
    return demux


def test_lost_packet_inside_a_frame_damages_it(encoded: list[EncodedFrame]) -> None:
    key = encoded[12].ts
    assert len(key) > 4 * PACKET
    cut = key[: 3 * PACKET] + key[4 * PACKET :]  # PAT, PMT, video, [lost], ...
    demux = prefix(encoded, 12)
    events = demux.feed(cut) + demux.feed(encoded[13].ts)
    aus = units(events)
    assert aus[0].damaged and "continuity" in aus[0].damaged
    assert aus[1].damaged is None
    assert demux.cc_errors == 1


def test_lost_whole_frame_is_a_gap(encoded: list[EncodedFrame]) -> None:
    demux = prefix(encoded, 2)
    events = demux.feed(encoded[3].ts)  # frame 2 never arrived
    assert isinstance(events[0], Gap) and "continuity" in events[0].reason
    assert len(units(events)) == 1


def test_duplicate_packet_is_dropped(encoded: list[EncodedFrame]) -> None:
    ts = encoded[2].ts
    demux = prefix(encoded, 2)
    doubled = ts[:PACKET] + ts  # the first packet twice in a row
    aus = units(demux.feed(doubled))
    assert len(aus) == 1 and aus[0].damaged is None and aus[0].data.endswith(encoded[2].data)
    assert demux.cc_errors == 0


def test_garbage_and_lost_sync_recover(encoded: list[EncodedFrame]) -> None:
    demux = TsDemuxer()
    rng = random.Random(7)
    junk = bytes(rng.randrange(256) for _ in range(1000)).replace(b"\x47", b"\x48")
    events = demux.feed(junk + b"".join(f.ts for f in encoded[:3]))
    assert any(isinstance(e, Gap) and "sync" in e.reason for e in events)
    good = [u for u in units(events) if u.damaged is None]
    assert len(good) == 3
    assert demux.resyncs >= 1


def test_transport_error_indicator_damages_the_unit(encoded: list[EncodedFrame]) -> None:
    ts = bytearray(encoded[12].ts)
    demux = prefix(encoded, 12)
    ts[PACKET * 3 + 1] |= 0x80
    # The unit is known to be short only when the next one starts.
    aus = units(demux.feed(bytes(ts)) + demux.feed(encoded[13].ts))
    assert len(aus) == 2 and aus[0].damaged and aus[1].damaged is None
    assert demux.transport_errors == 1


def test_stream_cut_mid_frame_is_never_a_whole_unit(encoded: list[EncodedFrame]) -> None:
    demux = prefix(encoded, 12)
    half = encoded[12].ts[: len(encoded[12].ts) // 2]
    assert units(demux.feed(half)) == []
    tail = demux.flush()
    assert len(tail) == 1 and tail[0].damaged and "cut short" in tail[0].damaged


def test_corrupt_pat_is_ignored() -> None:
    enc = HevcTsEncoder(VideoConfig())
    try:
        first = enc.encode(pattern(0), time.time())[0]
    finally:
        enc.close()
    ts = bytearray(first.ts)
    pat = next(k for k in range(0, len(ts), PACKET) if ts[k + 1] & 0x1F == 0 and ts[k + 2] == 0)
    ts[pat + 15] ^= 0xFF  # inside the section, so the CRC fails
    demux = TsDemuxer()
    assert units(demux.feed(bytes(ts))) == []
    assert demux.bad_sections == 1 and demux.video_pid is None


def _pes_packets(pid: int, pes: bytes, cc0: int = 0) -> bytes:
    """Packetise a PES by hand (payload-only packets, stuffing via adaptation field)."""
    out = b""
    cc = cc0
    first = True
    while pes:
        chunk = pes[:184]
        pes = pes[184:]
        head = bytes([0x47, (0x40 if first else 0) | (pid >> 8), pid & 0xFF])
        if len(chunk) < 184:
            stuff = 184 - len(chunk) - 1
            af = bytes([stuff]) + (b"\x00" + b"\xff" * (stuff - 1) if stuff else b"")
            out += head + bytes([0x30 | cc]) + af + chunk
        else:
            out += head + bytes([0x10 | cc]) + chunk
        cc = (cc + 1) & 0xF
        first = False
    return out


def test_unbounded_pes_is_released_by_the_next_start(encoded: list[EncodedFrame]) -> None:
    """A muxer that writes PES length 0 (allowed for video) still works, one frame later."""
    demux = TsDemuxer()
    demux.feed(encoded[0].ts)  # learns PAT/PMT and the video PID
    pid = demux.video_pid
    assert pid is not None
    last_cc = demux._cc[pid]
    header = b"\x00\x00\x01\xe0\x00\x00\x80\x80\x05" + bytes([0x21, 0, 1, 0, 1])
    a = _pes_packets(pid, header + b"\x00\x00\x01\x02\x01AAAA", (last_cc + 1) & 0xF)
    b = _pes_packets(pid, header + b"\x00\x00\x01\x02\x01BBBB", (last_cc + 2) & 0xF)
    assert units(demux.feed(a)) == []
    aus = units(demux.feed(b))
    assert len(aus) == 1 and aus[0].data.endswith(b"AAAA") and aus[0].damaged is None
    assert aus[0].pts == 0
