"""A wide-area link's behaviour, one direction, as a pure and seeded model.

The kernel here has no ``netem``, so the impaired link is a user-space relay
(:mod:`telegrasp.lab.wan.relay`) that asks this model, for each datagram or
TCP segment it forwards, when (and whether, and how often) it arrives:

- ``delay_ms`` one-way delay, plus ``jitter_ms`` (normal, clipped at zero
  extra delay below ``-delay``);
- ``loss``: the long-run fraction lost, independently (``burst=False``) or in
  bursts (``burst=True``: a Gilbert model whose bad state loses everything and
  lasts ``burst_len`` packets on average, with the same long-run loss);
- ``duplicate``: the fraction delivered twice;
- ``reorder``: the fraction held back by an extra ``reorder_ms`` (so later
  packets overtake them), as jitter reorders on a real path;
- ``rate_mbit``: a bandwidth cap (the packets queue behind each other at the
  link's rate; a queue longer than ``queue_ms`` drops the newcomer, as a
  router's tail drop does).

:class:`Direction` gives UDP's view (each datagram on its own: lost,
late, duplicated, reordered).  :class:`StreamDirection` gives TCP's view of
the same link: the bytes arrive in order, exactly once, and a lost segment
is sent again after a fast retransmission (1.5 round trips: the duplicate
acknowledgements, or Linux's tail-loss probe, take about that long), a
retransmission that is lost too after a retransmission timeout (at least
200 ms, Linux's minimum RTO); everything behind it waits: head-of-line
blocking, as a real TCP connection shows it.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

#: Linux's minimum retransmission timeout, s.
MIN_RTO_S = 0.200


@dataclass(frozen=True)
class Impairment:
    """One direction of the link (the other direction is usually the same)."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    burst: bool = False
    burst_len: float = 4.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_ms: float = 10.0
    rate_mbit: float | None = None
    queue_ms: float = 200.0

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ValueError(f"{name} must be in [0, 1), not {v}")
        if self.delay_ms < 0 or self.jitter_ms < 0 or self.reorder_ms < 0:
            raise ValueError("delays must not be negative")
        if self.rate_mbit is not None and self.rate_mbit <= 0:
            raise ValueError(f"rate_mbit must be positive, not {self.rate_mbit}")
        if self.burst_len < 1:
            raise ValueError(f"burst_len must be at least 1 packet, not {self.burst_len}")

    @classmethod
    def for_rtt(cls, rtt_ms: float, jitter_ms: float = 0.0, loss: float = 0.0,
                burst: bool = False, rate_mbit: float | None = None) -> Impairment:
        """One direction of a link with round trip ``rtt_ms`` (half each way) and
        ``jitter_ms`` of round-trip jitter (split between the two directions)."""
        return cls(delay_ms=rtt_ms / 2, jitter_ms=jitter_ms / math.sqrt(2), loss=loss,
                   burst=burst, rate_mbit=rate_mbit)


class _Loss:
    """Independent or Gilbert (bursty) losses with the same long-run rate."""

    def __init__(self, imp: Impairment, rng: random.Random) -> None:
        self.rng = rng
        self.p = imp.loss
        self.burst = imp.burst and imp.loss > 0
        # bad -> good after burst_len packets on average; good -> bad so that the
        # stationary share of bad packets is the loss rate
        self.p_bg = 1.0 / imp.burst_len
        self.p_gb = imp.loss * self.p_bg / (1.0 - imp.loss) if self.burst else 0.0
        self.bad = False

    def lost(self) -> bool:
        if not self.burst:
            return self.p > 0 and self.rng.random() < self.p
        self.bad = (self.rng.random() >= self.p_bg) if self.bad else \
            (self.rng.random() < self.p_gb)
        return self.bad


class Direction:
    """The UDP view: :meth:`send` -> the arrival times of one datagram (empty: lost)."""

    def __init__(self, imp: Impairment, seed: int = 0) -> None:
        self.imp = imp
        self.rng = random.Random(seed)
        self._loss = _Loss(imp, self.rng)
        self._free_at = 0.0  # when the capped link has sent what it holds

    def _queue(self, now: float, size: int) -> float | None:
        """When the datagram has gone onto the wire (None: the queue is full)."""
        if self.imp.rate_mbit is None:
            return now
        start = max(now, self._free_at)
        if start - now > self.imp.queue_ms / 1e3:
            return None
        self._free_at = start + size * 8 / (self.imp.rate_mbit * 1e6)
        return self._free_at

    def _latency(self) -> float:
        imp = self.imp
        d = imp.delay_ms + (self.rng.gauss(0.0, imp.jitter_ms) if imp.jitter_ms else 0.0)
        if imp.reorder and self.rng.random() < imp.reorder:
            d += imp.reorder_ms
        return max(0.0, d) / 1e3

    def send(self, now: float, size: int) -> list[float]:
        """Arrival times, s (``now`` is when it was handed to the link)."""
        sent = self._queue(now, size)
        if sent is None or self._loss.lost():
            return []
        out = [sent + self._latency()]
        if self.imp.duplicate and self.rng.random() < self.imp.duplicate:
            out.append(sent + self._latency())
        return out


class StreamDirection:
    """The TCP view: :meth:`send` -> when a segment's bytes are delivered, in order.

    A lost segment is sent again after :attr:`fast_s` (1.5 round trips, at least
    5 ms), then after :attr:`rto_s` each time (the round trip plus four jitters, at
    least :data:`MIN_RTO_S`), lost again with the same chance each time; nothing
    behind it is delivered before it.
    """

    def __init__(self, imp: Impairment, seed: int = 0) -> None:
        self.imp = imp
        self._link = Direction(Impairment(imp.delay_ms, imp.jitter_ms, imp.loss, imp.burst,
                                          imp.burst_len, 0.0, 0.0, imp.reorder_ms,
                                          imp.rate_mbit, math.inf), seed)
        self._last = 0.0
        rtt = 2 * imp.delay_ms / 1e3
        self.fast_s = max(0.005, 1.5 * rtt)
        self.rto_s = max(MIN_RTO_S, rtt + 4 * imp.jitter_ms / 1e3)

    def send(self, now: float, size: int) -> float:
        t = now
        for attempt in range(64):  # a link that loses everything still ends
            got = self._link.send(t, size)
            if got:
                break
            t += self.fast_s if attempt == 0 else self.rto_s
        else:
            got = [t]
        self._last = max(self._last, got[0])
        return self._last


__all__ = ["Impairment", "Direction", "StreamDirection", "MIN_RTO_S"]
