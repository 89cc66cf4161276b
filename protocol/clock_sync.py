"""The executor's clock as the commander sees it: an NTP-style offset from heartbeats.

Each heartbeat answer carries the executor's wall clock when it received the
heartbeat and when it answered (``clk=R:S``, PROTOCOL.md §6.1); the commander
knows when it sent the heartbeat (``T0``) and when the answer arrived
(``T3``), on its own wall clock.  One exchange gives

- the round-trip delay ``δ = (T3 − T0) − (S − R)``, and
- the offset ``θ = ((R − T0) + (S − T3)) / 2`` (executor clock − commander
  clock), exact when the two directions took equally long and wrong by at
  most ``δ / 2`` otherwise.

A queue on either side only adds delay, so the exchanges with the least
delay among the recent ones are the most trustworthy (NTP's minimum-delay
filter, RFC 5905 §10).  On a jittery path the single least-delayed exchange
is still off by half its random asymmetry, so :class:`ClockOffset` keeps the
last :data:`WINDOW` exchanges, takes the least-delayed quarter of them
(:data:`KEEP`) and reports the median of their offsets; each of them is
within its own ``δ / 2`` of the truth, so the median is within the largest
of those, reported as the uncertainty.  An executor capture time ``t`` is
``t − offset`` on the commander's clock.
"""

from __future__ import annotations

import statistics
from collections import deque
from dataclasses import dataclass

#: Exchanges the minimum-delay filter looks at (at 5 heartbeats/s: the last 12.8 s).
WINDOW = 64
#: The share of them, least delayed first, whose offsets are combined.
KEEP = 0.25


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
        self._estimate: tuple[float, float] | None = None  # (offset, uncertainty), cached

    def add(self, t0: float, t1: float, t2: float, t3: float) -> None:
        """One exchange; one whose times are out of order (a clock step) is ignored."""
        ex = Exchange(t0, t1, t2, t3)
        if t3 < t0 or t2 < t1 or ex.delay_s < 0:
            return
        self._recent.append(ex)
        self.samples += 1
        self._estimate = None  # computed again when next asked for

    def _compute(self) -> tuple[float, float] | None:
        """(offset, uncertainty) from the window, once per exchange added."""
        if self._estimate is None and self._recent:
            ranked = sorted(self._recent, key=lambda e: e.delay_s)
            best = ranked[:max(1, int(len(ranked) * KEEP))]
            self._estimate = (statistics.median(e.offset_s for e in best),
                              max(e.delay_s for e in best) / 2)
        return self._estimate

    @property
    def offset_s(self) -> float | None:
        """Executor clock − commander clock, s (None before the first exchange)."""
        est = self._compute()
        return None if est is None else est[0]

    @property
    def uncertainty_s(self) -> float | None:
        """The most the offset can be off, s: half the largest round trip of the
        exchanges it was taken from."""
        est = self._compute()
        return None if est is None else est[1]

    def as_dict(self) -> dict[str, float | int | None]:
        """For stats and recordings: ``offset_ms``, ``uncertainty_ms``, ``samples``."""
        off, unc = self.offset_s, self.uncertainty_s
        return {"offset_ms": None if off is None else round(off * 1e3, 3),
                "uncertainty_ms": None if unc is None else round(unc * 1e3, 3),
                "samples": self.samples}


__all__ = ["ClockOffset", "Exchange", "WINDOW", "KEEP"]
