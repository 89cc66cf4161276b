"""A log-line rate limiter, pure: keys and ``now`` in, allow / suppress out.

An executor answers every datagram, and a flood of junk (one-byte datagrams,
say) would otherwise write one log line per datagram.  The shell asks
:meth:`RateLimiter.allow` before writing a refusal or drop line: at most
``burst`` lines per key (a reason code) in each ``window_s``, the others
counted; when a window with suppressed lines ends, :meth:`RateLimiter.expired`
hands back how many, for one summary line.  The protocol's own counters are
not affected: they count every datagram.
"""

from __future__ import annotations

from dataclasses import dataclass, field

#: Keys tracked at once; further ones share the key ``OTHER`` (the reason codes
#: are a short list, so this only bounds memory against a misuse).
MAX_KEYS = 64
OTHER = "OTHER"


@dataclass
class _Window:
    start: float
    lines: int = 0
    suppressed: int = 0


@dataclass
class RateLimiter:
    """At most ``burst`` events per key in each ``window_s`` seconds.

    Parameters
    ----------
    burst : int
        Lines allowed per key and window.
    window_s : float
        Window length, s; a key's window starts at its first event.
    """

    burst: int = 5
    window_s: float = 1.0
    _windows: dict[str, _Window] = field(default_factory=dict)
    _ended: list[tuple[str, int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.burst < 1:
            raise ValueError(f"burst must be at least 1, not {self.burst}")
        if not self.window_s > 0:
            raise ValueError(f"window_s must be positive, not {self.window_s}")

    def allow(self, key: str, now: float) -> bool:
        """Count one event of ``key``; True if its line should be written."""
        if key not in self._windows and len(self._windows) >= MAX_KEYS:
            key = OTHER
        window = self._windows.get(key)
        if window is None or now >= window.start + self.window_s:
            if window is not None and window.suppressed:
                self._ended.append((key, window.suppressed))
            window = self._windows[key] = _Window(now)
        if window.lines < self.burst:
            window.lines += 1
            return True
        window.suppressed += 1
        return False

    def expired(self, now: float) -> list[tuple[str, int]]:
        """``(key, suppressed)`` of every window that has ended with lines suppressed.

        Each is returned once; ended windows are forgotten.
        """
        out, self._ended = self._ended, []
        for key, window in list(self._windows.items()):
            if now >= window.start + self.window_s:
                del self._windows[key]
                if window.suppressed:
                    out.append((key, window.suppressed))
        return out

    def next_expiry(self) -> float | None:
        """When a window with suppressed lines ends (for the shell's timer), or None."""
        if self._ended:
            return float("-inf")  # due already
        ends = [w.start + self.window_s for w in self._windows.values() if w.suppressed]
        return min(ends) if ends else None
