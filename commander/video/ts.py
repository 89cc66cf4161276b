"""A small MPEG-TS depacketiser for one HEVC stream (ISO/IEC 13818-1).

Why not PyAV's demuxer: it holds one or two frames back before releasing a
packet, which is 33-66 ms of latency at 30 fps.  This one is pure (bytes in,
events out, no I/O) and releases an access unit the moment its last TS packet
arrives, because the executor's muxer writes the PES length
(``omit_video_pes_length=0``); a PES with length 0 ("unbounded") is released
when the next one starts.

What it checks, so damage is never handed on as a good frame:

- sync bytes (0x47 every 188 bytes; on loss it resynchronises and reports a gap),
- the transport error indicator,
- continuity counters per PID (a duplicate packet is dropped; a jump is a gap),
- PSI CRC-32 of the PAT and PMT,
- PES start codes and lengths (too short, too long, or cut by the next start).

Damage inside an access unit marks that unit ``damaged``; damage between units
(lost packets, resync, payload with no PES start) is a :class:`Gap` event.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Union

PACKET = 188
SYNC = 0x47
PID_PAT = 0x0000
STREAM_TYPE_HEVC = 0x24


def _crc32_table() -> list[int]:
    table = []
    for i in range(256):
        c = i << 24
        for _ in range(8):
            c = ((c << 1) ^ 0x04C11DB7) if c & 0x80000000 else (c << 1)
        table.append(c & 0xFFFFFFFF)
    return table


_CRC_TABLE = _crc32_table()


def crc32_mpeg2(data: bytes) -> int:
    """The MPEG-2 CRC-32 (poly 0x04C11DB7, init 0xFFFFFFFF, no reflection)."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc = ((crc << 8) & 0xFFFFFFFF) ^ _CRC_TABLE[((crc >> 24) ^ byte) & 0xFF]
    return crc


@dataclass(frozen=True)
class AccessUnit:
    """One PES payload of the video PID: an HEVC access unit.

    Attributes
    ----------
    pts : int or None
        33-bit presentation time stamp, 90 kHz ticks (None when absent).
    data : bytes
        The Annex B access unit.
    damaged : str or None
        Why it cannot be trusted (None when it arrived whole).
    random_access : bool
        The adaptation field's random_access_indicator (set on keyframes).
    """

    pts: int | None
    data: bytes
    damaged: str | None = None
    random_access: bool = False


@dataclass(frozen=True)
class Gap:
    """Data was lost between access units; the next ones may miss references."""

    reason: str


Event = Union[AccessUnit, Gap]


class _Pes:
    """An access unit being reassembled."""

    __slots__ = ("raw", "damaged", "random_access")

    def __init__(self, random_access: bool) -> None:
        self.raw = bytearray()
        self.damaged: str | None = None
        self.random_access = random_access


class TsDemuxer:
    """Feed TCP bytes with :meth:`feed`; get finished access units and gaps back.

    It follows the first program of the PAT and the first HEVC stream of its
    PMT (a new PAT/PMT version, as after an executor restart, is followed).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._cc: dict[int, int] = {}
        self._sections: dict[int, bytearray] = {}
        self.pmt_pid: int | None = None
        self.video_pid: int | None = None
        self._pes: _Pes | None = None
        self.packets = 0
        self.resyncs = 0
        self.cc_errors = 0
        self.transport_errors = 0
        self.bad_sections = 0

    def reset(self) -> None:
        """Forget everything (a new connection starts a new stream)."""
        self.__init__()  # type: ignore[misc]

    def flush(self) -> list[Event]:
        """The stream ended: an access unit still being reassembled is a gap."""
        out: list[Event] = []
        if self._pes is not None:
            pes, self._pes = self._pes, None
            unit = self._finish(pes, cut=True)
            if unit is not None:
                out.append(unit)
        self._buf.clear()
        return out

    def feed(self, data: bytes) -> list[Event]:
        """Consume bytes (any split); returns the events they complete, in order."""
        self._buf += data
        out: list[Event] = []
        buf = self._buf
        i = 0
        n = len(buf)
        while n - i >= PACKET:
            if buf[i] != SYNC or (n - i >= 2 * PACKET and buf[i + PACKET] != SYNC):
                j = self._resync(buf, i + 1)
                self.resyncs += 1
                out.extend(self._gap(f"lost TS sync; skipped {j - i} bytes"))
                i = j
                continue
            self._packet(bytes(buf[i : i + PACKET]), out)
            i += PACKET
        del buf[:i]
        return out

    @staticmethod
    def _resync(buf: bytearray, start: int) -> int:
        """Offset of the next sync byte that is followed by another one 188 later."""
        i = buf.find(SYNC, start)
        while i >= 0:
            if i + PACKET >= len(buf) or buf[i + PACKET] == SYNC:
                return i
            i = buf.find(SYNC, i + 1)
        return len(buf)

    def _gap(self, reason: str) -> list[Event]:
        out: list[Event] = []
        if self._pes is not None:
            self._pes.damaged = self._pes.damaged or reason
        else:
            out.append(Gap(reason))
        return out

    def _packet(self, pkt: bytes, out: list[Event]) -> None:
        self.packets += 1
        tei = pkt[1] & 0x80
        pusi = bool(pkt[1] & 0x40)
        pid = ((pkt[1] & 0x1F) << 8) | pkt[2]
        afc = (pkt[3] >> 4) & 0x3
        cc = pkt[3] & 0x0F
        if pid == 0x1FFF:  # null packet
            return
        is_video = pid == self.video_pid
        if tei:
            self.transport_errors += 1
            if is_video:
                out.extend(self._gap("transport error indicator set"))
            return
        offset = 4
        random_access = False
        discontinuity = False
        if afc & 0x2:
            af_len = pkt[4]
            if af_len > 183:
                if is_video:
                    out.extend(self._gap("adaptation field longer than the packet"))
                return
            if af_len:
                discontinuity = bool(pkt[5] & 0x80)
                random_access = bool(pkt[5] & 0x40)
            offset = 5 + af_len
        has_payload = bool(afc & 0x1) and offset < PACKET
        if has_payload:
            last = self._cc.get(pid)
            if last is not None and not discontinuity:
                if cc == last:
                    return  # a duplicate packet, allowed once by the standard
                if cc != (last + 1) & 0xF:
                    self.cc_errors += 1
                    if is_video:
                        out.extend(self._gap(f"continuity counter jumped {last} -> {cc}"))
            self._cc[pid] = cc
        if not has_payload:
            return
        payload = pkt[offset:]
        if pid == PID_PAT or pid == self.pmt_pid:
            self._section(pid, pusi, payload)
        elif is_video:
            self._video(pusi, payload, random_access, out)

    # -- PSI -----------------------------------------------------------------------

    def _section(self, pid: int, pusi: bool, payload: bytes) -> None:
        if pusi:
            pointer = payload[0]
            self._sections[pid] = bytearray(payload[1 + pointer :])
        elif pid in self._sections:
            self._sections[pid] += payload
        else:
            return
        sec = self._sections[pid]
        if len(sec) < 3:
            return
        length = ((sec[1] & 0x0F) << 8) | sec[2]
        if len(sec) < 3 + length:
            return
        section = bytes(sec[: 3 + length])
        del self._sections[pid]
        if length < 9 or crc32_mpeg2(section) != 0:
            self.bad_sections += 1
            return
        if pid == PID_PAT and section[0] == 0x00:
            self._pat(section)
        elif pid == self.pmt_pid and section[0] == 0x02:
            self._pmt(section)

    def _pat(self, section: bytes) -> None:
        body = section[8:-4]
        for k in range(0, len(body) - 3, 4):
            program = (body[k] << 8) | body[k + 1]
            pid = ((body[k + 2] & 0x1F) << 8) | body[k + 3]
            if program != 0:  # program 0 is the network PID
                if pid != self.pmt_pid:
                    self.pmt_pid = pid
                return

    def _pmt(self, section: bytes) -> None:
        info_len = ((section[10] & 0x0F) << 8) | section[11]
        i = 12 + info_len
        end = len(section) - 4
        while i + 5 <= end:
            stream_type = section[i]
            pid = ((section[i + 1] & 0x1F) << 8) | section[i + 2]
            es_len = ((section[i + 3] & 0x0F) << 8) | section[i + 4]
            if stream_type == STREAM_TYPE_HEVC:
                if pid != self.video_pid:
                    self.video_pid = pid
                    self._pes = None
                return
            i += 5 + es_len

    # -- PES -----------------------------------------------------------------------

    def _video(self, pusi: bool, payload: bytes, random_access: bool, out: list[Event]) -> None:
        if pusi:
            if self._pes is not None:
                pes, self._pes = self._pes, None
                unit = self._finish(pes, cut=False)
                if unit is not None:
                    out.append(unit)
            self._pes = _Pes(random_access)
        elif self._pes is None:
            out.append(Gap("video payload without a PES start"))
            return
        pes = self._pes
        pes.raw += payload
        total = self._expected_total(pes.raw)
        if total is not None and len(pes.raw) >= total:
            self._pes = None
            unit = self._finish(pes, cut=False)
            if unit is not None:
                out.append(unit)

    @staticmethod
    def _expected_total(raw: bytearray) -> int | None:
        """PES bytes in total when the header gives a length, else None."""
        if len(raw) < 6:
            return None
        length = (raw[4] << 8) | raw[5]
        return 6 + length if length else None

    def _finish(self, pes: _Pes, cut: bool) -> Event | None:
        raw = bytes(pes.raw)
        if len(raw) < 9 or raw[:3] != b"\x00\x00\x01":
            return Gap("PES without a valid start code")
        total = self._expected_total(pes.raw)
        damaged = pes.damaged
        if total is not None:
            if len(raw) > total:
                damaged = damaged or f"PES longer than its length field ({len(raw)} > {total})"
            elif len(raw) < total:
                damaged = damaged or f"PES cut short ({len(raw)} of {total} bytes)"
        elif cut:
            damaged = damaged or "stream ended inside an unbounded PES"
        flags = raw[7]
        header_len = raw[8]
        if 9 + header_len > len(raw):
            return Gap("PES header cut short")
        pts = None
        if flags & 0x80 and header_len >= 5:
            p = raw[9:14]
            pts = (
                ((p[0] >> 1) & 0x07) << 30 | p[1] << 22 | (p[2] >> 1) << 15 | p[3] << 7 | p[4] >> 1
            )
        return AccessUnit(
            pts=pts,
            data=raw[9 + header_len : total],
            damaged=damaged,
            random_access=pes.random_access,
        )
