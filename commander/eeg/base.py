"""The EEG source interface, its values, and gap detection.

Every acquisition backend delivers :class:`Chunk` values: float32 samples
``(n_channels, n_samples)`` with one float64 timestamp per sample, in seconds
on the source's clock (for LSL: the local ``pylsl.local_clock`` after time
correction; for the virtual subject and replay: the clock they were given).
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
    """

    name: str
    ch_names: tuple[str, ...]
    rate: float
    source_id: str = ""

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
