"""The live signal path between a source and a decoder.

:class:`SignalBuffer` takes raw chunks, filters them causally and keeps the
filtered samples with their timestamps, and the raw samples beside them.
:meth:`SignalBuffer.window` returns a window for the decoder, or a
:class:`BadWindow` saying why there is none: a gap in the samples, raw samples
in that window that fail the quality checks, filters still settling, or samples
not there yet.  Quality is judged on the window's own raw samples (and, for the
rate, the stream up to its end), never on a chunk as it arrived, so the verdict
for a window does not depend on how the source chunked its samples: one sample
per read and a second per read give the same windows and the same refusals.
It is pure (no threads, no clock): the caller feeds chunks and asks for windows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from telegrasp.commander.eeg.base import Chunk, GapDetector, Marker, SourceInfo
from telegrasp.commander.signal.config import FilterConfig, QualityConfig
from telegrasp.commander.signal.filters import Preprocessor
from telegrasp.commander.signal.quality import (
    QualityReport,
    check_stream,
    check_window,
    flat_run_samples,
    run_ptp,
)


class StreamMismatch(ValueError):
    """The source's montage or rate is not the one the decoder was calibrated for."""


@dataclass(frozen=True)
class BadWindow:
    """No window: ``reason`` says why (a gap, bad signal, not enough samples).

    ``pending`` is True when the samples are simply not there yet (ask again later),
    False when the span can never give a window (a gap, bad signal, history dropped).
    """

    reason: str
    pending: bool = False


class _History:
    """The newest ``keep`` columns of an appended array, O(1) per column appended.

    Exactly the last ``keep`` columns are visible whatever the sizes appended, so
    what a window sees does not depend on how its samples were chunked.
    """

    def __init__(self, rows: int | None, keep: int, dtype: type) -> None:
        self.keep = max(1, int(keep))
        shape = (2 * self.keep,) if rows is None else (rows, 2 * self.keep)
        self._buf: np.ndarray = np.zeros(shape, dtype)
        self._n = 0

    def append(self, x: np.ndarray) -> None:
        m = x.shape[-1]
        if m >= self.keep:
            self._buf[..., :self.keep] = x[..., m - self.keep:]
            self._n = self.keep
            return
        if self._n + m > self._buf.shape[-1]:
            self._buf[..., :self.keep - m] = self._buf[..., self._n - self.keep + m:self._n]
            self._n = self.keep - m
        self._buf[..., self._n:self._n + m] = x
        self._n += m

    def clear(self) -> None:
        self._n = 0

    def view(self) -> np.ndarray:
        """The kept columns (a view: copy before the next append if it must last)."""
        return self._buf[..., max(0, self._n - self.keep):self._n]


class SignalBuffer:
    """Causal filtering + a ring buffer of filtered samples + the raw samples to judge them by.

    Samples that are not finite or saturated are never filtered (a NaN or a rail value
    against a volt-scale electrode offset rings for seconds): the filters restart at
    the next good sample, as after a gap, and after the end of a flat stretch (a lead
    that comes back).  Every restart is followed by ``quality.settle_s`` of refused
    windows.  All of it is decided sample by sample, never per chunk.

    Parameters
    ----------
    info : the source's description
    filters, quality : settings
    keep_s : how much filtered history to keep, seconds
    expected_channels, expected_rate : refuse a source that does not match (StreamMismatch)
    """

    def __init__(self, info: SourceInfo, filters: FilterConfig, quality: QualityConfig,
                 keep_s: float = 30.0, expected_channels: tuple[str, ...] | None = None,
                 expected_rate: float | None = None) -> None:
        report = check_stream(info.ch_names, info.rate, expected_channels, expected_rate)
        if not report.ok:
            raise StreamMismatch(f"EEG source {info.name!r} does not match the configuration: "
                                 + "; ".join(report.problems))
        self.info = info
        self.quality = quality
        self.pre = Preprocessor(filters, info.rate)
        self.rate = self.pre.rate_out
        self.gaps = GapDetector(info.rate)
        self._keep = int(keep_s * self.rate)
        c = info.n_channels
        self._x = _History(c, self._keep, np.float32)
        self._t = _History(None, self._keep, np.float64)
        # raw samples as they came, for the window checks: the kept filtered history plus
        # the span the rate is measured over before it
        keep_raw = int((keep_s + quality.rate_span_s) * info.rate) + 2
        self._raw = _History(c, keep_raw, np.float32)
        self._raw_t = _History(None, keep_raw, np.float64)
        self._gaps: list[tuple[float, float, str]] = []  # (last before, first after, reason)
        self._settle: list[tuple[float, float, str]] = []  # filters settling after a restart
        self._seg_starts: list[float] = []  # first sample after each gap
        self.markers: list[Marker] = []
        self.last_report = QualityReport(True)
        self._rate_ts = np.zeros(0)  # raw timestamps since the last gap, for feed's report
        self._reset_pending = False
        # the end of a flat stretch (per channel, from the last restart on): the newest
        # run - 1 raw samples and whether the newest sample closed a flat run
        self._run = flat_run_samples(quality, info.rate)
        self._tail = np.zeros((c, 0), np.float32)
        self._stuck = np.zeros(c, bool)
        self._latest = -np.inf  # newest sample received, refused ones included

    def feed(self, chunk: Chunk) -> QualityReport:
        """Add one raw chunk.

        Returns what was seen in it, for a status line: channels with non-finite or
        saturated samples, channels flat for ``flat_run_s`` at its end, and the rate
        measured over the last ``rate_span_s`` or more of the stream.  Decisions do
        not use it: :meth:`window` judges the samples of each window itself.
        """
        if chunk.data.shape[0] != self.info.n_channels:
            rep = QualityReport(False, (f"chunk has {chunk.data.shape[0]} channels, stream "
                                        f"has {self.info.n_channels}",))
            self.last_report = rep
            return rep
        self.markers.extend(chunk.markers)
        ts = chunk.timestamps
        n = chunk.n_samples
        if not n:
            return QualityReport(True)
        x = chunk.data
        found = self.gaps.feed(ts)
        back = [i for i, gap in found if gap.before < gap.after]
        if back:
            # The clock stepped back: what came before cannot be ordered with what follows,
            # so that history is dropped (windows over it are refused) and the stream starts
            # again at the step, as after a gap.
            j = back[-1]
            self._forget()
            x, ts = x[:, j:], ts[j:]
            n = ts.size
            found = [(i - j, gap) for i, gap in found if i > j]
        self._raw.append(x)
        self._raw_t.append(ts)
        cuts = set()
        for i, gap in found:
            self._gaps.append((gap.after, gap.before, f"gap of {gap.missing} samples between "
                               f"{gap.after:.3f} s and {gap.before:.3f} s"))
            self._seg_starts.append(gap.before)
            cuts.add(i)
        # NaN compares False, so a NaN is neither below the limit nor at or above it
        ok = np.abs(x) < self.quality.saturation_v
        bad = ~ok.all(axis=0)
        if cuts or bad.any():
            # pieces between gaps and between runs of good and of refused samples
            edges = sorted(cuts | {0, n} | {int(i) + 1 for i in np.nonzero(np.diff(bad))[0]})
            for a, b in zip(edges[:-1], edges[1:], strict=True):
                if a in cuts:
                    self._reset_pending = True
                if bad[a]:
                    self._reset_pending = True  # never filtered; restart at the next good one
                    continue
                self._filter(x[:, a:b], ts[a:b])
        else:
            self._filter(x, ts)
        self._latest = max(self._latest, float(ts[-1]))
        problems: list[str] = []
        masks = [(self._stuck, f"channels flat for {self.quality.flat_run_s:g} s")]
        if bad.any():
            finite = np.isfinite(x)
            masks += [(~finite.all(axis=1), "NaN or infinite samples on"),
                      ((finite & ~ok).any(axis=1), "saturated channels")]
        for mask, what in masks:
            if mask.any():
                names = np.asarray(self.info.ch_names)[mask]
                problems.append(f"{what}: {', '.join(str(c) for c in names)}")
        if cuts:  # the rate is measured from the last gap on
            self._rate_ts = np.zeros(0)
        rep = self._check_rate(ts[max(cuts, default=0):],
                               QualityReport(not problems, tuple(problems)))
        self.last_report = rep
        self._prune()
        return rep

    def _filter(self, x: np.ndarray, ts: np.ndarray) -> None:
        """Filter good samples ``x (C, m)``, restarting where a flat stretch ends."""
        while ts.size:
            if self._reset_pending:
                self._restart(float(ts[0]))
            j = self._flat_end(x)
            m = ts.size if j is None else j
            if m:
                out = self.pre.process(x[:, :m], ts[:m])
                self._x.append(out.data)
                self._t.append(out.timestamps)
            if j is None:
                return
            self._reset_pending = True
            x, ts = x[:, j:], ts[j:]

    def _flat_end(self, x: np.ndarray) -> int | None:
        """Index of the first sample of ``x`` that ends a flat run on some channel, or None.

        A sample closes a flat run when the ``flat_run_s`` of samples up to it (since the
        last restart) stay within ``flat_ptp_v``; the run ends at the first sample after
        that does not.  Updates the run state when there is no such sample.
        """
        buf = np.concatenate([self._tail, x], axis=1)
        h = self._tail.shape[1]
        w = self._run
        m = x.shape[1]
        stuck = np.zeros((x.shape[0], m), bool)  # stuck[c, k]: the run ending at new sample k
        first = max(0, w - 1 - h)  # the first new sample with a whole run behind it
        if first < m:
            span = buf[:, h + first - (w - 1):]
            if m - first == 1:  # one sample per read: a direct min/max is far cheaper
                ptp = (span.max(axis=1) - span.min(axis=1))[:, None]
            else:
                ptp = run_ptp(span, w)
            stuck[:, first:] = ptp < self.quality.flat_ptp_v
        prev = np.concatenate([self._stuck[:, None], stuck[:, :-1]], axis=1)
        ends = np.nonzero((prev & ~stuck).any(axis=0))[0]
        if ends.size:
            return int(ends[0])
        self._tail = buf[:, max(0, buf.shape[1] - (w - 1)):].copy()
        self._stuck = stuck[:, -1].copy()
        return None

    def _forget(self) -> None:
        """Drop all history; the next sample restarts the filters."""
        for ring in (self._x, self._t, self._raw, self._raw_t):
            ring.clear()
        self._gaps, self._settle, self._seg_starts = [], [], []
        self._rate_ts = np.zeros(0)
        self._tail = self._tail[:, :0]
        self._stuck = np.zeros_like(self._stuck)
        self._latest = -np.inf
        self._reset_pending = True

    def _prune(self) -> None:
        """Forget gaps and settling spans that ended before the kept history."""
        t = self._t.view()
        horizon = self._latest - self._keep / self.rate
        if t.size:
            horizon = max(horizon, float(t[0]))
        self._gaps = [b for b in self._gaps if b[1] >= horizon]
        self._settle = [b for b in self._settle if b[1] >= horizon]
        raw_t = self._raw_t.view()
        if raw_t.size:
            self._seg_starts = [s for s in self._seg_starts if s >= raw_t[0]]

    def _restart(self, t0: float) -> None:
        """Restart the filters at the sample at ``t0`` and refuse windows while they settle."""
        self.pre.reset()
        self._reset_pending = False
        self._tail = self._tail[:, :0]
        self._stuck = np.zeros_like(self._stuck)
        settle = self.quality.settle_s
        if settle > 0:
            self._settle.append((t0, t0 + settle, f"filters settling for {settle:g} s after a "
                                 f"restart at {t0:.3f} s"))

    def _check_rate(self, ts: np.ndarray, rep: QualityReport) -> QualityReport:
        """The measured rate over the last ``rate_span_s`` or more of the stream."""
        self._rate_ts = np.concatenate([self._rate_ts, ts])
        if not self._rate_ts.size:
            return rep
        keep = self._rate_ts >= self._rate_ts[-1] - 2 * self.quality.rate_span_s
        self._rate_ts = self._rate_ts[keep]
        t = self._rate_ts
        if t.size < 2 or t[-1] - t[0] < self.quality.rate_span_s:
            return rep
        measured = (t.size - 1) / (t[-1] - t[0])
        if abs(measured - self.info.rate) <= self.quality.rate_tolerance * self.info.rate:
            return rep
        why = (f"measured rate {measured:.1f} Hz over the last {t[-1] - t[0]:.1f} s differs "
               f"from nominal {self.info.rate} Hz")
        return QualityReport(False, (*rep.problems, why), rep.bad_channels)

    @property
    def latest(self) -> float:
        """Timestamp of the newest sample received (-inf when none).

        Refused samples count: they were there, and a window over them says why it is
        refused rather than waiting for samples that will never be filtered.
        """
        return self._latest

    def judge(self, t0: float, t1: float) -> str | None:
        """Why the stream from ``t0`` to ``t1`` (seconds) cannot be decoded, or None.

        In this order: a gap inside it; its raw samples failing :func:`check_window`
        (the rate measured over the gap-free stream up to ``t1``, ``rate_span_s`` of it
        where there is that much); filters settling in it.  A function of the samples
        only, not of how they were chunked.
        """
        for after, before, why in self._gaps:
            if after < t1 and before > t0:  # samples are missing strictly inside
                return why
        raw_t = self._raw_t.view()
        tol = 0.5 / self.info.rate
        # up to t1 and not beyond: a sample after the window may not be there yet when
        # the window is asked for, and must not change its verdict when it is
        i0 = int(np.searchsorted(raw_t, t0 - tol))
        i1 = int(np.searchsorted(raw_t, t1, side="right"))
        if i1 - i0 < 2:
            return f"{max(i1 - i0, 0)} raw sample(s) between {t0:.3f} s and {t1:.3f} s"
        seg = max([s for s in self._seg_starts if s <= raw_t[i1 - 1]], default=-np.inf)
        since = max(seg, float(raw_t[i1 - 1]) - max(self.quality.rate_span_s, t1 - t0))
        r0 = min(i0, int(np.searchsorted(raw_t, since - tol)))
        rep = check_window(self._raw.view()[:, i0:i1], raw_t[i0:i1], self.info.ch_names,
                           self.info.rate, self.quality, rate_timestamps=raw_t[r0:i1])
        if not rep.ok:
            return str(rep)
        for b0, b1, why in self._settle:
            if b0 <= t1 and b1 >= t0:
                return why
        return None

    def window(self, t_start: float, duration_s: float) -> np.ndarray | BadWindow:
        """Filtered samples from ``t_start`` for ``duration_s`` seconds, if they may be decoded.

        The raw samples of the span are judged (:meth:`judge`) before anything is
        returned, so a window that fails a check is refused however its samples came.

        Returns
        -------
        (n_channels, round(duration_s * rate)) float32, or BadWindow
        """
        n = int(round(duration_s * self.rate))
        t_end = t_start + (n - 1) / self.rate
        t = self._t.view()
        i0 = int(np.searchsorted(t, t_start - 0.5 / self.rate))
        if n >= 1 and i0 + n <= t.size:
            t0, t1 = float(t[i0]), float(t[i0 + n - 1])
            why = self.judge(min(t_start, t0), max(t_end, t1))
            if why is not None:
                return BadWindow(why)
            if t_start < t[0] - 0.5 / self.rate:
                return BadWindow("window starts before the kept history")
            return self._x.view()[:, i0:i0 + n].copy()
        # Refused stretches hold no filtered samples: say why rather than wait for them.
        if t_end <= self._latest:
            why = self.judge(t_start, t_end)
            if why is not None:
                return BadWindow(why)
        if t.size and t_start < t[0]:
            return BadWindow("window starts before the kept history")
        return BadWindow("not enough samples yet", pending=True)
