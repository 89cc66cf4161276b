"""Signal-quality checks: a window that fails them yields "signal bad", never a decision.

The checks judge the raw samples of the window a decision would use (see
:meth:`telegrasp.commander.signal.online.SignalBuffer.window`), never a chunk as it arrived:
a source that hands over one sample per read gets the same verdicts as one that
hands over a second at a time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from telegrasp.commander.signal.config import QualityConfig


@dataclass(frozen=True)
class QualityReport:
    """Result of :func:`check_window`.

    Attributes
    ----------
    ok : True when the window may be decoded
    problems : human-readable reasons, each naming the channels concerned
    bad_channels : labels of the channels found bad
    """

    ok: bool
    problems: tuple[str, ...] = ()
    bad_channels: tuple[str, ...] = ()

    def __str__(self) -> str:
        return "signal ok" if self.ok else "signal bad: " + "; ".join(self.problems)


def check_stream(ch_names: tuple[str, ...], rate: float, expected_channels: tuple[str, ...] | None,
                 expected_rate: float | None) -> QualityReport:
    """Montage and nominal rate against what the decoder was calibrated for."""
    problems = []
    if expected_channels is not None:
        if len(ch_names) != len(expected_channels):
            problems.append(f"wrong channel count: source has {len(ch_names)} "
                            f"({', '.join(ch_names)}), expected {len(expected_channels)} "
                            f"({', '.join(expected_channels)}; eeg.expected_channels)")
        elif tuple(ch_names) != tuple(expected_channels):
            problems.append(f"channel names differ: source {list(ch_names)}, expected "
                            f"{list(expected_channels)} (eeg.expected_channels)")
    if expected_rate is not None and abs(rate - expected_rate) > 1e-6 * expected_rate:
        problems.append(f"wrong rate: source is {rate} Hz, expected {expected_rate} Hz "
                        "(eeg.expected_rate_hz)")
    return QualityReport(not problems, tuple(problems))


def run_ptp(x: np.ndarray, run: int) -> np.ndarray:
    """Peak-to-peak of every run of ``run`` consecutive samples, per channel.

    Parameters
    ----------
    x : (n_channels, n_samples) finite values
    run : samples per run, >= 1

    Returns
    -------
    (n_channels, max(n_samples - run + 1, 0)); column ``i`` is the run ``x[:, i:i + run]``
    """
    n = x.shape[1]
    if n < run:
        return np.zeros((x.shape[0], 0), x.dtype)
    lo = run // 2  # the filters centre their window; keep the runs that lie wholly inside
    hi = ndimage.maximum_filter1d(x, run, axis=1, mode="nearest")
    lw = ndimage.minimum_filter1d(x, run, axis=1, mode="nearest")
    return (hi - lw)[:, lo:lo + n - run + 1]


def flat_run_samples(config: QualityConfig, rate: float) -> int:
    """Samples in ``config.flat_run_s`` at ``rate`` Hz (at least 2)."""
    return max(2, int(round(config.flat_run_s * rate)))


def check_window(data: np.ndarray, timestamps: np.ndarray, ch_names: tuple[str, ...],
                 rate: float, config: QualityConfig,
                 rate_timestamps: np.ndarray | None = None) -> QualityReport:
    """Check the raw samples of one decoding window.

    A pure function of the samples: the same window gives the same verdict however
    they arrived.  Fewer than two samples cannot be judged and are refused.

    Parameters
    ----------
    data : (n_channels, n_samples) raw volts
    timestamps : (n_samples,) seconds
    ch_names : labels of the rows
    rate : nominal rate, Hz
    config : thresholds
    rate_timestamps : (m,) seconds, optional
        Raw timestamps to measure the rate over (the gap-free stream up to the window's
        end, at least ``rate_span_s`` of it where there is that much); default the
        window's own.
    """
    problems: list[str] = []
    bad: set[str] = set()
    if data.ndim != 2 or data.shape[0] != len(ch_names) or timestamps.shape != data.shape[1:]:
        return QualityReport(False, (f"window has shape {data.shape} with "
                                     f"{timestamps.size} timestamps, expected "
                                     f"({len(ch_names)}, n) and n",))
    n = data.shape[1]
    if n < 2:
        return QualityReport(False, (f"{n} sample(s) cannot be judged",))
    names = np.asarray(ch_names)

    def flag(mask: np.ndarray, what: str) -> None:
        if mask.any():
            labels = [str(c) for c in names[mask]]
            bad.update(labels)
            problems.append(f"{what}: {', '.join(labels)}")

    finite = np.isfinite(data)
    all_finite = finite.all(axis=1)
    flag(~all_finite, "NaN or infinite samples on")
    clean = np.where(finite, data, 0.0)
    hi = clean.max(axis=1)
    lo = clean.min(axis=1)
    ptp = hi - lo
    flat = all_finite & (ptp < config.flat_ptp_v)
    flag(flat, "flat channels")
    # a stretch of the window with no signal (a dropout to a constant, a lead off and
    # back) is as dead as a flat window, even if the rest of the window moves
    run = flat_run_samples(config, rate)
    runs = run_ptp(clean, run)
    stuck = all_finite & ~flat & (runs < config.flat_ptp_v).any(axis=1)
    flag(stuck, f"channels flat for {config.flat_run_s:g} s or more")
    flag(np.maximum(np.abs(hi), np.abs(lo)) >= config.saturation_v, "saturated channels")
    # clipping = many samples at exactly the extreme value; at least 4 of them, so two
    # equal float32 samples in a short window are not taken for it
    at_rail = np.maximum((clean == hi[:, None]).sum(axis=1), (clean == lo[:, None]).sum(axis=1))
    need = max(4.0, config.clip_fraction * n)
    flag((at_rail >= need) & ~flat, "clipped channels")
    rt = timestamps if rate_timestamps is None else np.asarray(rate_timestamps, np.float64)
    span = float(rt[-1] - rt[0]) if rt.size >= 2 else 0.0
    if span > 0:
        measured = (rt.size - 1) / span
        if abs(measured - rate) > config.rate_tolerance * rate:
            problems.append(f"measured rate {measured:.1f} Hz over {span:.1f} s differs from "
                            f"nominal {rate} Hz")
    return QualityReport(not problems, tuple(problems), tuple(sorted(bad)))
