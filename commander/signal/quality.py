"""Signal-quality checks: a window that fails them yields "signal bad", never a decision."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from commander.signal.config import QualityConfig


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
                            f"({', '.join(expected_channels)})")
        elif tuple(ch_names) != tuple(expected_channels):
            problems.append(f"channel names differ: source {list(ch_names)}, expected "
                            f"{list(expected_channels)}")
    if expected_rate is not None and abs(rate - expected_rate) > 1e-6 * expected_rate:
        problems.append(f"wrong rate: source is {rate} Hz, expected {expected_rate} Hz")
    return QualityReport(not problems, tuple(problems))


def check_window(data: np.ndarray, timestamps: np.ndarray, ch_names: tuple[str, ...],
                 rate: float, config: QualityConfig) -> QualityReport:
    """Check raw samples of one window.

    Parameters
    ----------
    data : (n_channels, n_samples) raw volts
    timestamps : (n_samples,) seconds
    ch_names : labels of the rows
    rate : nominal rate, Hz
    config : thresholds
    """
    problems: list[str] = []
    bad: set[str] = set()
    if data.ndim != 2 or data.shape[0] != len(ch_names):
        return QualityReport(False, (f"window has shape {data.shape}, expected "
                                     f"({len(ch_names)}, n)",))
    names = np.asarray(ch_names)

    def flag(mask: np.ndarray, what: str) -> None:
        if mask.any():
            labels = [str(c) for c in names[mask]]
            bad.update(labels)
            problems.append(f"{what}: {', '.join(labels)}")

    finite = np.isfinite(data)
    flag(~finite.all(axis=1), "NaN or infinite samples on")
    clean = np.where(finite, data, 0.0)
    if data.shape[1] >= 2:
        ptp = clean.max(axis=1) - clean.min(axis=1)
        flag(finite.all(axis=1) & (ptp < config.flat_ptp_v), "flat channels")
        flag(np.abs(clean).max(axis=1) >= config.saturation_v, "saturated channels")
        hi = clean.max(axis=1, keepdims=True)
        lo = clean.min(axis=1, keepdims=True)
        # clipping = many samples at exactly the extreme value; at least 4 of them, so two
        # equal float32 samples in a short chunk are not taken for it
        stuck = np.maximum((clean == hi).sum(axis=1), (clean == lo).sum(axis=1))
        need = max(4.0, config.clip_fraction * data.shape[1])
        flag((stuck >= need) & (ptp >= config.flat_ptp_v), "clipped channels")
        span = timestamps[-1] - timestamps[0] if timestamps.size >= 2 else 0.0
        if span >= config.rate_span_s:
            measured = (timestamps.size - 1) / (timestamps[-1] - timestamps[0])
            if abs(measured - rate) > config.rate_tolerance * rate:
                problems.append(f"measured rate {measured:.1f} Hz differs from nominal {rate} Hz")
    return QualityReport(not problems, tuple(problems), tuple(sorted(bad)))
