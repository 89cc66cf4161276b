"""Pure motion helpers: the smooth profile and the workspace check."""

from __future__ import annotations

from typing import Sequence

import numpy as np
from numpy.typing import NDArray


def min_jerk(tau: float) -> float:
    """Minimum-jerk progress ``s(tau)`` for ``tau`` in [0, 1] (clipped).

    Zero velocity and acceleration at both ends: ``s = 10 t^3 - 15 t^4 + 6 t^5``.
    """
    t = min(max(tau, 0.0), 1.0)
    return t * t * t * (10.0 + t * (-15.0 + 6.0 * t))


def line_point(
    start: NDArray[np.float64], end: NDArray[np.float64], t: float, duration: float
) -> NDArray[np.float64]:
    """Point of the straight line ``start -> end`` at time ``t`` of ``duration``.

    Parameters
    ----------
    start, end : ndarray, shape (3,)
        Endpoints (any unit).
    t, duration : float
        Time since the start and total duration, s.

    Returns
    -------
    ndarray, shape (3,)
    """
    s = min_jerk(t / duration) if duration > 0 else 1.0
    return start + (end - start) * s


def outside_workspace(
    point_mm: Sequence[float], lo_mm: Sequence[float], hi_mm: Sequence[float]
) -> str | None:
    """``None`` when ``point_mm`` lies in the box, else a sentence saying where not.

    Parameters
    ----------
    point_mm, lo_mm, hi_mm : sequence of 3 float
        Target and box corners, mm.
    """
    for axis, v, lo, hi in zip("xyz", point_mm, lo_mm, hi_mm, strict=False):
        if not lo - 1e-6 <= v <= hi + 1e-6:
            return f"{axis} = {v:.1f} mm is outside {lo:.0f}..{hi:.0f} mm"
    return None
