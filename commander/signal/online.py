"""The live signal path between a source and a decoder.

:class:`SignalBuffer` takes raw chunks, checks them, filters them causally and
keeps the filtered samples with their timestamps.  :meth:`SignalBuffer.window`
returns a window for the decoder, or a :class:`BadWindow` saying why there is
none: a gap in the samples, a bad-quality stretch, or samples not there yet.
It is pure (no threads, no clock): the caller feeds chunks and asks for windows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from commander.eeg.base import Chunk, GapDetector, Marker, SourceInfo
from commander.signal.config import FilterConfig, QualityConfig
from commander.signal.filters import Preprocessor
from commander.signal.quality import QualityReport, check_stream, check_window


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


class SignalBuffer:
    """Quality check + causal filtering + a ring buffer of filtered samples.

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
            raise StreamMismatch(str(report))
        self.info = info
        self.quality = quality
        self.pre = Preprocessor(filters, info.rate)
        self.rate = self.pre.rate_out
        self.gaps = GapDetector(info.rate)
        self._keep = int(keep_s * self.rate)
        self._x = np.zeros((info.n_channels, 0), np.float32)
        self._t = np.zeros(0)
        self._bad: list[tuple[float, float, str]] = []  # spans (t0, t1, reason) to refuse
        self.markers: list[Marker] = []
        self.last_report = QualityReport(True)
        self._rate_ts = np.zeros(0)  # raw timestamps since the last gap, for the rate check
        # The filters restart at the first good sample after a bad chunk: bad samples are never
        # filtered (a NaN or a zero against a volt-scale electrode offset rings for seconds).
        self._reset_pending = False
        self._latest = -np.inf  # newest sample received, refused ones included

    def feed(self, chunk: Chunk) -> QualityReport:
        """Add one raw chunk; returns its quality report."""
        if chunk.data.shape[0] != self.info.n_channels:
            rep = QualityReport(False, (f"chunk has {chunk.data.shape[0]} channels, stream "
                                        f"has {self.info.n_channels}",))
            self.last_report = rep
            return rep
        self.markers.extend(chunk.markers)
        ts = chunk.timestamps
        if not chunk.n_samples:
            return QualityReport(True)
        # Split the chunk at every gap: the filters restart at the first sample after it, and
        # the rate is measured from there (timestamps from before the gap would skew it).
        cuts = []
        for i, gap in self.gaps.feed(ts):
            self._bad.append((gap.after, gap.before, f"gap of {gap.missing} samples between "
                              f"{gap.after:.3f} s and {gap.before:.3f} s"))
            cuts.append(i)
        bounds = [0, *cuts, chunk.n_samples]
        pieces = [(a, b, k > 0 or (cuts and cuts[0] == 0))
                  for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True))]
        problems: list[str] = []
        bad_channels: set[str] = set()
        for a, b, after_gap in pieces:
            if after_gap:
                self._rate_ts = np.zeros(0)
            if b == a:
                continue
            piece = check_window(chunk.data[:, a:b], ts[a:b], self.info.ch_names,
                                 self.info.rate, self.quality)
            piece = self._check_rate(ts[a:b], piece)
            problems += [p for p in piece.problems if p not in problems]
            bad_channels.update(piece.bad_channels)
        rep = QualityReport(not problems, tuple(problems), tuple(sorted(bad_channels)))
        self.last_report = rep
        self._latest = max(self._latest, float(ts[-1]))
        if not rep.ok:
            self._bad.append((float(ts[0]), float(ts[-1]), str(rep)))
            self._reset_pending = True
            self._prune()
            return rep
        for a, b, after_gap in pieces:
            self._reset_pending |= bool(after_gap)
            if b == a:
                continue
            if self._reset_pending:
                self._restart(float(ts[a]))
            out = self.pre.process(chunk.data[:, a:b], ts[a:b])
            self._x = np.concatenate([self._x, out.data], axis=1)[:, -self._keep:]
            self._t = np.concatenate([self._t, out.timestamps])[-self._keep:]
        self._prune()
        return rep

    def _prune(self) -> None:
        """Forget refused spans that ended before the kept history."""
        horizon = self._latest - self._keep / self.rate
        if self._t.size:
            horizon = max(horizon, float(self._t[0]))
        self._bad = [b for b in self._bad if b[1] >= horizon]

    def _restart(self, t0: float) -> None:
        """Restart the filters at the sample at ``t0`` and refuse windows while they settle."""
        self.pre.reset()
        self._reset_pending = False
        settle = self.quality.settle_s
        if settle > 0:
            self._bad.append((t0, t0 + settle, f"filters settling for {settle:g} s after a "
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

    def window(self, t_start: float, duration_s: float) -> np.ndarray | BadWindow:
        """Filtered samples from ``t_start`` for ``duration_s`` seconds.

        Returns
        -------
        (n_channels, round(duration_s * rate)) float32, or BadWindow
        """
        n = int(round(duration_s * self.rate))
        # Refused stretches hold no filtered samples, so look at the span asked for first.
        t_end = t_start + (n - 1) / self.rate
        if t_end <= self._latest:
            for b0, b1, why in self._bad:
                if b0 <= t_end and b1 >= t_start:
                    return BadWindow(why)
        i0 = int(np.searchsorted(self._t, t_start - 0.5 / self.rate))
        if i0 + n > self._t.size:
            if self._t.size and t_start < self._t[0]:
                return BadWindow("window starts before the kept history")
            return BadWindow("not enough samples yet", pending=True)
        t0, t1 = self._t[i0], self._t[i0 + n - 1]
        for b0, b1, why in self._bad:
            if b0 <= t1 and b1 >= t0:
                return BadWindow(why)
        return self._x[:, i0:i0 + n]
