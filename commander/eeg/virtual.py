"""The virtual subject as an EEG source, in simulated or real time.

In simulated time each :meth:`read` advances the clock by one chunk and
returns it at once (tests and the calibration run hundreds of times faster
than real time).  In real time, chunks are generated up to the clock's
``now`` (default :func:`time.perf_counter`, the commander's flip clock; the LSL
publisher passes ``pylsl.local_clock``, the same clock on Linux), so frames
presented by a live GUI are seen as they come.  When a :class:`StimulusGenerator`
is attached, the source drives it (presents every frame up to the chunk end
before generating); when the GUI presents frames itself, pass ``stimulus=None``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from telegrasp.commander.eeg.base import Chunk, EEGSource, Marker, SourceInfo, make_chunk
from telegrasp.commander.virtual.config import PRESETS, PresetConfig
from telegrasp.commander.virtual.stimulus import StimulusGenerator
from telegrasp.commander.virtual.subject import VirtualSubject, make_subject


class VirtualSource(EEGSource):
    """EEG of a :class:`VirtualSubject`.

    Parameters
    ----------
    subject : the virtual subject
    stimulus : generator to drive before each chunk (None: frames come from elsewhere);
        set to produce no frame before the subject's first sample (``start_at``)
    chunk_s : chunk length in simulated mode, seconds
    realtime : pace by ``clock`` instead of advancing simulated time
    clock : seconds, same clock as the frames' flip times
    """

    kind = "virtual"

    def __init__(self, subject: VirtualSubject, stimulus: StimulusGenerator | None = None,
                 chunk_s: float = 0.04, realtime: bool = False,
                 clock: Callable[[], float] = time.perf_counter,
                 name: str = "telegrasp-virtual"):
        self.subject = subject
        if stimulus is not None:
            # a real-time subject starts at its clock's now: the screen comes on then (the
            # first visual latency's worth of samples sees no flicker yet)
            stimulus.start_at(subject.t0)
        self.stimulus = stimulus
        self.chunk_s = float(chunk_s)
        self.realtime = realtime
        self.clock = clock
        self._info = SourceInfo(name, tuple(subject.preset.ch_names), subject.rate,
                                f"virtual-{id(subject):x}")
        self._markers_sent = 0
        self.extra_markers: list[Marker] = []

    @classmethod
    def from_config(cls, config: Any, **overrides: Any) -> VirtualSource:
        vc = config.virtual
        preset: PresetConfig = PRESETS[vc.preset]
        realtime = overrides.pop("realtime", False)
        clock = overrides.pop("clock", time.perf_counter)
        t0 = clock() if realtime else 0.0
        subject = make_subject(preset, vc.population, vc.seed, vc.subject, t0=t0)
        stim = overrides.pop("stimulus", "default")
        if stim == "default":
            stim = StimulusGenerator(preset.freqs, preset.refresh_hz,
                                     phase_locked=preset.phase_locked, seed=vc.seed)
        return cls(subject, stim, vc.chunk_s, realtime, clock, **overrides)

    @property
    def info(self) -> SourceInfo:
        return self._info

    @property
    def now(self) -> float:
        """Current time of this source: the clock in real time, else the last sample's time."""
        return self.clock() if self.realtime else self.subject.next_time - 1 / self.subject.rate

    def mark(self, marker: Marker) -> None:
        """Attach an event (e.g. a cue) to the chunk that covers its time."""
        self.extra_markers.append(marker)

    def read(self, timeout: float = 1.0) -> Chunk | None:
        if self.realtime:
            due = self.subject.next_time + self.chunk_s
            wait = due - self.clock()
            if wait > 0:
                time.sleep(min(wait, timeout))
            t_end = self.clock()
        else:
            t_end = self.subject.next_time + self.chunk_s - 1 / self.subject.rate
        if self.stimulus is not None:
            self.stimulus.drive(self.subject, t_end)
        data, ts = self.subject.generate(t_end)
        if ts.size == 0:
            return None
        return make_chunk(data, ts, self._take_markers(float(ts[-1])))

    def _take_markers(self, t_end: float) -> tuple[Marker, ...]:
        pool = list(self.extra_markers)
        if self.stimulus is not None:
            pool += self.stimulus.markers[self._markers_sent:]
            self._markers_sent = len(self.stimulus.markers)
        self.extra_markers = []
        return tuple(sorted(pool, key=lambda m: m.time))


