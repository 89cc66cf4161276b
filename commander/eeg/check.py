"""The signal check before a session (``telegrasp eeg-check``).

A few seconds of an open source are collected (:func:`collect`), then judged by pure
functions of what came (:func:`summarise`), so the numbers can be tested without a
device.  Per channel:

- ``rms_uv``: the root mean square of the signal with its mean removed, µV (slow drift
  counts, so it is the amplitude the amplifier sees, not the EEG band's alone);
- ``line_noise_uv``: the peak amplitude of the mains component, µV (its RMS is that
  over √2): from a Welch estimate of the power spectral density (Hann window, 2 s
  segments, half overlapping), the power within ``line_hz`` ± 1 Hz less the
  background there (the median density 2 to 5 Hz either side, times the band), as
  ``sqrt(2 * power)``;
- ``flat``: the channel stays within ``quality.flat_ptp_v`` for ``quality.flat_run_s`` or
  longer somewhere (as the session's quality check, which refuses such windows);
- ``saturated``: a sample at or beyond ``quality.saturation_v``, a sample that is not
  finite, or clipping (``quality.clip_fraction`` of the samples at the extreme value).

Of the stream: the measured rate (``rate_hz``: samples per second of this machine's
clock as they arrived, the slope of the count of samples received against the time
each chunk was received, so a sender that stamps nominal times cannot hide a wrong
rate); the unit the source delivered (``unit_in``); the clock offset
(``clock_offset_s``: the median over chunks of ``time.perf_counter()`` at receipt less the
timestamp of the chunk's newest sample; the timestamps are on that clock, so this is
the delivery latency, a few ms, and seconds or more would mean another clock); the gaps
found by :class:`~telegrasp.commander.eeg.base.GapDetector` (their count and the samples
missing in them).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import signal as sps
from telegrasp.commander.eeg.base import Chunk, EEGSource, GapDetector, SourceInfo
from telegrasp.commander.signal.config import QualityConfig
from telegrasp.commander.signal.quality import flat_run_samples, run_ptp

#: Half-width of the mains band, Hz.
LINE_BAND_HZ = 1.0
#: The background is measured this far from the mains frequency, Hz (inner, outer).
FLOOR_HZ = (2.0, 5.0)
#: Welch segment length, seconds.
SEGMENT_S = 2.0


@dataclass(frozen=True)
class Capture:
    """What a source delivered during a check.

    Attributes
    ----------
    info : the source's description
    data : (n_channels, n) float64 volts, the chunks one after another
    timestamps : (n,) seconds
    receipts : (k,) ``time.perf_counter()`` when each chunk was received
    counts : (k,) samples in each chunk
    newest : (k,) timestamp of each chunk's newest sample
    extra : source-specific values for the report (``lsl_time_correction_s``)
    """

    info: SourceInfo
    data: np.ndarray
    timestamps: np.ndarray
    receipts: np.ndarray
    counts: np.ndarray
    newest: np.ndarray
    extra: dict[str, float] = field(default_factory=dict)

    @classmethod
    def from_chunks(cls, info: SourceInfo, chunks: list[Chunk], receipts: list[float],
                    extra: dict[str, float] | None = None) -> Capture:
        """Join chunks (each received at the matching ``receipts`` time)."""
        kept = [(c, r) for c, r in zip(chunks, receipts, strict=True) if c.n_samples]
        if kept:
            data = np.concatenate([c.data for c, _ in kept], axis=1).astype(np.float64)
            ts = np.concatenate([c.timestamps for c, _ in kept])
        else:
            data, ts = np.zeros((info.n_channels, 0)), np.zeros(0)
        return cls(info, data, ts, np.array([r for _, r in kept], np.float64),
                   np.array([c.n_samples for c, _ in kept], np.int64),
                   np.array([c.timestamps[-1] for c, _ in kept], np.float64), dict(extra or {}))

    @property
    def n_samples(self) -> int:
        return int(self.data.shape[1])


def collect(source: EEGSource, seconds: float,
            clock: Callable[[], float] = time.perf_counter) -> Capture:
    """Read an open ``source`` for ``seconds`` (or until it ends).

    ``clock`` must be the clock the source stamps on (``time.perf_counter``).
    """
    chunks: list[Chunk] = []
    receipts: list[float] = []
    end = clock() + seconds
    while (left := end - clock()) > 0:
        chunk = source.read(timeout=min(0.5, max(left, 0.01)))
        received = clock()
        if chunk is None:
            if getattr(source, "exhausted", False):
                break
            continue
        chunks.append(chunk)
        receipts.append(received)
    extra: dict[str, float] = {}
    correction = getattr(source, "time_correction", None)
    if callable(correction):
        try:
            extra["lsl_time_correction_s"] = float(correction(timeout=1.0))
        except (RuntimeError, TimeoutError):
            pass
    return Capture.from_chunks(source.info, chunks, receipts, extra)


# -- the measures, pure ------------------------------------------------------------------


def rms_uv(data: np.ndarray) -> np.ndarray:
    """Per-channel RMS of ``data (C, n)`` volts with its mean removed, µV (NaN ignored)."""
    x = np.asarray(data, np.float64)
    if x.shape[1] == 0:
        return np.full(x.shape[0], np.nan)
    return np.sqrt(np.nanmean((x - np.nanmean(x, axis=1, keepdims=True)) ** 2, axis=1)) * 1e6


def spectra(data: np.ndarray, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Welch power spectral density (Hann, ``SEGMENT_S`` segments, half overlapping).

    Returns
    -------
    freqs : (m,) Hz
    psd : (C, m) V²/Hz; non-finite samples are taken as 0
    """
    x = np.nan_to_num(np.asarray(data, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    nseg = max(2, min(x.shape[1], int(round(SEGMENT_S * rate))))
    return sps.welch(x, fs=rate, window="hann", nperseg=nseg, noverlap=nseg // 2,
                     detrend="constant", scaling="density", axis=1)


def line_noise_uv(freqs: np.ndarray, psd: np.ndarray, line_hz: float) -> np.ndarray:
    """Peak amplitude of the ``line_hz`` component per channel, µV (see module docs).

    Parameters
    ----------
    freqs, psd : from :func:`spectra`
    line_hz : mains frequency, Hz (below Nyquist)
    """
    if freqs.size < 2:
        return np.full(psd.shape[0], np.nan)
    df = float(freqs[1] - freqs[0])
    band = np.abs(freqs - line_hz) <= LINE_BAND_HZ + 1e-9
    dist = np.abs(freqs - line_hz)
    near = (dist >= FLOOR_HZ[0]) & (dist <= FLOOR_HZ[1])
    power = psd[:, band].sum(axis=1) * df
    if near.any():
        power = power - np.median(psd[:, near], axis=1) * band.sum() * df
    return np.sqrt(2.0 * np.clip(power, 0.0, None)) * 1e6


def flat_channels(data: np.ndarray, rate: float, quality: QualityConfig) -> np.ndarray:
    """Channels within ``flat_ptp_v`` for ``flat_run_s`` or more somewhere, (C,) bool."""
    x = np.nan_to_num(np.asarray(data, np.float64))
    run = flat_run_samples(quality, rate)
    if x.shape[1] == 0:
        return np.ones(x.shape[0], bool)
    if x.shape[1] < run:
        return np.asarray(np.ptp(x, axis=1) < quality.flat_ptp_v)
    return np.asarray((run_ptp(x, run) < quality.flat_ptp_v).any(axis=1))


def saturated_channels(data: np.ndarray, quality: QualityConfig) -> np.ndarray:
    """Channels saturated, not finite or clipped somewhere (see module docs), (C,) bool."""
    x = np.asarray(data, np.float64)
    if x.shape[1] == 0:
        return np.zeros(x.shape[0], bool)
    finite = np.isfinite(x)
    clean = np.where(finite, x, 0.0)
    hi, lo = clean.max(axis=1), clean.min(axis=1)
    at_rail = np.maximum((clean == hi[:, None]).sum(axis=1), (clean == lo[:, None]).sum(axis=1))
    clipped = (at_rail >= max(4.0, quality.clip_fraction * x.shape[1])) & \
        (hi - lo >= quality.flat_ptp_v)
    big = np.maximum(np.abs(hi), np.abs(lo)) >= quality.saturation_v
    return ~finite.all(axis=1) | big | clipped


def measured_rate(receipts: np.ndarray, counts: np.ndarray, timestamps: np.ndarray) -> float:
    """Samples per second as they arrived (see module docs), Hz; NaN when unknown.

    With fewer than three chunks or under half a second between the first and the
    last, the rate of the timestamps instead.
    """
    r = np.asarray(receipts, np.float64)
    if r.size >= 3 and r[-1] - r[0] >= 0.5:
        return float(np.polyfit(r, np.cumsum(counts), 1)[0])
    ts = np.asarray(timestamps, np.float64)
    if ts.size >= 2 and ts[-1] > ts[0]:
        return float((ts.size - 1) / (ts[-1] - ts[0]))
    return float("nan")


def clock_offset(receipts: np.ndarray, newest: np.ndarray) -> float:
    """Median over chunks of receipt time less newest-sample time, s (NaN when none)."""
    if not len(receipts):
        return float("nan")
    return float(np.median(np.asarray(receipts) - np.asarray(newest)))


def gap_summary(timestamps: np.ndarray, rate: float) -> dict[str, int]:
    """``{"count": gaps, "missing_samples": their total}`` by :class:`GapDetector`."""
    det = GapDetector(rate)
    det.feed(np.asarray(timestamps, np.float64))
    return {"count": len(det.gaps), "missing_samples": int(sum(g.missing for g in det.gaps))}


def summarise(capture: Capture, line_hz: float = 50.0,
              quality: QualityConfig | None = None, source: str = "") -> dict[str, Any]:
    """The check's result, as written to JSON (see module docs for each value).

    Keys: ``source``, ``stream``, ``seconds`` (span received), ``nominal_rate_hz``,
    ``rate_hz``, ``unit_in``, ``clock_offset_s``, ``gaps``, ``line_hz``, ``channels``
    (``{name, rms_uv, line_noise_uv, flat, saturated}`` each), ``ok`` (no channel flat or
    saturated), and ``lsl_time_correction_s`` for LSL.

    Raises
    ------
    ValueError
        For fewer than two samples, or ``line_hz`` not between 0 and Nyquist.
    """
    q = quality or QualityConfig()
    info = capture.info
    if capture.n_samples < 2:
        raise ValueError(f"{capture.n_samples} sample(s) from {info.name!r}: nothing to check")
    if not 0 < line_hz < info.rate / 2:
        raise ValueError(f"line frequency {line_hz:g} Hz must be above 0 and below Nyquist "
                         f"({info.rate / 2:g} Hz)")
    freqs, psd = spectra(capture.data, info.rate)
    rms = rms_uv(capture.data)
    line = line_noise_uv(freqs, psd, line_hz)
    flat = flat_channels(capture.data, info.rate, q)
    sat = saturated_channels(capture.data, q)
    channels = [{"name": name, "rms_uv": _num(rms[i]), "line_noise_uv": _num(line[i]),
                 "flat": bool(flat[i]), "saturated": bool(sat[i])}
                for i, name in enumerate(info.ch_names)]
    span = float(capture.receipts[-1] - capture.receipts[0]) if capture.receipts.size else 0.0
    out: dict[str, Any] = {
        "source": source or info.name, "stream": info.name, "seconds": round(span, 3),
        "nominal_rate_hz": info.rate,
        "rate_hz": _num(measured_rate(capture.receipts, capture.counts, capture.timestamps)),
        "unit_in": info.unit_in,
        "clock_offset_s": _num(clock_offset(capture.receipts, capture.newest), 6),
        "gaps": gap_summary(capture.timestamps, info.rate), "line_hz": line_hz,
        "channels": channels, "ok": not (flat.any() or sat.any()),
    }
    out.update({k: _num(v, 6) for k, v in capture.extra.items()})
    return out


def _num(v: float, digits: int = 3) -> float | None:
    """Rounded for the report; None (JSON null) when not finite."""
    return round(float(v), digits) if np.isfinite(v) else None


def format_table(result: dict[str, Any]) -> str:
    """The result as lines for a terminal."""
    def show(v: Any, fmt: str) -> str:
        return "n/a" if v is None else format(v, fmt)

    g = result["gaps"]
    head = [
        f"{result['source']}: stream {result['stream']!r}, {result['seconds']:.1f} s received",
        f"rate {show(result['rate_hz'], '.2f')} Hz (nominal {result['nominal_rate_hz']:g}), "
        f"input unit {result['unit_in']}, clock offset "
        f"{show(result['clock_offset_s'], '.4f')} s"
        + (f", LSL time correction {show(result['lsl_time_correction_s'], '.4f')} s"
           if "lsl_time_correction_s" in result else ""),
        f"gaps: {g['count']} ({g['missing_samples']} samples missing)",
    ]
    width = max([7] + [len(c["name"]) for c in result["channels"]])
    rows = [f"{'channel':<{width}}  {'RMS uV':>9}  {'line uV':>9}  status",
            f"{'':<{width}}  {'':>9}  {'@' + format(result['line_hz'], 'g') + ' Hz':>9}"]
    for c in result["channels"]:
        status = ", ".join(w for w, bad in (("FLAT", c["flat"]), ("SATURATED", c["saturated"]))
                           if bad) or "ok"
        rows.append(f"{c['name']:<{width}}  {show(c['rms_uv'], '9.2f')}  "
                    f"{show(c['line_noise_uv'], '9.2f')}  {status}")
    verdict = "signal ok" if result["ok"] else "signal bad: flat or saturated channels"
    return "\n".join([*head, "", *rows, "", verdict])


def _nice(x: float) -> float:
    """The 1-2-5 step at or below ``x``."""
    if not np.isfinite(x) or x <= 0:
        return 1.0
    e = 10.0 ** np.floor(np.log10(x))
    return float(max(s for s in (1.0, 2.0, 5.0) if s * e <= x) * e)


def plot(capture: Capture, result: dict[str, Any], path: Path, trace_s: float = 5.0) -> Path:
    """PNG of the last ``trace_s`` of traces (stacked, µV scale bar) and the spectra.

    The spectra are log power from 1 to 100 Hz (or Nyquist), the mains frequency marked.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    info = capture.info
    n = min(capture.n_samples, int(round(trace_s * info.rate)))
    x = capture.data[:, capture.n_samples - n:] * 1e6
    x = x - np.nanmean(x, axis=1, keepdims=True)
    t = capture.timestamps[capture.n_samples - n:]
    t = t - t[-1]
    names = [c["name"] for c in result["channels"]]
    bad = np.array([c["flat"] or c["saturated"] for c in result["channels"]], bool)
    # the spacing from the good channels, so one saturated channel does not squash them
    spread = np.nanpercentile(np.abs(x), 99, axis=1) if n else np.zeros(len(x))
    pool = spread[~bad & np.isfinite(spread)]
    pool = pool if pool.size else spread[np.isfinite(spread)]
    step = float(pool.max()) * 2.2 if pool.size else 0.0
    step = step if step > 0 else 1.0
    fig, (ax_t, ax_f) = plt.subplots(1, 2, figsize=(13, max(4.0, 0.45 * info.n_channels + 2)),
                                     gridspec_kw={"width_ratios": [3, 2]})
    for i in range(len(names)):
        trace = np.clip(x[i], -0.6 * step, 0.6 * step)  # a bad channel stays in its lane
        ax_t.plot(t, trace - i * step, lw=0.6, color="tab:red" if bad[i] else "k")
    ax_t.set_yticks([-i * step for i in range(len(names))], names)
    ax_t.set_ylim(-(len(names) - 0.3) * step, 0.7 * step)
    ax_t.set_xlabel("time before the last sample, s")
    ax_t.set_title(f"{info.name}: last {n / info.rate:.1f} s (mean removed)")
    # the scale bar in a margin right of the traces, beside the first channel
    bar = _nice(step / 2)
    width = float(t[-1] - t[0]) if n > 1 else 1.0
    x0 = float(t[-1]) + 0.03 * width
    ax_t.plot([x0, x0], [-bar / 2, bar / 2], color="tab:blue", lw=3)
    ax_t.text(x0, 0.0, f" {bar:g} µV", color="tab:blue", va="center")
    ax_t.set_xlim(float(t[0]) if n else -1.0, float(t[-1]) + 0.14 * width)
    freqs, psd = spectra(capture.data, info.rate)
    keep = (freqs >= 1.0) & (freqs <= min(100.0, info.rate / 2))
    p_uv = psd[:, keep] * 1e12
    for i, name in enumerate(names):
        if np.any(p_uv[i] > 0):  # a flat channel has no spectrum to draw
            ax_f.semilogy(freqs[keep], p_uv[i], lw=0.8, label=name)
    shown = p_uv[p_uv > 0]
    if shown.size:
        ax_f.set_ylim(float(np.percentile(shown, 0.5)) / 2, float(shown.max()) * 3)
    line_hz = float(result["line_hz"])
    ax_f.axvline(line_hz, color="tab:red", ls="--", lw=1)
    ax_f.text(line_hz, 1.0, f" mains {line_hz:g} Hz", color="tab:red", va="top",
              transform=ax_f.get_xaxis_transform())
    ax_f.set_xlabel("frequency, Hz")
    ax_f.set_ylabel("power, µV²/Hz")
    ax_f.set_title("spectra (Welch, 2 s Hann)")
    ax_f.set_xlim(1.0, min(100.0, info.rate / 2))
    if ax_f.get_lines()[:-1]:  # the mains line has no label
        ax_f.legend(fontsize=7, ncol=2, loc="upper right")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
