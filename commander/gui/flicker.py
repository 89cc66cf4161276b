"""Fit each block's flicker frequency and phase from a frame log alone.

For block k the log gives samples ``y_i`` (measured luminance) at
``tau_i = t_flip_i − t_onset_i``.  The model is the stimulus of DESIGN §4,

    y = c + a · sin(2π f tau + φ),

fitted by least squares: for a fixed ``f`` the model is linear in
``(c, a cos φ, a sin φ)``, so the residual sum of squares RSS(f) is evaluated
on a grid around the nominal frequency (step ``1 / (4 T)`` for a span ``T``
of ``tau``; coarse to fine for long logs) and refined with a bounded scalar
minimiser.  Phase drift is
measured on consecutive segments of the flip clock (1 s by default): each
segment's phase is fitted at the nominal frequency, and the drift is the
spread (max − min, unwrapped) of those phases.  A stimulus whose luminance
comes from a frame counter rather than the flip time drifts by one frame's
phase at every dropped frame, which this catches.

Refresh rate is ``1 / median(Δt_flip)``; a dropped frame is a flip interval of
about two or more periods (``round(Δt / period) − 1`` frames per gap).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar
from telegrasp.commander.blocks import to_block
from telegrasp.commander.gui.framelog import FrameLog

#: Default pass limits (the issue's acceptance criteria).
MAX_FREQ_ERROR_HZ = 0.01
MAX_PHASE_DRIFT_DEG = 10.0


@dataclass(frozen=True)
class SinusoidFit:
    """``y ≈ offset + amplitude · sin(2π freq_hz · tau + phase_rad)``."""

    freq_hz: float
    amplitude: float
    phase_rad: float
    offset: float
    rms: float


def _linear_fit(tau: np.ndarray, y: np.ndarray, f: float) -> tuple[np.ndarray, float]:
    w = 2.0 * np.pi * f * tau
    X = np.column_stack([np.ones_like(tau), np.sin(w), np.cos(w)])
    # Normal equations: a 3 x 3 solve is much cheaper than an SVD of (n, 3).
    beta = np.linalg.solve(X.T @ X, X.T @ y)
    r = y - X @ beta
    return beta, float(r @ r)


def fit_at(tau: np.ndarray, y: np.ndarray, freq_hz: float) -> SinusoidFit:
    """Least-squares sinusoid at a fixed frequency.

    Parameters
    ----------
    tau, y : np.ndarray
        Times (s) and values, shape ``(n,)``.
    freq_hz : float
        The frequency.
    """
    beta, rss = _linear_fit(tau, y, freq_hz)
    c, bs, bc = beta
    return SinusoidFit(freq_hz, float(np.hypot(bs, bc)), float(np.arctan2(bc, bs)), float(c),
                       float(np.sqrt(rss / max(1, len(y)))))


def fit_sinusoid(tau: np.ndarray, y: np.ndarray, nominal_hz: float,
                 search_hz: float = 0.5) -> SinusoidFit:
    """Least-squares frequency, amplitude and phase near ``nominal_hz``.

    Parameters
    ----------
    tau, y : np.ndarray
        Times (s) and values, shape ``(n,)``, n ≥ 4.
    nominal_hz : float
        Centre of the search.
    search_hz : float
        Half-width of the search, Hz.
    """
    if len(y) < 4:
        raise ValueError(f"need at least 4 samples to fit a sinusoid, got {len(y)}")
    t0 = float(tau.min())
    total = float(tau.max()) - t0 or 1.0
    # Coarse to fine: the RSS valley is ~1/T wide for a span T, so a grid fine
    # enough for the whole span would be huge for long logs.  Fit the first
    # 10 s on a grid over the search range, then widen the span 8x at a time,
    # each time searching only a few of the previous valley widths.
    span = min(total, 10.0)
    lo, hi = max(1e-3, nominal_hz - search_hz), nominal_hz + search_hz
    best = nominal_hz
    while True:
        sel = tau <= t0 + span
        ts, ys = tau[sel], y[sel]
        step = 1.0 / (4.0 * span)
        grid = np.arange(lo, hi + step, step)
        rss = np.array([_linear_fit(ts, ys, f)[1] for f in grid])
        k = int(np.argmin(rss))
        best = float(grid[k])
        if span >= total:
            break
        width = 1.0 / span  # the estimate is well inside the valley's first zeros
        span = min(total, span * 8.0)
        lo, hi = max(1e-3, best - width), best + width
    a, b = best - step, best + step
    res = minimize_scalar(lambda f: _linear_fit(tau, y, f)[1], bounds=(a, b), method="bounded",
                          options={"xatol": 1e-7})
    return fit_at(tau, y, float(res.x))


def _wrap_deg(x: float) -> float:
    return float((x + 180.0) % 360.0 - 180.0)


@dataclass(frozen=True)
class BlockFlicker:
    """One block's fitted flicker."""

    block: int
    nominal_hz: float
    fitted_hz: float
    freq_error_hz: float
    amplitude: float
    nominal_phase_deg: float
    phase_deg: float
    phase_error_deg: float
    phase_drift_deg: float
    n_segments: int
    residual_rms: float


@dataclass(frozen=True)
class FlickerReport:
    """What ``telegrasp check-flicker`` reports."""

    n_frames: int
    duration_s: float
    nominal_refresh_hz: float
    refresh_hz: float
    dropped_frames: int
    max_interval_ms: float
    blocks: tuple[BlockFlicker, ...]
    max_freq_error_hz: float
    max_phase_drift_deg: float
    ok: bool

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return asdict(self)


def frame_timing(t_flip: np.ndarray, nominal_hz: float | None = None) -> tuple[float, int, float]:
    """Measured refresh rate, dropped frames and longest interval (ms) from flip times."""
    dt = np.diff(t_flip)
    if len(dt) == 0:
        return float("nan"), 0, float("nan")
    period = float(np.median(dt))
    # Count against the measured period: a log from a display running at a
    # slightly different rate than nominal is still counted correctly.
    missed = np.maximum(np.rint(dt / period) - 1, 0)
    return 1.0 / period, int(missed.sum()), float(dt.max() * 1e3)


def check_flicker(log: FrameLog, segment_s: float = 1.0,
                  max_freq_error_hz: float = MAX_FREQ_ERROR_HZ,
                  max_phase_drift_deg: float = MAX_PHASE_DRIFT_DEG) -> FlickerReport:
    """Fit every block's frequency and phase from ``log``.

    Parameters
    ----------
    log : FrameLog
        The log; its header gives the nominal frequencies.
    segment_s : float
        Length of the segments used to measure phase drift, s.
    max_freq_error_hz, max_phase_drift_deg : float
        Pass limits for ``ok``.

    Raises
    ------
    ValueError
        When the log has fewer than 16 frames.
    """
    n = len(log)
    if n < 16:
        raise ValueError(f"a frame log needs at least 16 frames to fit, it has {n}")
    tau = log.t_flip - log.t_onset
    refresh, dropped, max_dt = frame_timing(log.t_flip, log.meta.refresh_hz)
    seg = np.floor((log.t_flip - log.t_flip[0]) / segment_s).astype(int)
    min_frames = max(4, int(0.5 * segment_s * refresh))
    segments = [np.flatnonzero(seg == s) for s in np.unique(seg)]
    segments = [s for s in segments if len(s) >= min_frames]
    blocks = []
    for k in range(log.meta.n_blocks):
        y = log.luminance[:, k]
        f0 = log.meta.freqs_hz[k]
        phi0 = log.meta.phases_deg[k]
        free = fit_sinusoid(tau, y, f0)
        at_nominal = fit_at(tau, y, f0)
        seg_phase = np.unwrap([fit_at(tau[i], y[i], f0).phase_rad for i in segments])
        drift = float(np.rad2deg(np.ptp(seg_phase))) if len(seg_phase) else float("nan")
        blocks.append(BlockFlicker(
            block=to_block(k),
            nominal_hz=f0,
            fitted_hz=free.freq_hz,
            freq_error_hz=free.freq_hz - f0,
            amplitude=free.amplitude,
            nominal_phase_deg=phi0,
            phase_deg=float(np.rad2deg(free.phase_rad)),
            phase_error_deg=_wrap_deg(float(np.rad2deg(at_nominal.phase_rad)) - phi0),
            phase_drift_deg=drift,
            n_segments=len(segments),
            residual_rms=free.rms,
        ))
    max_ferr = max(abs(b.freq_error_hz) for b in blocks)
    max_drift = max(b.phase_drift_deg for b in blocks)
    ok = bool(max_ferr <= max_freq_error_hz and max_drift <= max_phase_drift_deg
              and all(abs(b.phase_error_deg) <= max_phase_drift_deg for b in blocks))
    return FlickerReport(
        n_frames=n,
        duration_s=float(log.t_flip[-1] - log.t_flip[0]),
        nominal_refresh_hz=log.meta.refresh_hz,
        refresh_hz=refresh,
        dropped_frames=dropped,
        max_interval_ms=max_dt,
        blocks=tuple(blocks),
        max_freq_error_hz=max_ferr,
        max_phase_drift_deg=max_drift,
        ok=ok,
    )


def format_report(report: FlickerReport) -> str:
    """A human-readable table of ``report``."""
    lines = [
        f"frames {report.n_frames} over {report.duration_s:.3f} s; refresh "
        f"{report.refresh_hz:.3f} Hz (nominal {report.nominal_refresh_hz:g}); dropped "
        f"{report.dropped_frames}; longest interval {report.max_interval_ms:.2f} ms",
        "block  nominal Hz  fitted Hz   error Hz  phase err deg  drift deg  amplitude",
    ]
    for b in report.blocks:
        lines.append(
            f"{b.block:>5}  {b.nominal_hz:>10.4f}  {b.fitted_hz:>9.5f}  {b.freq_error_hz:>+9.5f}"
            f"  {b.phase_error_deg:>+13.2f}  {b.phase_drift_deg:>9.2f}  {b.amplitude:>9.4f}"
        )
    lines.append("OK" if report.ok else "FAIL")
    return "\n".join(lines)
