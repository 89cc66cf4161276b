"""Which access units reach the decoder and which decoded frames are shown.

Pure bookkeeping (no I/O, no decoder): the receiver thread asks the gate
before decoding and tells it what happened.  The rule that keeps corrupt
frames off the screen: after any damage (a damaged or missing access unit, a
gap in the sequence numbers, a decode error, a new connection) nothing is
decoded until the next random-access keyframe; meanwhile the last good frame
stays on screen (frozen) and goes stale.
"""

from __future__ import annotations

from dataclasses import dataclass

from telegrasp.protocol.video_stamp import Stamp


@dataclass
class GateCounters:
    """What the gate has seen (counts since the receiver started)."""

    units: int = 0
    damaged: int = 0
    gaps: int = 0
    skipped_waiting_key: int = 0
    lost: int = 0
    decode_errors: int = 0
    rejected_corrupt: int = 0
    shown: int = 0
    streams: int = 0


class FrameGate:
    """Decode-or-skip decisions for one receiver.

    Call :meth:`restart` on every new connection, :meth:`gap` for damage
    between units, :meth:`admit` for each access unit, and :meth:`decoded` /
    :meth:`decode_error` with the decoder's result.
    """

    def __init__(self) -> None:
        self.counters = GateCounters()
        self.need_key = True
        self.reason: str | None = "waiting for the first keyframe"
        self._stream: int | None = None
        self._last_seq: int | None = None

    def restart(self) -> None:
        """A new connection: wait for a keyframe again (the stream may be another one)."""
        self._damage("new connection")
        self._last_seq = None

    def _damage(self, reason: str) -> None:
        self.need_key = True
        self.reason = reason

    def gap(self, reason: str) -> None:
        """Data was lost between access units."""
        self.counters.gaps += 1
        self._damage(reason)

    def admit(self, damaged: str | None, irap: bool, stamp: Stamp | None) -> bool:
        """Should this access unit be decoded?

        Parameters
        ----------
        damaged : str or None
            Why the demuxer distrusts the unit, if it does.
        irap : bool
            True when it is a random-access keyframe.
        stamp : Stamp or None
            Its capture stamp, if it carries one.
        """
        c = self.counters
        c.units += 1
        if damaged is not None:
            c.damaged += 1
            self._damage(damaged)
            return False
        if stamp is not None:
            if stamp.stream_id != self._stream:
                c.streams += 1
                self._stream = stamp.stream_id
                self._last_seq = None
                if not irap:
                    self._damage("new stream")
            elif self._last_seq is not None and stamp.seq != self._last_seq + 1:
                missing = stamp.seq - self._last_seq - 1
                if missing > 0:
                    c.lost += missing
                self._damage(f"sequence jumped {self._last_seq} -> {stamp.seq}")
            self._last_seq = stamp.seq
        if self.need_key and not irap:
            c.skipped_waiting_key += 1
            return False
        if irap:
            self.need_key = False
            self.reason = None
        return True

    def decode_error(self, reason: str) -> None:
        """The decoder refused the unit."""
        self.counters.decode_errors += 1
        self._damage(f"decode error: {reason}")

    def decoded(self, corrupt: bool) -> bool:
        """The decoder produced a frame; returns whether to show it."""
        if corrupt or self.need_key:
            self.counters.rejected_corrupt += 1
            self._damage("decoder flagged the frame corrupt")
            return False
        self.counters.shown += 1
        return True
