"""The per-frame capture stamp: an HEVC SEI message in every access unit, written and read.

Both halves live here, below both sides: the executor writes the stamp
(:func:`build_sei`, :func:`insert_stamp`), the commander reads it
(:func:`find_stamp`, :func:`is_irap`); the tests pin both against golden bytes.

Why an SEI and not only the MPEG-TS PTS: the receiver needs, for every frame,
its capture time on the executor's clock (to measure capture-to-display
latency) and a sequence number (to count frames lost in transit).  A
``user_data_unregistered`` SEI carries both exactly, travels with the frame
through any container (MPEG-TS here, RTP when pushed over RTSP), and is
ignored by every standard decoder, so ``ffplay``/``ffprobe`` are unaffected.
The PES PTS is set to the same capture time in 90 kHz ticks, so standard tools
see real timing too, and a receiver can fall back to it for streams without
the stamp.

Wire format (pinned by golden bytes in the tests): one prefix SEI NAL unit
(``nal_unit_type`` 39, layer 0,
temporal id 0), inserted before the first slice of the access unit, holding one
``sei_message`` with ``payloadType`` 5 and ``payloadSize`` 38::

    16 bytes  UUID 27285a15-ac1f-4275-b1cb-e3566df90de6
     1 byte   version (1)
     1 byte   reserved (0)
     4 bytes  stream id, big-endian u32, random per encoder start
     8 bytes  sequence number, big-endian u64, 0 for the first encoded frame
     8 bytes  capture time, big-endian i64, ns since the Unix epoch
              (the executor's wall clock, ``time.time_ns()`` domain)

followed by the RBSP trailing bits (0x80); emulation-prevention bytes are
inserted as the HEVC spec requires.
"""

from __future__ import annotations

import struct
import uuid
from dataclasses import dataclass
from typing import Iterator

STAMP_UUID = uuid.UUID("27285a15-ac1f-4275-b1cb-e3566df90de6")
STAMP_VERSION = 1
_PAYLOAD = struct.Struct(">BxIQq")
#: payloadType of ``user_data_unregistered`` (H.265 Annex D).
SEI_USER_DATA_UNREGISTERED = 5
#: HEVC ``PREFIX_SEI_NUT``.
NAL_PREFIX_SEI = 39
START_CODE = b"\x00\x00\x00\x01"
#: BLA_W_LP .. CRA_NUT: random access points a decoder can start at.
IRAP_TYPES = range(16, 24)


@dataclass(frozen=True)
class Stamp:
    """The capture stamp of one frame."""

    stream_id: int
    seq: int
    capture_time_ns: int

    @property
    def capture_time(self) -> float:
        """Capture time, s since the Unix epoch (executor clock)."""
        return self.capture_time_ns / 1e9


def escape_rbsp(rbsp: bytes) -> bytes:
    """Insert emulation-prevention bytes (0x03) so no 00 00 0x (x <= 3) appears."""
    out = bytearray()
    zeros = 0
    for byte in rbsp:
        if zeros >= 2 and byte <= 3:
            out.append(3)
            zeros = 0
        out.append(byte)
        zeros = zeros + 1 if byte == 0 else 0
    return bytes(out)


def build_sei(stream_id: int, seq: int, capture_time_ns: int) -> bytes:
    """One Annex B prefix SEI NAL unit (start code included) carrying the stamp.

    Parameters
    ----------
    stream_id : int
        0 .. 2**32-1, the same for every frame of one encoder run.
    seq : int
        0 .. 2**64-1, the encoded frame's number in that run.
    capture_time_ns : int
        Capture time, ns since the Unix epoch.
    """
    payload = STAMP_UUID.bytes + _PAYLOAD.pack(STAMP_VERSION, stream_id, seq, capture_time_ns)
    size = len(payload)
    assert size < 255  # one size byte; no 0xFF extension needed
    rbsp = bytes([SEI_USER_DATA_UNREGISTERED, size]) + payload + b"\x80"
    header = bytes([NAL_PREFIX_SEI << 1, 1])  # layer 0, temporal_id_plus1 = 1
    return START_CODE + header + escape_rbsp(rbsp)


def nal_starts(data: bytes) -> list[tuple[int, int]]:
    """(start-code offset, NAL header offset) of every NAL unit in an Annex B buffer."""
    out: list[tuple[int, int]] = []
    i = data.find(b"\x00\x00\x01")
    while i >= 0:
        begin = i - 1 if i > 0 and data[i - 1] == 0 else i
        out.append((begin, i + 3))
        i = data.find(b"\x00\x00\x01", i + 3)
    return out


def insert_stamp(access_unit: bytes, sei: bytes) -> bytes:
    """Insert ``sei`` before the first VCL (slice) NAL unit of ``access_unit``.

    Parameter sets and other prefix SEIs stay in front of it, as the spec
    requires them before the first slice; a buffer with no slice gets the SEI
    appended, which keeps it a valid (if odd) access unit.
    """
    for begin, header in nal_starts(access_unit):
        if header < len(access_unit) and (access_unit[header] >> 1) & 0x3F < 32:
            return access_unit[:begin] + sei + access_unit[begin:]
    return access_unit + sei


# -- reading (the commander's half) --


def unescape_rbsp(data: bytes) -> bytes:
    """Remove emulation-prevention bytes (the 03 of every 00 00 03)."""
    if b"\x00\x00\x03" not in data:
        return data
    out = bytearray()
    zeros = 0
    for byte in data:
        if zeros >= 2 and byte == 3:
            zeros = 0
            continue
        out.append(byte)
        zeros = zeros + 1 if byte == 0 else 0
    return bytes(out)


def iter_nals(access_unit: bytes) -> Iterator[tuple[int, bytes]]:
    """(nal_unit_type, NAL bytes after the 2-byte header) of an Annex B buffer."""
    starts = []
    i = access_unit.find(b"\x00\x00\x01")
    while i >= 0:
        starts.append(i + 3)
        i = access_unit.find(b"\x00\x00\x01", i + 3)
    for k, s in enumerate(starts):
        end = starts[k + 1] - 3 if k + 1 < len(starts) else len(access_unit)
        # Trailing zero bytes belong to the next start code (00 00 00 01).
        while end > s and access_unit[end - 1] == 0:
            end -= 1
        if end - s >= 2:
            yield (access_unit[s] >> 1) & 0x3F, access_unit[s + 2 : end]


def nal_types(access_unit: bytes) -> list[int]:
    """The NAL unit types in an access unit, in order."""
    return [t for t, _ in iter_nals(access_unit)]


def is_irap(access_unit: bytes) -> bool:
    """True when the access unit holds a random-access (IDR/CRA/BLA) slice."""
    return any(t in IRAP_TYPES for t in nal_types(access_unit))


def _sei_messages(rbsp: bytes) -> Iterator[tuple[int, bytes]]:
    i = 0
    while i < len(rbsp) and rbsp[i:] != b"\x80":
        ptype = 0
        while i < len(rbsp) and rbsp[i] == 0xFF:
            ptype += 255
            i += 1
        if i >= len(rbsp):
            return
        ptype += rbsp[i]
        i += 1
        size = 0
        while i < len(rbsp) and rbsp[i] == 0xFF:
            size += 255
            i += 1
        if i >= len(rbsp):
            return
        size += rbsp[i]
        i += 1
        if i + size > len(rbsp):
            return
        yield ptype, rbsp[i : i + size]
        i += size


def find_stamp(access_unit: bytes) -> Stamp | None:
    """The telegrasp stamp of an access unit, or None when it has none."""
    for ntype, body in iter_nals(access_unit):
        if ntype != NAL_PREFIX_SEI:
            continue
        for ptype, payload in _sei_messages(unescape_rbsp(body)):
            if (
                ptype == SEI_USER_DATA_UNREGISTERED
                and len(payload) == 16 + _PAYLOAD.size
                and payload[:16] == STAMP_UUID.bytes
            ):
                version, stream_id, seq, t_ns = _PAYLOAD.unpack(payload[16:])
                if version == STAMP_VERSION:
                    return Stamp(stream_id, seq, t_ns)
    return None
