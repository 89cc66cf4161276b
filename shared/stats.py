"""Percentiles for the benchmarks and the live statistics, one convention everywhere.

Every figure is numpy's default percentile (``method="linear"``): the value at
rank ``q / 100 * (n - 1)`` of the sorted samples, interpolated linearly between
the two neighbouring samples.  So the median of an even count is the mean of
the middle two, and ``p100`` is the maximum.
"""

from __future__ import annotations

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
