"""Lab Streaming Layer inlet (pylsl) and outlet.

The inlet picks a stream by name / type / source id, turns LSL's time
correction on (timestamps are mapped to this machine's ``pylsl.local_clock``)
and asks LSL to ``recover`` a lost connection.  LSL's recovery only finds a
sender with the same source id; a restarted sender with a new id would leave
the inlet waiting silently, so a watchdog re-resolves the stream (by name and
type, unless the id was pinned) when no samples came for ``no_data_timeout_s``.
The reconnect shows up as a gap in the timestamps.

Timestamps are only time-corrected by liblsl (``proc_clocksync``), not dejittered:
liblsl's dejitter is a linear fit with a 90 s half-time, which absorbs a sample loss
slowly instead of passing it as a step, so gaps went undetected and timestamps were
off by the loss for many seconds.  Chunk-push jitter is removed here instead by a
:class:`~telegrasp.commander.eeg.base.TimestampSmoother`, which restarts at a jump.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
from telegrasp.commander.eeg.base import (
    Chunk,
    EEGSource,
    SourceError,
    SourceInfo,
    TimestampSmoother,
    make_chunk,
)

try:
    import pylsl
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError("the LSL source needs pylsl (pip install pylsl) and liblsl") from exc

log = logging.getLogger(__name__)


def _predicate(name: str | None, type_: str | None, source_id: str | None) -> str:
    parts = []
    for key, val in (("name", name), ("type", type_), ("source_id", source_id)):
        if val is not None:
            if "'" in val:
                raise ValueError(f"LSL {key} {val!r} must not contain a quote")
            parts.append(f"{key}='{val}'")
    return " and ".join(parts) or "true()"


def _channel_names(info: Any) -> tuple[str, ...]:
    names = []
    ch = info.desc().child("channels").child("channel")
    while not ch.empty():
        names.append(ch.child_value("label"))
        ch = ch.next_sibling()
    n = info.channel_count()
    if len(names) != n or not all(names):
        names = [f"ch{i + 1}" for i in range(n)]
    return tuple(names)


class LSLSource(EEGSource):
    """An LSL inlet.

    Parameters
    ----------
    name, type, source_id : what to pick (None = any)
    resolve_timeout_s : how long :meth:`open` looks for the stream
    no_data_timeout_s : watchdog period (see module docs)
    max_buffer_s : inlet buffer, seconds
    dejitter_half_life_s, dejitter_jump_s : timestamp smoothing (see
        :class:`~telegrasp.commander.eeg.base.TimestampSmoother`; half-life 0 = none)
    """

    kind = "lsl"

    def __init__(self, name: str | None = None, type: str | None = "EEG",
                 source_id: str | None = None, resolve_timeout_s: float = 5.0,
                 no_data_timeout_s: float = 2.0, max_buffer_s: int = 30,
                 dejitter_half_life_s: float = 5.0, dejitter_jump_s: float = 0.05) -> None:
        self.pred = _predicate(name, type, source_id)
        self.resolve_timeout_s = resolve_timeout_s
        self.no_data_timeout_s = no_data_timeout_s
        self.max_buffer_s = max_buffer_s
        self.dejitter_half_life_s = dejitter_half_life_s
        self.dejitter_jump_s = dejitter_jump_s
        self._smoother: TimestampSmoother | None = None
        self._inlet: Any = None
        self._info: SourceInfo | None = None
        self._last_data = 0.0
        self.reconnects = 0

    @classmethod
    def from_config(cls, config: Any, **overrides: Any) -> LSLSource:
        c = config.lsl
        kw = dict(name=c.name, type=c.type, source_id=c.source_id,
                  resolve_timeout_s=c.resolve_timeout_s, no_data_timeout_s=c.no_data_timeout_s,
                  max_buffer_s=c.max_buffer_s, dejitter_half_life_s=c.dejitter_half_life_s,
                  dejitter_jump_s=c.dejitter_jump_s)
        kw.update(overrides)
        return cls(**kw)

    @property
    def info(self) -> SourceInfo:
        if self._info is None:
            raise SourceError("LSL source is not open")
        return self._info

    def _connect(self, timeout: float) -> bool:
        found = pylsl.resolve_bypred(self.pred, 1, timeout)
        if not found:
            return False
        si = found[0]
        if si.channel_format() not in (pylsl.cf_float32, pylsl.cf_double64, pylsl.cf_int32,
                                       pylsl.cf_int16):
            raise SourceError(f"LSL stream {si.name()!r} is not numeric")
        inlet = pylsl.StreamInlet(si, max_buflen=self.max_buffer_s, recover=True,
                                  processing_flags=pylsl.proc_clocksync)
        full = inlet.info(timeout=max(timeout, 1.0))
        if self._info is not None and (full.channel_count() != self._info.n_channels
                                       or full.nominal_srate() != self._info.rate):
            inlet.close_stream()
            raise SourceError(f"LSL stream {full.name()!r} came back with "
                              f"{full.channel_count()} channels at {full.nominal_srate()} Hz, "
                              f"was {self._info.n_channels} at {self._info.rate} Hz")
        names = _channel_names(full)
        if self._info is not None and names != self._info.ch_names:
            # another EEG stream, or a sender that reordered its montage: decoding it through
            # the filters calibrated on the old channels would be silently wrong
            inlet.close_stream()
            raise SourceError(f"LSL stream {full.name()!r} came back with channels "
                              f"{list(names)}, was {list(self._info.ch_names)}; refusing to "
                              "decode a different montage (recalibrate for it)")
        if full.nominal_srate() <= 0:
            inlet.close_stream()
            raise SourceError(f"LSL stream {full.name()!r} has no nominal rate (irregular)")
        inlet.open_stream(timeout=max(timeout, 1.0))
        if self._inlet is not None:
            self._inlet.close_stream()
        self._inlet = inlet
        self._info = SourceInfo(full.name(), names, float(full.nominal_srate()),
                                full.source_id())
        # a new connection is a new timeline: the reconnect must show as a step
        self._smoother = TimestampSmoother(self._info.rate, self.dejitter_half_life_s,
                                           self.dejitter_jump_s)
        self._last_data = time.monotonic()
        return True

    def open(self) -> None:
        if not self._connect(self.resolve_timeout_s):
            raise SourceError(f"no LSL stream matching {self.pred} within "
                              f"{self.resolve_timeout_s} s")

    def read(self, timeout: float = 1.0) -> Chunk | None:
        if self._inlet is None:
            raise SourceError("LSL source is not open")
        samples, ts = self._inlet.pull_chunk(timeout=timeout)
        if ts:
            self._last_data = time.monotonic()
            data = np.asarray(samples, dtype=np.float32).T
            stamps = np.asarray(ts, dtype=np.float64)
            if self._smoother is not None:
                stamps = self._smoother(stamps)
            return make_chunk(data, stamps)
        if time.monotonic() - self._last_data > self.no_data_timeout_s:
            log.warning("no LSL data for %.1f s; resolving %s again", self.no_data_timeout_s,
                        self.pred)
            if self._connect(min(timeout, 1.0)):
                self.reconnects += 1
                log.info("LSL stream found again (source id %s)", self.info.source_id)
            else:
                self._last_data = time.monotonic()  # try again after another period
        return None

    def close(self) -> None:
        if self._inlet is not None:
            self._inlet.close_stream()
            self._inlet = None


class LSLOutlet:
    """Publishes chunks as an LSL stream (``telegrasp simulate-eeg``)."""

    def __init__(self, info: SourceInfo, type_: str = "EEG", source_id: str = "") -> None:
        si = pylsl.StreamInfo(info.name, type_, info.n_channels, info.rate, pylsl.cf_float32,
                              source_id or info.source_id or info.name)
        chans = si.desc().append_child("channels")
        for c in info.ch_names:
            ch = chans.append_child("channel")
            ch.append_child_value("label", c)
            ch.append_child_value("unit", "volts")
            ch.append_child_value("type", "EEG")
        self._outlet = pylsl.StreamOutlet(si, chunk_size=0, max_buffered=60)

    def push(self, chunk: Chunk) -> None:
        """Send a chunk with the timestamp of its last sample (LSL back-fills the rest)."""
        self._outlet.push_chunk(np.ascontiguousarray(chunk.data.T), float(chunk.timestamps[-1]))

    def have_consumers(self) -> bool:
        return bool(self._outlet.have_consumers())

    def close(self) -> None:
        del self._outlet


def local_clock() -> float:
    """LSL's clock, seconds (timestamps of a time-corrected inlet are on it)."""
    return float(pylsl.local_clock())
