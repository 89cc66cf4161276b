"""The executor's clock as the commander sees it: an NTP-style offset from heartbeats.

Each heartbeat answer carries the executor's wall clock when it received the
heartbeat and when it answered (``clk=R:S``, PROTOCOL.md §6.1); the commander
knows when it sent the heartbeat (``T0``) and when the answer arrived
(``T3``), on its own wall clock.  One exchange gives

- the round-trip delay ``δ = (T3 − T0) − (S − R)``, and
- the offset ``θ = ((R − T0) + (S − T3)) / 2`` (executor clock − commander
  clock), exact when the two directions took equally long and wrong by at
  most ``δ / 2`` otherwise.

A queue on either side only adds delay, so the exchange with the least delay
among the recent ones is the most trustworthy (NTP's minimum-delay filter,
RFC 5905 §10): :class:`ClockOffset` keeps the last :data:`WINDOW` exchanges
and reports the offset of the one with the least delay, with ``δ / 2`` of it
as its uncertainty.  An executor capture time ``t`` is ``t − offset`` on the
commander's clock.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

#: Exchanges the minimum-delay filter looks at (at 5 heartbeats/s: the last 6.4 s).
WINDOW = 32


@dataclass(frozen=True, slots=True)
class Exchange:
    """One heartbeat's four timestamps, s (``t0``/``t3`` commander, ``t1``/``t2`` executor)."""

    t0: float
    t1: float
    t2: float
    t3: float

    @property
    def delay_s(self) -> float:
        return (self.t3 - self.t0) - (self.t2 - self.t1)

    @property
    def offset_s(self) -> float:
        return ((self.t1 - self.t0) + (self.t2 - self.t3)) / 2


class ClockOffset:
    """The minimum-delay estimate of the executor's clock offset."""

    def __init__(self, window: int = WINDOW) -> None:
        self._recent: deque[Exchange] = deque(maxlen=window)
        #: Exchanges seen since the start.
        self.samples = 0

    def add(self, t0: float, t1: float, t2: float, t3: float) -> None:
        """One exchange; one whose times are out of order (a clock step) is ignored."""
        ex = Exchange(t0, t1, t2, t3)
        if t3 < t0 or t2 < t1 or ex.delay_s < 0:
            return
        self._recent.append(ex)
        self.samples += 1

    def _best(self) -> Exchange | None:
        return min(self._recent, key=lambda e: e.delay_s) if self._recent else None

    @property
    def offset_s(self) -> float | None:
        """Executor clock − commander clock, s (None before the first exchange)."""
        best = self._best()
        return None if best is None else best.offset_s

    @property
    def uncertainty_s(self) -> float | None:
        """Half the best exchange's round-trip delay: the most the offset can be off, s."""
        best = self._best()
        return None if best is None else best.delay_s / 2

    def as_dict(self) -> dict[str, float | int | None]:
        """For stats and recordings: ``offset_ms``, ``uncertainty_ms``, ``samples``."""
        off, unc = self.offset_s, self.uncertainty_s
        return {"offset_ms": None if off is None else round(off * 1e3, 3),
                "uncertainty_ms": None if unc is None else round(unc * 1e3, 3),
                "samples": self.samples}


__all__ = ["ClockOffset", "Exchange", "WINDOW"]
