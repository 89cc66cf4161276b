"""Calibrated decoders: ensemble TRCA, TDCA (both phase-locked) and DSF (phase-free).

All three keep their training trials and fit one model per window length on
demand, truncating the training trials to the window's length.  This is right
for phase-locked windows that start at the stimulus onset (templates are then
the first N samples of the averaged response) and harmless for DSF, which only
uses power.

- **Ensemble TRCA** (Nakanishi et al. 2018): per class, the spatial filter that
  maximises the covariance between trials of that class; all classes' filters
  applied together; correlation of the filtered window with each filtered class
  template, summed over a filter bank.
- **TDCA** (Liu et al. 2021): delay-embedded windows augmented with their
  projection onto each class's sin/cos reference space, a discriminant spatial
  pattern (between- over within-class scatter), correlation with class templates.
- **DSF** (discriminant spatial filters, this project): per class, the spatial
  filters that maximise the power in that class's sin/cos subspace on its own
  trials relative to the same power on every other trial (other targets and,
  when given, rest trials); the log of that power ratio is one feature per
  class, concatenated with the FBCCA scores and classified with shrinkage LDA.
  Everything it uses is power in a subspace, so it does not need the stimulus
  phase to be locked to the window: this is the calibrated method for
  free-running stimuli.
"""

from __future__ import annotations

from abc import abstractmethod
from fractions import Fraction
from math import gcd
from typing import Any

import numpy as np
from scipy import linalg, signal
from telegrasp.commander.decoding.base import Decoder, NotFittedError, as_batch, check_labels
from telegrasp.commander.decoding.cca import FBCCADecoder, _reference_basis


def common_period(freqs: np.ndarray, max_period_s: float = 2.0) -> float | None:
    """Smallest ``P`` (s) with ``f P`` an integer for every ``f``, or None above the limit.

    E.g. 1.0 for 5, 6, 7, 8, 9, 11 Hz; 2.0 for 8.5 and 10 Hz; None for 8.37 Hz.
    """
    fr = [Fraction(float(f)).limit_denominator(100) for f in freqs]
    if any(abs(float(q) - float(f)) > 1e-6 for q, f in zip(fr, freqs, strict=True)):
        return None
    num = 0
    den = 1
    for q in fr:
        den = den * q.denominator // gcd(den, q.denominator)
    for q in fr:
        num = gcd(num, q.numerator * (den // q.denominator))
    period = den / num  # 1 / gcd of the frequencies
    return period if period <= max_period_s else None


def _center(X: np.ndarray) -> np.ndarray:
    return X - X.mean(axis=-1, keepdims=True)


def _corr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pearson correlation over the last axis after flattening the last two axes."""
    a = a.reshape(*a.shape[:-2], -1)
    b = b.reshape(*b.shape[:-2], -1)
    a = a - a.mean(-1, keepdims=True)
    b = b - b.mean(-1, keepdims=True)
    num = (a * b).sum(-1)
    den = np.sqrt((a * a).sum(-1) * (b * b).sum(-1)) + 1e-300
    return num / den


def _filter_bank(freqs: np.ndarray, rate: float, n_bands: int) -> list[np.ndarray]:
    return FBCCADecoder(freqs, rate, n_bands=n_bands).sos


def _apply_bank(sos_list: list[np.ndarray], X: np.ndarray) -> np.ndarray:
    """``(n_bands, n, C, N)`` sub-band versions of ``X (n, C, N)`` (zero-phase within window)."""
    pad = min(X.shape[-1] - 1, 27)
    return np.stack([signal.sosfiltfilt(s, X, axis=-1, padlen=pad) for s in sos_list])


class _LengthFitted(Decoder):
    """Stores training trials; fits one model per window length lazily."""

    calibrated = True
    #: use aligned segments of longer training trials (see :meth:`segment_offsets`)
    augment = True

    def __init__(self, freqs, rate: float) -> None:
        super().__init__(freqs, rate)
        self.common_period = common_period(self.freqs)
        self._X: np.ndarray | None = None
        self._y: np.ndarray | None = None
        self._rest: np.ndarray | None = None
        self._models: dict[int, Any] = {}

    def fit(self, X: np.ndarray, y: np.ndarray, X_rest: np.ndarray | None = None) -> Decoder:
        """Store labelled trials ``X (n, C, N)``, ``y (n,)`` and optional rest trials
        ``X_rest (m, C, N)`` (looking at no block); models are fitted per length on use."""
        Xb, _ = as_batch(X)
        self._y = check_labels(y, self.n_classes, len(Xb))
        self._X = Xb
        self._rest = None if X_rest is None or len(X_rest) == 0 else as_batch(X_rest)[0]
        self._models = {}
        return self

    @property
    def training_data(self) -> tuple[np.ndarray, np.ndarray]:
        if self._X is None or self._y is None:
            raise NotFittedError(f"{self.name} has not been fitted")
        return self._X, self._y

    def segment_offsets(self, n: int) -> list[int]:
        """Sample offsets of the training segments used for windows of ``n`` samples.

        When every stimulus frequency is a multiple of ``1/P`` Hz, the stimulus phase at
        ``k P`` seconds into a phase-locked trial equals its phase at the onset, so each
        training trial longer than the window yields several aligned segments (offsets
        ``0, P, 2P, ...``).  Windows at test time still start at the onset; this only
        multiplies the training data (e.g. 4 s trials give four 1 s segments at 1 s period).
        """
        assert self._X is not None
        N = self._X.shape[2]
        if not self.augment or self.common_period is None:
            return [0]
        step = self.common_period * self.rate
        if abs(step - round(step)) > 0.01 or round(step) < 1:
            return [0]
        step_i = int(round(step))
        return list(range(0, N - n + 1, step_i))

    def _model(self, n: int) -> Any:
        if self._X is None or self._y is None:
            raise NotFittedError(f"{self.name} must be fitted on calibration trials first")
        if n > self._X.shape[2]:
            raise ValueError(f"window of {n} samples is longer than the training trials "
                             f"({self._X.shape[2]} samples)")
        if n not in self._models:
            offs = self.segment_offsets(n)
            X = np.concatenate([self._X[:, :, o:o + n] for o in offs])
            y = np.tile(self._y, len(offs))
            rest = None if self._rest is None else np.concatenate(
                [self._rest[:, :, o:o + n] for o in offs])
            self._models[n] = self._fit_length(X, y, rest)
        return self._models[n]

    @abstractmethod
    def _fit_length(self, X: np.ndarray, y: np.ndarray, rest: np.ndarray | None) -> Any: ...

    @abstractmethod
    def _score_length(self, model: Any, X: np.ndarray) -> np.ndarray: ...

    def score(self, X: np.ndarray) -> np.ndarray:
        Xb, single = as_batch(X)
        s = self._score_length(self._model(Xb.shape[2]), Xb)
        return s[0] if single else s


class TRCADecoder(_LengthFitted):
    """Ensemble TRCA with a filter bank (phase-locked windows only).

    Parameters
    ----------
    n_bands : filter-bank sub-bands (as in FBCCA)
    """

    name = "trca"
    phase_locked = True

    def __init__(self, freqs, rate: float, n_bands: int = 3) -> None:
        super().__init__(freqs, rate)
        self.sos = _filter_bank(self.freqs, rate, n_bands)
        m = np.arange(1, len(self.sos) + 1)
        self.band_weights = m ** -1.25 + 0.25

    def _fit_length(self, X, y, rest):
        bands = _apply_bank(self.sos, _center(X))  # (B, n, C, N)
        filters, templates = [], []
        for xb in bands:
            W = np.empty((X.shape[1], self.n_classes))
            T = np.empty((self.n_classes, X.shape[1], X.shape[2]))
            for k in range(self.n_classes):
                xk = xb[y == k]
                s_all = xk.sum(0)
                S = s_all @ s_all.T - np.einsum("tcn,tdn->cd", xk, xk)
                Q = np.einsum("tcn,tdn->cd", xk, xk)
                Q += 1e-9 * np.trace(Q) * np.eye(len(Q))
                _, v = linalg.eigh(S, Q)
                W[:, k] = v[:, -1]
                T[k] = xk.mean(0)
            filters.append(W)
            templates.append(T)
        return filters, templates

    def _score_length(self, model, X):
        filters, templates = model
        bands = _apply_bank(self.sos, _center(X))
        total = np.zeros((len(X), self.n_classes))
        for w, xb, W, T in zip(self.band_weights, bands, filters, templates, strict=True):
            zx = np.einsum("ck,tcn->tkn", W, xb)  # (n, K_filters, N)
            zt = np.einsum("ck,jcn->jkn", W, T)  # (K_classes, K_filters, N)
            r = _corr(zx[:, None], zt[None])  # (n, K)
            total += w * np.sign(r) * r**2
        return total


class TDCADecoder(_LengthFitted):
    """Task-discriminant component analysis (phase-locked windows only).

    Parameters
    ----------
    n_delays : delay-embedding depth L (samples)
    n_components : discriminant components kept
    n_harmonics : harmonics of the projection references
    n_bands : filter-bank sub-bands
    """

    name = "tdca"
    phase_locked = True

    def __init__(self, freqs, rate: float, n_delays: int = 2, n_components: int = 3,
                 n_harmonics: int = 5, n_bands: int = 5) -> None:
        super().__init__(freqs, rate)
        self.n_delays = int(n_delays)
        self.n_components = int(n_components)
        nh_ok = int(np.floor((rate / 2 - 1e-9) / self.freqs.max()))
        self.n_harmonics = max(1, min(int(n_harmonics), nh_ok))
        self.sos = _filter_bank(self.freqs, rate, n_bands)
        m = np.arange(1, len(self.sos) + 1)
        self.band_weights = m ** -1.25 + 0.25

    def _embed(self, X: np.ndarray) -> np.ndarray:
        """``(n, C L, N)``: rows are X delayed by 0..L-1 samples (zeros before the start)."""
        n, c, N = X.shape
        out = np.zeros((n, c * self.n_delays, N))
        for lag in range(self.n_delays):
            out[:, lag * c:(lag + 1) * c, lag:] = X[:, :, :N - lag]
        return out

    def _augment(self, E: np.ndarray, q: np.ndarray) -> np.ndarray:
        """``[E, E P]`` with P the projector onto the reference space ``q (N, 2N_h)``."""
        return np.concatenate([E, (E @ q) @ q.T], axis=-1)

    def _fit_length(self, X, y, rest):
        N = X.shape[2]
        qy = _reference_basis(tuple(self.freqs), self.rate, N, self.n_harmonics)
        bands = _apply_bank(self.sos, _center(X))
        models = []
        for xb in bands:
            E = self._embed(xb)
            A = np.stack([self._augment(E[i], qy[y[i]]) for i in range(len(E))])
            means = np.stack([A[y == k].mean(0) for k in range(self.n_classes)])
            grand = means.mean(0)
            d = means - grand
            Sb = np.einsum("kcn,kdn->cd", d, d) / self.n_classes
            r = A - means[y]
            Sw = np.einsum("tcn,tdn->cd", r, r) / len(A)
            Sw += 1e-6 * np.trace(Sw) / len(Sw) * np.eye(len(Sw))
            _, v = linalg.eigh(Sb, Sw)
            W = v[:, ::-1][:, : self.n_components]
            templates = np.einsum("cr,kcn->krn", W, means)
            models.append((W, templates, qy))
        return models

    def _score_length(self, model, X):
        bands = _apply_bank(self.sos, _center(X))
        total = np.zeros((len(X), self.n_classes))
        for w, xb, (W, templates, qy) in zip(self.band_weights, bands, model, strict=True):
            E = self._embed(xb)
            for k in range(self.n_classes):
                A = self._augment(E, qy[k])
                z = np.einsum("cr,tcn->trn", W, A)
                r = _corr(z, templates[k][None])
                total[:, k] += w * np.sign(r) * r**2
        return total


def shrinkage_lda(F: np.ndarray, y: np.ndarray, n_classes: int, shrink: float):
    """Fit LDA with a covariance shrunk towards a scaled identity.

    Returns ``(mu, sd, W, b)``: standardise by ``mu, sd``, then scores ``F W + b``.
    """
    mu0 = F.mean(0)
    sd = F.std(0) + 1e-12
    Z = (F - mu0) / sd
    means = np.stack([Z[y == k].mean(0) for k in range(n_classes)])
    R = Z - means[y]
    S = R.T @ R / len(Z)
    S = (1 - shrink) * S + shrink * np.trace(S) / len(S) * np.eye(len(S))
    W = np.linalg.solve(S, means.T)
    b = -0.5 * np.sum(means.T * W, axis=0)
    return mu0, sd, W, b


class DSFDecoder(_LengthFitted):
    """Discriminant spatial filters + FBCCA, fused by shrinkage LDA (phase-independent).

    Parameters
    ----------
    n_harmonics : harmonics of each class's subspace
    n_filters : spatial filters per class
    shrink : LDA shrinkage towards identity (0..1)
    reg : ridge added to the non-target covariance, relative to its mean eigenvalue
    """

    name = "dsf"
    phase_locked = False
    uses_rest = True

    def __init__(self, freqs, rate: float, n_harmonics: int = 2, n_filters: int = 2,
                 shrink: float = 0.8, reg: float = 0.01) -> None:
        super().__init__(freqs, rate)
        nh_ok = int(np.floor((rate / 2 - 1e-9) / self.freqs.max()))
        self.n_harmonics = max(1, min(int(n_harmonics), nh_ok))
        self.n_filters = int(n_filters)
        self.shrink = float(shrink)
        self.reg = float(reg)
        self.fbcca = FBCCADecoder(freqs, rate)

    def _power_features(self, X, filters, norms, qy):
        out = np.empty((len(X), self.n_classes))
        for k, W in enumerate(filters):
            z = np.einsum("cr,tcn->trn", W, X) @ qy[k]
            out[:, k] = np.log((z**2).sum((1, 2)) / norms[k] + 1e-300)
        return out

    def _fit_length(self, X, y, rest):
        X = _center(X)
        N = X.shape[2]
        qy = _reference_basis(tuple(self.freqs), self.rate, N, self.n_harmonics)
        allx = X if rest is None else np.concatenate([X, _center(rest)])
        ally = y if rest is None else np.concatenate([y, -np.ones(len(rest), np.int64)])
        filters, norms = [], []
        for k in range(self.n_classes):
            a = allx @ qy[k]  # (n, C, 2Nh)
            P = np.einsum("tch,tdh->tcd", a, a)
            S = P[ally == k].mean(0)
            Nn = P[ally != k].mean(0)
            Nn = Nn + self.reg * np.trace(Nn) / len(Nn) * np.eye(len(Nn))
            _, v = linalg.eigh(S, Nn)
            W = v[:, ::-1][:, : self.n_filters]
            filters.append(W)
            norms.append(float(np.einsum("cr,cd,dr->", W, Nn, W)))
        F = np.concatenate([self._power_features(X, filters, norms, qy), self.fbcca.score(X)], 1)
        lda = shrinkage_lda(F, y, self.n_classes, self.shrink)
        return filters, norms, qy, lda

    def _score_length(self, model, X):
        filters, norms, qy, (mu, sd, W, b) = model
        X = _center(X)
        F = np.concatenate([self._power_features(X, filters, norms, qy), self.fbcca.score(X)], 1)
        return ((F - mu) / sd) @ W + b
