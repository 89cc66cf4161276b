"""Reading the executor's per-frame capture stamp and the HEVC NAL types.

The stamp is a ``user_data_unregistered`` SEI in every access unit (the wire
format is specified in ``executor.video.stamp``; the two sides share only the
stream, so this module re-implements the reading half and the tests pin both
against the same golden bytes)::

    UUID 27285a15-ac1f-4275-b1cb-e3566df90de6, then big-endian
    u8 version (1), u8 reserved, u32 stream id, u64 sequence, i64 capture time in ns
"""

from __future__ import annotations

import struct
import uuid
from dataclasses import dataclass
from typing import Iterator

STAMP_UUID = uuid.UUID("27285a15-ac1f-4275-b1cb-e3566df90de6")
_PAYLOAD = struct.Struct(">BxIQq")
_NAL_PREFIX_SEI = 39
_SEI_USER_DATA_UNREGISTERED = 5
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
        if ntype != _NAL_PREFIX_SEI:
            continue
        for ptype, payload in _sei_messages(unescape_rbsp(body)):
            if (
                ptype == _SEI_USER_DATA_UNREGISTERED
                and len(payload) == 16 + _PAYLOAD.size
                and payload[:16] == STAMP_UUID.bytes
            ):
                version, stream_id, seq, t_ns = _PAYLOAD.unpack(payload[16:])
                if version == 1:
                    return Stamp(stream_id, seq, t_ns)
    return None
