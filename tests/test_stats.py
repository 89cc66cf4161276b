"""The one percentile helper: numpy's linear interpolation, keys ``pNN``."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from telegrasp.shared.stats import percentile, percentiles


def test_linear_interpolation_between_neighbours() -> None:
    values = [1.0, 2.0, 3.0, 4.0]
    assert percentile(values, 50) == 2.5  # the mean of the middle two
    assert percentile(values, 0) == 1.0 and percentile(values, 100) == 4.0
    assert percentile(values, 90) == pytest.approx(3.7)


def test_the_same_figures_as_numpy_for_any_container() -> None:
    rng = np.random.default_rng(0)
    arr = rng.exponential(3.0, 1001)
    want = {f"p{q}": float(np.percentile(arr, q)) for q in (50, 95, 99)}
    for values in (arr, list(arr), deque(arr), tuple(arr)):
        assert percentiles(values, (50, 95, 99)) == want


def test_keys_default_and_rounding() -> None:
    assert percentiles([0.12345, 0.2]) == pytest.approx({"p50": 0.161725, "p95": 0.1961725})
    assert percentiles([0.12345, 0.2], (50,), digits=3) == {"p50": 0.162}
    assert percentiles([5.0], (50, 99.9)) == {"p50": 5.0, "p99.9": 5.0}


def test_no_values_is_an_error() -> None:
    with pytest.raises(ValueError, match="no values"):
        percentiles([])
    with pytest.raises(ValueError, match="no values"):
        percentile(deque(), 50)
