"""Standard CCA (Kim et al. 2023 Eqs. 1–3), its per-user weights (Eqs. 4–6) and FBCCA.

CCA's largest canonical correlation between a window ``X (C, N)`` and the
references ``Y_k (2 N_h, N)`` is the largest singular value of ``Q_x^T Q_y``,
where ``Q`` are orthonormal bases of the centred column spaces (QR).  The
references' bases are cached per window length, and every window and every
frequency is handled in one batched matrix product and one batched SVD.

CCA and FBCCA need no calibration: ``fit`` only checks the arguments, and
``decision_function`` works on an unfitted decoder too (scikit-learn's
``requires_fit`` tag is False for them).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np
from scipy import signal
from telegrasp.commander.decoding.base import (
    Decoder,
    as_batch,
    check_labels,
    harmonics_below_nyquist,
)


def references(freqs: np.ndarray, rate: float, n_samples: int, n_harmonics: int) -> np.ndarray:
    """Sin/cos references of Eq. 1.

    Returns
    -------
    (n_freqs, 2 * n_harmonics, n_samples) float64, rows ``sin(2π h f t), cos(2π h f t)`` for
    ``h = 1..n_harmonics`` and ``t = 1/fs .. N/fs``.
    """
    t = np.arange(1, n_samples + 1) / rate
    h = np.arange(1, n_harmonics + 1)
    arg = 2 * np.pi * np.asarray(freqs)[:, None, None] * h[None, :, None] * t[None, None, :]
    out = np.empty((len(freqs), 2 * n_harmonics, n_samples))
    out[:, 0::2] = np.sin(arg)
    out[:, 1::2] = np.cos(arg)
    return out


@lru_cache(maxsize=64)
def _reference_basis(freqs: tuple[float, ...], rate: float, n_samples: int,
                     n_harmonics: int) -> np.ndarray:
    """Orthonormal bases ``(n_freqs, n_samples, 2 N_h)`` of the centred references."""
    y = references(np.array(freqs), rate, n_samples, n_harmonics)
    y = y - y.mean(axis=2, keepdims=True)
    q, _ = np.linalg.qr(np.swapaxes(y, 1, 2))
    q.setflags(write=False)
    return q


def _basis(X: np.ndarray) -> np.ndarray:
    """Orthonormal bases ``(n, N, C)`` of centred windows ``X (n, C, N)``."""
    Xc = X - X.mean(axis=2, keepdims=True)
    q, _ = np.linalg.qr(np.swapaxes(Xc, 1, 2))
    return q


def cca_correlations(X: np.ndarray, freqs: np.ndarray, rate: float,
                     n_harmonics: int = 5) -> np.ndarray:
    """Largest canonical correlation per window and frequency (Eq. 2).

    Parameters
    ----------
    X : (n, C, N) windows
    freqs : (K,) Hz
    rate : Hz
    n_harmonics : N_h

    Returns
    -------
    (n, K) correlations in [0, 1]
    """
    qy = _reference_basis(tuple(float(f) for f in freqs), float(rate), X.shape[2],
                          int(n_harmonics))
    qx = _basis(X)
    m = np.swapaxes(qx, 1, 2)[:, None] @ qy[None]  # (n, K, C, 2Nh)
    return np.linalg.svd(m, compute_uv=False)[..., 0]


class CCADecoder(Decoder):
    """Standard CCA: ``argmax_k rho_k`` (Eq. 3); needs no calibration.

    Parameters
    ----------
    freqs, rate : see :class:`~telegrasp.commander.decoding.base.Decoder`
    n_harmonics
        N_h, number of harmonics in the references (the paper uses 5); fewer are used
        where the top one would not be below Nyquist (:attr:`harmonics`).
    """

    name = "cca"

    def __init__(self, freqs: Any, rate: float, n_harmonics: int = 5) -> None:
        super().__init__(freqs, rate)
        self.n_harmonics = n_harmonics

    @property
    def harmonics(self) -> int:
        """The number of harmonics used: ``n_harmonics`` clamped below Nyquist."""
        return harmonics_below_nyquist(self.n_harmonics, self.freqs_hz, float(self.rate))

    def decision_function(self, X: np.ndarray) -> np.ndarray:
        """Canonical correlations ``(n_windows, n_classes)`` (a single window gives
        ``(n_classes,)``) of windows ``X (n_windows, n_channels, n_samples)``."""
        Xb, single = as_batch(X)
        r = cca_correlations(Xb, self.freqs_hz, float(self.rate), self.harmonics)
        return r[0] if single else r


def correlation_weights(counts: np.ndarray, n_target: float | np.ndarray,
                        floor: float = 0.5) -> np.ndarray:
    """Per-user weights of Eq. 5 from detection counts.

    Eq. 5 assumes every block was the target equally often (``n_t`` = 10 in the paper):
    ``ω = sqrt(N) / (n_t sqrt(sum_k 1/n_k^2)) [n_t/n_1, ..., n_t/n_N]``, i.e. the ratios
    ``n_t / n_k`` scaled to the norm ``sqrt(N)`` of all ones.  With unbalanced targets the
    ratio that measures a block's over- or under-detection is its own ``n_t,k / n_k``, so
    that is what is scaled; for balanced targets it is Eq. 5 exactly.

    Parameters
    ----------
    counts : (K,) how often standard CCA chose each block during calibration (n_k)
    n_target : how often each block was the target: a scalar (balanced, n_t) or (K,) (n_t,k);
        every block must have been the target at least once
    floor : counts are clamped to at least this, because Eq. 5 divides by n_k and a block
        never chosen would otherwise get an infinite weight

    Returns
    -------
    (K,) weights ``ω_k ∝ n_t,k / n_k`` normalised to norm ``sqrt(K)`` (the norm of all ones).
    """
    n = np.maximum(np.asarray(counts, dtype=np.float64), floor)
    k = n.size
    nt = np.broadcast_to(np.asarray(n_target, dtype=np.float64), n.shape)
    if np.any(nt <= 0):
        raise ValueError(f"every block must have been the target at least once; target "
                         f"counts are {nt.tolist()}")
    w = nt / n
    return np.sqrt(k) / np.linalg.norm(w) * w


class WeightedCCADecoder(CCADecoder):
    """CCA with the per-user correlation weights: ``argmax_k ω_k rho_k`` (Eq. 6).

    ``fit`` learns ω from labelled trials as in the paper's calibration (Eqs. 4–5);
    the weights can also be given directly (loaded from a calibration file).

    Parameters
    ----------
    weights : (n_classes,) ω to use until :meth:`fit` learns them (None: all ones)

    Attributes
    ----------
    weights_ : (n_classes,) the learned ω
    counts_ : (n_classes,) how often standard CCA chose each block on the training trials
    """

    name = "cca_weighted"
    calibrated = True

    def __init__(self, freqs: Any, rate: float, n_harmonics: int = 5,
                 weights: np.ndarray | None = None) -> None:
        super().__init__(freqs, rate, n_harmonics)
        self.weights = weights

    @property
    def weights_used(self) -> np.ndarray:
        """``(n_classes,)``: the learned ``weights_`` once fitted, else ``weights`` (or ones)."""
        if hasattr(self, "weights_"):
            return self.weights_
        if self.weights is None:
            return np.ones(self.n_classes)
        w = np.asarray(self.weights, float)
        if w.shape != (self.n_classes,):
            raise ValueError(f"weights has shape {w.shape}, expected ({self.n_classes},)")
        return w

    def fit(self, X: np.ndarray, y: np.ndarray,
            X_rest: np.ndarray | None = None) -> WeightedCCADecoder:
        """Learn ω from trials ``X (n, C, N)`` with labels ``y (n,)`` (every class present).

        Returns
        -------
        self
        """
        Xb, _ = as_batch(X)
        y = check_labels(y, self.n_classes, len(Xb))
        pred = np.argmax(CCADecoder.decision_function(self, Xb), axis=1)
        self.counts_ = np.bincount(pred, minlength=self.n_classes)
        # per-block target counts: Eq. 5's n_t assumes a balanced calibration
        self.weights_ = correlation_weights(self.counts_,
                                            np.bincount(y, minlength=self.n_classes))
        self.classes_ = np.arange(self.n_classes)
        return self

    def decision_function(self, X: np.ndarray) -> np.ndarray:
        """Weighted correlations ``ω_k rho_k``: ``(n_windows, n_classes)``."""
        return super().decision_function(X) * self.weights_used

    def __sklearn_tags__(self) -> Any:
        tags = super().__sklearn_tags__()
        # usable unfitted with given weights (a calibration file), as CCA with none
        tags.requires_fit = False
        return tags


@lru_cache(maxsize=32)
def filter_bank(freqs: tuple[float, ...], rate: float,
                n_bands: int) -> tuple[np.ndarray, ...]:
    """Chebyshev type I band-passes ``[m f_0, f_top]`` of the FBCCA filter bank.

    ``f_0`` is 2 Hz below the lowest stimulus (at least 1 Hz), ``f_top`` is
    ``min(90, 0.45 rate)``; bands whose lower edge is within 4 Hz of the top are
    dropped, so there may be fewer than ``n_bands``.

    Returns
    -------
    one second-order-sections array ``(n_sections, 6)`` per band
    """
    top = min(90.0, 0.45 * rate)
    base = max(min(freqs) - 2.0, 1.0)
    edges = [m * base for m in range(1, int(n_bands) + 1) if m * base < top - 4.0]
    # not made read-only: scipy's sosfilt wants writable coefficient buffers
    return tuple(signal.cheby1(4, 0.5, [lo, top], "bandpass", fs=rate, output="sos")
                 for lo in edges)


def band_weights(n_bands: int, a: float = 1.25, b: float = 0.25) -> np.ndarray:
    """Sub-band weights ``m^-a + b``, ``m = 1..n_bands`` (Chen et al. 2015)."""
    m = np.arange(1, n_bands + 1)
    return np.asarray(m ** (-float(a)) + float(b), dtype=np.float64)


class FBCCADecoder(CCADecoder):
    """Filter-bank CCA (Chen et al. 2015): CCA in sub-bands ``[m f_0, f_top]``, combined
    as ``sum_m (m^-a + b) rho_m^2``.

    Parameters
    ----------
    n_harmonics : N_h of each sub-band's CCA
    n_bands : number of sub-bands N_b (at most; see :func:`filter_bank`)
    a, b : sub-band weight exponent and offset (1.25 and 0.25 in Chen et al.)
    """

    name = "fbcca"

    def __init__(self, freqs: Any, rate: float, n_harmonics: int = 5, n_bands: int = 5,
                 a: float = 1.25, b: float = 0.25) -> None:
        super().__init__(freqs, rate, n_harmonics)
        self.n_bands = n_bands
        self.a = a
        self.b = b

    @property
    def sos(self) -> tuple[np.ndarray, ...]:
        """The sub-band filters (second-order sections)."""
        return filter_bank(tuple(self.freqs_hz.tolist()), float(self.rate), int(self.n_bands))

    def decision_function(self, X: np.ndarray) -> np.ndarray:
        """``sum_m w_m rho_m^2``: ``(n_windows, n_classes)`` (or ``(n_classes,)``)."""
        Xb, single = as_batch(X)
        sos_list = self.sos
        weights = band_weights(len(sos_list), self.a, self.b)
        total = np.zeros((len(Xb), self.n_classes))
        pad = min(Xb.shape[2] - 1, 3 * 9)
        for w, sos in zip(weights, sos_list, strict=True):
            xf = signal.sosfiltfilt(sos, Xb, axis=2, padlen=pad)
            total += w * super().decision_function(xf) ** 2
        return total[0] if single else total
