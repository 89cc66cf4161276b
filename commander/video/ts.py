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

What it holds is bounded, whatever the sender does: one access unit of at most
``max_unit_bytes`` (:data:`MAX_UNIT_BYTES`, 4 MiB: a 640 x 480 HEVC keyframe
is tens of kB) plus less than one TS packet.  A PES that grows past the bound
(an unbounded PES followed by continuation packets for ever) is dropped with
one :class:`Gap`, and its remaining packets are skipped silently until the
next PES starts; the receiver's gate then waits for the next keyframe.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Union

PACKET = 188
SYNC = 0x47
PID_PAT = 0x0000
STREAM_TYPE_HEVC = 0x24
#: Largest access unit (PES) reassembled; a bigger one is dropped, bytes.
MAX_UNIT_BYTES = 4 << 20


def _crc32_table() -> list[int]:
    table = []
    for i in range(256):
        c = i << 24
        for _ in range(8):
            c = ((c << 1) ^ 0x04C11DB7) if c & 0x80000000 else (c << 1)
        table.append(c & 0xFFFFFFFF)
    return table


_CRC_TABLE = _crc32_table()


def _size(n: int) -> str:
    return f"{n / (1 << 20):g} MiB" if n % (1 << 20) == 0 else f"{n} bytes"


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

    Parameters
    ----------
    max_unit_bytes : int
        Largest PES reassembled; a bigger one is dropped (see the module notes).
    """

    def __init__(self, max_unit_bytes: int = MAX_UNIT_BYTES) -> None:
        if max_unit_bytes < PACKET:
            raise ValueError(f"max_unit_bytes must be at least {PACKET}, got {max_unit_bytes}")
        self.max_unit_bytes = max_unit_bytes
        self._buf = bytearray()
        self._cc: dict[int, int] = {}
        self._sections: dict[int, bytearray] = {}
        self.pmt_pid: int | None = None
        self.video_pid: int | None = None
        self._pes: _Pes | None = None
        self._skipping = False  # inside a PES dropped for its size
        self.packets = 0
        self.resyncs = 0
        self.cc_errors = 0
        self.transport_errors = 0
        self.bad_sections = 0
        self.oversized = 0

    def reset(self) -> None:
        """Forget everything (a new connection starts a new stream)."""
        self.__init__(self.max_unit_bytes)  # type: ignore[misc]

    @property
    def buffered_bytes(self) -> int:
        """Bytes held now: the unit being reassembled and a partial packet."""
        return len(self._buf) + (0 if self._pes is None else len(self._pes.raw))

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
            self._skipping = False
        elif self._pes is None:
            if not self._skipping:  # the rest of a dropped unit was reported already
                out.append(Gap("video payload without a PES start"))
            return
        pes = self._pes
        if len(pes.raw) + len(payload) > self.max_unit_bytes:
            self._pes = None
            self._skipping = True
            self.oversized += 1
            out.append(
                Gap(
                    f"access unit over {_size(self.max_unit_bytes)}; dropped, "
                    "waiting for the next keyframe"
                )
            )
            return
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


class TsSegmenter:
    """Cuts a TS byte stream into pieces that say where a new viewer may start.

    For re-serving a received stream (``telegrasp video-view --serve``): the
    fan-out that sends it on starts each new viewer at a piece marked as a
    start, which is a PAT packet whose first following PES start carries the
    random-access indicator, i.e. the tables and a keyframe, as the executor
    writes them.  Pure: bytes in, ``(piece, start)`` pairs of whole packets out.
    """

    #: Packets a piece that begins with a PAT may wait for its PES start before it
    #: is let go unmarked (the executor's tables are 2 or 3 packets).
    HOLD_PACKETS = 64

    def __init__(self) -> None:
        self._buf = bytearray()
        self._held: bytearray | None = None

    def reset(self) -> None:
        """A new connection: drop the partial packet and any held piece."""
        self._buf.clear()
        self._held = None

    def feed(self, data: bytes) -> list[tuple[bytes, bool]]:
        """Consume bytes (any split); returns the pieces they complete, in order."""
        self._buf += data
        buf = self._buf
        out: list[tuple[bytes, bool]] = []
        plain = bytearray()
        i = 0
        while len(buf) - i >= PACKET:
            if buf[i] != SYNC:
                j = buf.find(SYNC, i + 1)
                i = len(buf) if j < 0 else j  # the viewer's demuxer resynchronises too
                continue
            pkt = bytes(buf[i : i + PACKET])
            i += PACKET
            pid = ((pkt[1] & 0x1F) << 8) | pkt[2]
            pusi = bool(pkt[1] & 0x40)
            if pid == PID_PAT and pusi:
                if plain:
                    out.append((bytes(plain), False))
                    plain = bytearray()
                if self._held is not None:
                    out.append((bytes(self._held), False))
                self._held = bytearray(pkt)
                continue
            if self._held is None:
                plain += pkt
                continue
            self._held += pkt
            start, random_access = self._pes_start(pkt) if pusi else (False, False)
            if start or len(self._held) >= self.HOLD_PACKETS * PACKET:
                out.append((bytes(self._held), start and random_access))
                self._held = None
        del buf[:i]
        if plain:
            out.append((bytes(plain), False))
        return out

    @staticmethod
    def _pes_start(pkt: bytes) -> tuple[bool, bool]:
        """(payload begins a PES, random_access_indicator) of one packet with PUSI set."""
        afc = (pkt[3] >> 4) & 0x3
        offset = 4
        random_access = False
        if afc & 0x2:
            af_len = pkt[4]
            if af_len > 183:
                return False, False
            random_access = af_len > 0 and bool(pkt[5] & 0x40)
            offset = 5 + af_len
        if not afc & 0x1:
            return False, False
        return pkt[offset : offset + 3] == b"\x00\x00\x01", random_access
