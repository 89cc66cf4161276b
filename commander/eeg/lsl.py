"""Lab Streaming Layer inlet (pylsl) and outlet.

The inlet picks a stream by name / type / source id, turns LSL's time
correction on (timestamps are mapped to this machine's ``pylsl.local_clock``)
and asks LSL to ``recover`` a lost connection.  LSL's recovery only finds a
sender with the same source id; a restarted sender with a new id would leave
the inlet waiting silently, so a watchdog re-resolves the stream (by name and
type, unless the id was pinned) when no samples came for ``no_data_timeout_s``.
The reconnect shows up as a gap in the timestamps.  :meth:`LSLSource.read` returns
as soon as a sample is there (at most one chunk every ``MIN_READ_S``), not when its
timeout ends, so a chunk is no later than the sender made it.

Units: each channel's ``<unit>`` in the stream description (``microvolts``, ``uV``,
``µV``, ...; see :mod:`~telegrasp.commander.eeg.units`) gives its factor to volts, so
chunks are in volts whatever the sender uses, channel by channel.  Channels whose
unit is not named take the setting ``eeg.lsl.unit``; without it such a stream is
refused, as is one whose named units disagree with the setting: a unit guessed
wrong is a factor of a million, and every window would be refused as saturated
(or as flat).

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
from telegrasp.commander.eeg.units import ACCEPTED, UNITS, canonical_unit

try:
    import pylsl
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError("the LSL source needs pylsl (pip install pylsl) and liblsl") from exc

log = logging.getLogger(__name__)

#: Shortest time between two chunks, seconds: a read returns as soon as a sample is there,
#: but no sooner than this after the last one (at most 100 chunks a second).
MIN_READ_S = 0.01
#: Most samples one read takes.
MAX_PULL = 4096


def _predicate(name: str | None, type_: str | None, source_id: str | None) -> str:
    parts = []
    for key, val in (("name", name), ("type", type_), ("source_id", source_id)):
        if val is not None:
            if "'" in val:
                raise ValueError(f"LSL {key} {val!r} must not contain a quote")
            parts.append(f"{key}='{val}'")
    return " and ".join(parts) or "true()"


#: How to give the unit of a stream that names none, for error messages.
UNIT_SETTING = ('set eeg.lsl.unit to the unit the sender uses: [commander.eeg.lsl] '
                'unit = "microvolts" in the TOML file, or the environment variable '
                'TELEGRASP_COMMANDER__EEG__LSL__UNIT=microvolts')


def _channels(info: Any) -> tuple[tuple[str, ...], tuple[str | None, ...], tuple[str, ...]]:
    """Labels, units (None where not named) and types (``"EEG"`` where not named).

    A description whose channel count does not match the stream's says nothing
    about its channels: generic labels, no units.
    """
    labels: list[str] = []
    units: list[str | None] = []
    types: list[str] = []
    ch = info.desc().child("channels").child("channel")
    while not ch.empty():
        labels.append(ch.child_value("label"))
        units.append(ch.child_value("unit").strip() or None)
        types.append(ch.child_value("type").strip() or "EEG")
        ch = ch.next_sibling()
    n = info.channel_count()
    generic = tuple(f"ch{i + 1}" for i in range(n))
    if len(labels) != n:
        return generic, (None,) * n, ("EEG",) * n
    return (tuple(labels) if all(labels) else generic), tuple(units), tuple(types)


def resolve_units(stream: str, ch_names: tuple[str, ...], declared: tuple[str | None, ...],
                  setting: str | None) -> tuple[np.ndarray, str]:
    """Per-channel factors to volts, and the ``unit_in`` of :class:`SourceInfo`.

    Parameters
    ----------
    stream : the stream's name, for messages
    ch_names : channel labels
    declared : each channel's unit as the stream names it (None: not named)
    setting : ``eeg.lsl.unit`` (a canonical name), or None

    Raises
    ------
    SourceError
        A named unit that is not a voltage unit (naming the channel and the unit); a
        named unit that disagrees with ``setting`` (naming both); channels without a
        unit and no ``setting`` (naming the setting and how to give it).
    """
    canon: list[str] = []
    missing: list[str] = []
    for ch, unit in zip(ch_names, declared, strict=True):
        if unit is None:
            if setting is None:
                missing.append(ch)
            else:
                canon.append(setting)
            continue
        try:
            c = canonical_unit(unit)
        except ValueError:
            raise SourceError(f"LSL stream {stream!r}: channel {ch!r} has unit {unit!r}, "
                              f"which is not a voltage unit; accepted: {ACCEPTED}") from None
        if setting is not None and c != setting:
            raise SourceError(f"LSL stream {stream!r}: channel {ch!r} is in {c} (unit "
                              f"{unit!r}) but eeg.lsl.unit is {setting!r}; remove the setting "
                              "or make it match the stream")
        canon.append(c)
    if missing:
        raise SourceError(f"LSL stream {stream!r} names no unit for channel(s) "
                          f"{', '.join(missing)}; {UNIT_SETTING}")
    scale = np.array([UNITS[c] for c in canon], dtype=np.float64)
    unit_in = canon[0] if len(set(canon)) == 1 else "mixed:" + ",".join(canon)
    return scale, unit_in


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
    unit : unit of the channels whose unit the stream does not name (see module docs)
    """

    kind = "lsl"

    def __init__(self, name: str | None = None, type: str | None = "EEG",
                 source_id: str | None = None, resolve_timeout_s: float = 5.0,
                 no_data_timeout_s: float = 2.0, max_buffer_s: int = 30,
                 dejitter_half_life_s: float = 5.0, dejitter_jump_s: float = 0.05,
                 unit: str | None = None) -> None:
        self.pred = _predicate(name, type, source_id)
        try:
            self.unit = None if unit is None else canonical_unit(unit)
        except ValueError as exc:
            raise SourceError(f"eeg.lsl.unit: {exc}") from None
        self._scale = np.ones(0)
        self.resolve_timeout_s = resolve_timeout_s
        self.no_data_timeout_s = no_data_timeout_s
        self.max_buffer_s = max_buffer_s
        self.dejitter_half_life_s = dejitter_half_life_s
        self.dejitter_jump_s = dejitter_jump_s
        self._smoother: TimestampSmoother | None = None
        self._inlet: Any = None
        self._info: SourceInfo | None = None
        self._last_data = 0.0
        self._next_read = 0.0
        self.reconnects = 0

    @classmethod
    def from_config(cls, config: Any, **overrides: Any) -> LSLSource:
        c = config.lsl
        kw = dict(name=c.name, type=c.type, source_id=c.source_id,
                  resolve_timeout_s=c.resolve_timeout_s, no_data_timeout_s=c.no_data_timeout_s,
                  max_buffer_s=c.max_buffer_s, dejitter_half_life_s=c.dejitter_half_life_s,
                  dejitter_jump_s=c.dejitter_jump_s, unit=c.unit)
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
        names, units, types = _channels(full)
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
        try:
            scale, unit_in = resolve_units(full.name(), names, units, self.unit)
        except SourceError:
            inlet.close_stream()
            raise
        inlet.open_stream(timeout=max(timeout, 1.0))
        try:
            # the first clock offset takes LSL about 0.6 s: here, not in the first read
            inlet.time_correction(timeout=max(timeout, 1.0))
        except (TimeoutError, RuntimeError) as exc:
            log.warning("LSL stream %r: no clock offset yet (%s)", full.name(), exc)
        if self._inlet is not None:
            self._inlet.close_stream()
        self._inlet = inlet
        self._scale = scale if np.any(scale != 1.0) else np.ones(0)
        self._info = SourceInfo(full.name(), names, float(full.nominal_srate()),
                                full.source_id(), unit_in=unit_in, header_xml=full.as_xml(),
                                ch_types=types)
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
        # liblsl's pull waits for max_samples or the timeout, which held every chunk back by
        # the whole timeout: wait for the first sample only, then take what is there
        samples, ts = self._inlet.pull_chunk(timeout=timeout, max_samples=1)
        if ts:
            self._last_data = now = time.monotonic()
            if now < self._next_read:  # a sender pushing sample by sample: batch a little
                time.sleep(self._next_read - now)
            more, more_ts = self._inlet.pull_chunk(timeout=0.0, max_samples=MAX_PULL)
            samples, ts = list(samples) + list(more), list(ts) + list(more_ts)
            self._next_read = time.monotonic() + MIN_READ_S
            data: np.ndarray
            if self._scale.size:  # to volts, channel by channel
                data = np.asarray(samples, dtype=np.float64).T * self._scale[:, None]
            else:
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

    def time_correction(self, timeout: float = 1.0) -> float:
        """LSL's estimate of the sender's clock offset, seconds (added to its stamps).

        The inlet applies it already (``proc_clocksync``); this reports its size, about 0
        for a sender on this host.
        """
        if self._inlet is None:
            raise SourceError("LSL source is not open")
        return float(self._inlet.time_correction(timeout=timeout))

    def close(self) -> None:
        if self._inlet is not None:
            self._inlet.close_stream()
            self._inlet = None


class LSLOutlet:
    """Publishes chunks as an LSL stream (``telegrasp simulate-eeg``).

    Parameters
    ----------
    info : the stream's name, channels and rate (``ch_types`` when given, else all EEG)
    type_ : the LSL stream type
    source_id : the sender's identity (default ``info.source_id``, else its name)
    unit : the unit to publish in (any spelling of :mod:`~telegrasp.commander.eeg.units`):
        every channel's ``<unit>`` is its canonical name, and :meth:`push` scales the
        volts of a chunk into it
    """

    def __init__(self, info: SourceInfo, type_: str = "EEG", source_id: str = "",
                 unit: str = "volts") -> None:
        self.unit = canonical_unit(unit)
        self._factor = 1.0 / UNITS[self.unit]
        types = info.ch_types if len(info.ch_types) == info.n_channels else \
            ("EEG",) * info.n_channels
        si = pylsl.StreamInfo(info.name, type_, info.n_channels, info.rate, pylsl.cf_float32,
                              source_id or info.source_id or info.name)
        chans = si.desc().append_child("channels")
        for c, t in zip(info.ch_names, types, strict=True):
            ch = chans.append_child("channel")
            ch.append_child_value("label", c)
            ch.append_child_value("unit", self.unit)
            ch.append_child_value("type", t)
        self._outlet = pylsl.StreamOutlet(si, chunk_size=0, max_buffered=60)

    def push(self, chunk: Chunk) -> None:
        """Send a chunk (volts) with the timestamp of its last sample (LSL back-fills the rest)."""
        data = chunk.data.T if self._factor == 1.0 else chunk.data.T * np.float32(self._factor)
        self._outlet.push_chunk(np.ascontiguousarray(data, dtype=np.float32),
                                float(chunk.timestamps[-1]))

    def have_consumers(self) -> bool:
        return bool(self._outlet.have_consumers())

    def close(self) -> None:
        del self._outlet


def local_clock() -> float:
    """LSL's clock, seconds (timestamps of a time-corrected inlet are on it)."""
    return float(pylsl.local_clock())
