"""Percentiles for the benchmarks and the live statistics, one convention everywhere;
the 95 % intervals the task benchmarks report.

Every figure is numpy's default percentile (``method="linear"``): the value at
rank ``q / 100 * (n - 1)`` of the sorted samples, interpolated linearly between
the two neighbouring samples.  So the median of an even count is the mean of
the middle two, and ``p100`` is the maximum.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np


def _samples(values: Iterable[float]) -> np.ndarray:
    if isinstance(values, np.ndarray):
        arr = values.astype(float).ravel()
    else:
        arr = np.fromiter(values, float)
    if arr.size == 0:
        raise ValueError("no values: a percentile needs at least one sample")
    return arr


def percentile(values: Iterable[float], q: float) -> float:
    """The ``q``-th percentile (0..100) of ``values``, linear interpolation.

    Raises
    ------
    ValueError
        When ``values`` is empty.
    """
    return float(np.percentile(_samples(values), q))


def percentiles(values: Iterable[float], qs: Sequence[float] = (50, 95),
                digits: int | None = None) -> dict[str, float]:
    """``{"p50": ..., "p95": ...}`` for the percentiles ``qs`` (0..100) of ``values``.

    Linear interpolation (numpy's default, see the module docstring); the keys
    are ``f"p{q}"``.  ``digits``: round each value to this many decimals (None:
    as computed).

    Raises
    ------
    ValueError
        When ``values`` is empty (callers that may have none test first).
    """
    arr = _samples(values)
    out = {}
    for q in qs:
        v = float(np.percentile(arr, q))
        out[f"p{q}"] = v if digits is None else round(v, digits)
    return out


def wilson_bounds(successes: np.ndarray | int, n: np.ndarray | int,
                  z: float = 1.959964) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval ``(low, high)`` of success rates ``successes / n`` (``n > 0``),
    elementwise; ``z`` sets the coverage (1.96: 95 % two-sided; 1.0: 84 % one-sided)."""
    k = np.asarray(successes, float)
    m = np.asarray(n, float)
    p = k / m
    den = 1 + z * z / m
    mid = (p + z * z / (2 * m)) / den
    half = z * np.sqrt(p * (1 - p) / m + z * z / (4 * m * m)) / den
    return np.maximum(0.0, mid - half), np.minimum(1.0, mid + half)


def wilson(successes: int, n: int, z: float = 1.959964) -> tuple[float, float] | None:
    """The 95 % Wilson score interval of a success rate."""
    if n == 0:
        return None
    lo, hi = wilson_bounds(successes, n, z)
    return round(float(lo), 3), round(float(hi), 3)


def mean_ci(values: list[float]) -> tuple[float, float] | None:
    """The 95 % Student-t interval of a mean (None under two values)."""
    from scipy import stats

    if len(values) < 2:
        return None
    m, sd = float(np.mean(values)), float(np.std(values, ddof=1))
    half = float(stats.t.ppf(0.975, len(values) - 1)) * sd / math.sqrt(len(values))
    return round(m - half, 2), round(m + half, 2)
