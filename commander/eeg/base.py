"""The EEG source interface, its values, and gap detection.

Every acquisition backend delivers :class:`Chunk` values: float32 samples
``(n_channels, n_samples)`` in volts (a source scales its own unit, see
:attr:`SourceInfo.unit_in`), with one float64 timestamp per sample in seconds.

The clock
---------
Live sources stamp samples on the commander's flip and onset clock,
:func:`time.perf_counter`, which on Linux is ``CLOCK_MONOTONIC``, the clock of
``pylsl.local_clock`` too.  How close the newest sample's timestamp is to
``time.perf_counter()`` when its chunk is received (``tests/test_eeg_clocks.py``
holds each source to its bound on a quiet machine):

- ``virtual`` in real time: samples are generated up to the clock's now, so within
  one chunk plus a sample (20 ms);
- ``lsl``: the sender's stamps, time-corrected to ``pylsl.local_clock`` and smoothed
  (:class:`TimestampSmoother`); on loopback within 20 ms of receipt plus however
  late the sender stamps its samples (an amplifier's own latency is not seen);
- ``brainflow``: BrainFlow's wall-clock stamps mapped onto ``perf_counter`` and
  rebuilt from the package counter, within 20 ms;
- ``npz`` / ``xdf`` replay in real time: the file's timeline moved onto
  ``perf_counter`` at the first read, within 20 ms.  Replayed as fast as possible
  (``realtime = false``), the file's own timestamps are kept.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np


class SourceError(RuntimeError):
    """A source cannot deliver (missing package, stream not found, stopped, bad data)."""


@dataclass(frozen=True)
class SourceInfo:
    """What a source delivers.

    Attributes
    ----------
    name : stream or device name
    ch_names : channel labels, one per row of a chunk
    rate : nominal sampling rate in Hz
    source_id : stable identity of the sender where the backend has one ("" otherwise)
    unit_in : the unit the source delivered its samples in, before they were scaled to
        volts: a canonical name of :mod:`~telegrasp.commander.eeg.units` (``"microvolts"``),
        or ``"mixed:"`` and one canonical name per channel, comma-separated, when the
        channels differ (``"mixed:microvolts,millivolts"``)
    header_xml : the source's own description of the stream (an LSL stream's full
        ``StreamInfo.as_xml()``, a small XML naming a BrainFlow board), for the recording;
        "" where the source has none
    ch_types : per-channel type from the source's description (``"EEG"``, ``"EOG"``, ...);
        empty when the source says nothing (then every channel is taken for EEG)
    """

    name: str
    ch_names: tuple[str, ...]
    rate: float
    source_id: str = ""
    unit_in: str = "volts"
    header_xml: str = ""
    ch_types: tuple[str, ...] = ()

    @property
    def n_channels(self) -> int:
        return len(self.ch_names)


@dataclass(frozen=True)
class Marker:
    """An event on the EEG clock (e.g. a gaze onset: the flicker phase restarts here).

    Attributes
    ----------
    time : seconds on the source clock
    label : e.g. ``"onset"``, ``"cue"``
    value : the target class index, or -1 for none
    """

    time: float
    label: str
    value: int = -1


@dataclass(frozen=True)
class Chunk:
    """A block of samples.

    Attributes
    ----------
    data : (n_channels, n_samples) float32, volts
    timestamps : (n_samples,) float64 seconds on the source clock
    markers : events whose time falls within this chunk's span (or before the next chunk)
    """

    data: np.ndarray
    timestamps: np.ndarray
    markers: tuple[Marker, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.data.ndim != 2:
            raise ValueError(f"chunk data must be (n_channels, n_samples), got {self.data.shape}")
        if self.timestamps.shape != (self.data.shape[1],):
            raise ValueError(f"timestamps shape {self.timestamps.shape} does not match "
                             f"{self.data.shape[1]} samples")

    @property
    def n_samples(self) -> int:
        return int(self.data.shape[1])


def make_chunk(data: np.ndarray, timestamps: np.ndarray,
               markers: tuple[Marker, ...] = ()) -> Chunk:
    """Build a :class:`Chunk`, converting to float32 / float64."""
    return Chunk(np.ascontiguousarray(data, dtype=np.float32),
                 np.ascontiguousarray(timestamps, dtype=np.float64), tuple(markers))


class EEGSource(ABC):
    """Base of all acquisition adapters.

    Use as a context manager, or call :meth:`open` and :meth:`close`.  ``read``
    returns the next chunk, or None when nothing arrived within ``timeout``;
    a source that has stopped for good raises :class:`SourceError`.
    """

    #: Registry name.
    kind: str = ""

    @property
    @abstractmethod
    def info(self) -> SourceInfo:
        """Channel names, nominal rate, name and source id."""

    def open(self) -> None:  # noqa: B027 - optional hook
        """Connect / start streaming (default: nothing to do)."""

    @abstractmethod
    def read(self, timeout: float = 1.0) -> Chunk | None:
        """Next chunk, or None when none arrived within ``timeout`` seconds."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the device or stream (default: nothing to do)."""

    def __enter__(self) -> EEGSource:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def chunks(self, timeout: float = 1.0) -> Iterator[Chunk]:
        """Iterate over chunks until the source ends (raises SourceError on a stall)."""
        while True:
            chunk = self.read(timeout)
            if chunk is None:
                if getattr(self, "exhausted", False):
                    return
                continue
            yield chunk


@dataclass(frozen=True)
class Gap:
    """Missing samples between two timestamps.

    Attributes
    ----------
    after : timestamp of the last sample before the gap
    before : timestamp of the first sample after it
    missing : estimated number of samples lost
    """

    after: float
    before: float
    missing: int


def find_gaps(timestamps: np.ndarray, rate: float, tolerance: float = 1.5,
              previous: float | None = None) -> list[tuple[int, Gap]]:
    """Gaps in a run of timestamps.

    Parameters
    ----------
    timestamps : (n,) seconds
    rate : nominal Hz
    tolerance : a step longer than ``tolerance / rate`` (or backwards) is a gap
    previous : the timestamp before ``timestamps[0]`` (from the previous chunk), if any

    Returns
    -------
    list of ``(index, Gap)`` where ``index`` is the first sample after the gap.
    """
    ts = np.asarray(timestamps, dtype=np.float64)
    if previous is not None:
        ts = np.concatenate([[previous], ts])
    if ts.size < 2:
        return []
    dt = np.diff(ts)
    bad = np.nonzero((dt > tolerance / rate) | (dt <= 0))[0]
    offset = 0 if previous is not None else 1  # index in the caller's array
    return [(int(i) + offset,
             Gap(float(ts[i]), float(ts[i + 1]), max(int(round(dt[i] * rate)) - 1, 0)))
            for i in bad]


class GapDetector:
    """Streaming gap detection over successive chunks (pure).

    Parameters
    ----------
    rate : nominal Hz
    tolerance : see :func:`find_gaps`
    """

    def __init__(self, rate: float, tolerance: float = 1.5) -> None:
        self.rate = float(rate)
        self.tolerance = float(tolerance)
        self._last: float | None = None
        self.gaps: list[Gap] = []

    def feed(self, timestamps: np.ndarray) -> list[tuple[int, Gap]]:
        """Gaps ending in this chunk, as ``(index of first sample after, Gap)``."""
        ts = np.asarray(timestamps, dtype=np.float64)
        if ts.size == 0:
            return []
        found = find_gaps(ts, self.rate, self.tolerance, self._last)
        self._last = float(ts[-1])
        self.gaps.extend(g for _, g in found)
        return found

    def reset(self) -> None:
        self._last = None


class TimestampSmoother:
    """Removes chunk-timestamp jitter, and restarts at a jump so a sample loss stays a step.

    Many senders stamp a whole chunk with the time it was pushed, so chunk-to-chunk
    timestamps jitter by milliseconds (more than the gap tolerance of 1.5 samples).  The
    smoother models sample ``k`` since the last restart as ``anchor + k / rate + offset``
    and tracks ``offset`` (the mean jitter and the slow drift of the sender's clock) with an
    exponential average of half-time ``half_life_s``.  A sample further than ``jump_s``
    from that prediction (lost samples, a reconnect, a clock step) restarts the model at
    that sample, so the jump passes through whole and :class:`GapDetector` sees it.  A
    loss shorter than ``jump_s`` is absorbed (timestamps up to that much off, settling
    within about ``half_life_s``).  Pure: feed it chunks, get smoothed timestamps.

    Parameters
    ----------
    rate : nominal Hz
    half_life_s : half-time of the offset average, seconds (0 = no smoothing)
    jump_s : a deviation beyond this restarts the model, seconds
    """

    def __init__(self, rate: float, half_life_s: float = 5.0, jump_s: float = 0.05) -> None:
        if rate <= 0 or half_life_s < 0 or jump_s <= 0:
            raise ValueError(f"need rate > 0, half_life_s >= 0, jump_s > 0; got {rate}, "
                             f"{half_life_s}, {jump_s}")
        self.rate = float(rate)
        self.half_life_s = float(half_life_s)
        self.jump_s = float(jump_s)
        # per-sample forgetting factor of the exponential average
        self._alpha = 1.0 - 2.0 ** (-1.0 / (half_life_s * rate)) if half_life_s > 0 else 1.0
        self.restarts = 0
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new stream); the next sample starts the model."""
        self._anchor: float | None = None
        self._k = 0  # samples since the anchor
        self._n = 0  # samples averaged since the anchor
        self._offset = 0.0

    def __call__(self, timestamps: np.ndarray) -> np.ndarray:
        """Smoothed copy of ``timestamps`` ``(n,)`` seconds."""
        ts = np.asarray(timestamps, dtype=np.float64)
        if self.half_life_s == 0:
            return ts.copy()
        out = np.empty_like(ts)
        step = 1.0 / self.rate
        for i, t in enumerate(ts):
            if self._anchor is None:
                self._anchor, self._k, self._n, self._offset = float(t), 0, 0, 0.0
            nominal = self._anchor + self._k * step
            r = float(t) - nominal - self._offset
            if abs(r) > self.jump_s:
                self.restarts += 1
                self._anchor, self._k, self._n, self._offset = float(t), 0, 0, 0.0
                nominal, r = float(t), 0.0
            # a plain mean until the average's memory is reached, so the first samples'
            # jitter does not linger
            self._n += 1
            self._offset += max(1.0 / self._n, self._alpha) * r
            out[i] = nominal + self._offset
            self._k += 1
        return out
