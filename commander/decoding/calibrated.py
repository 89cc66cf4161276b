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
  class, concatenated with the FBCCA scores and classified with scikit-learn's
  shrinkage LDA (:func:`shrinkage_lda`).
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
from sklearn.covariance import ShrunkCovariance  # type: ignore[import-untyped]
from sklearn.discriminant_analysis import LinearDiscriminantAnalysis  # type: ignore[import-untyped]
from sklearn.pipeline import Pipeline, make_pipeline  # type: ignore[import-untyped]
from sklearn.preprocessing import StandardScaler  # type: ignore[import-untyped]
from telegrasp.commander.decoding.base import (
    Decoder,
    NotFittedError,
    as_batch,
    check_labels,
    harmonics_below_nyquist,
)
from telegrasp.commander.decoding.cca import (
    FBCCADecoder,
    _reference_basis,
    band_weights,
    filter_bank,
)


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


def _filter_bank(freqs: np.ndarray, rate: float, n_bands: int) -> tuple[np.ndarray, ...]:
    return filter_bank(tuple(np.asarray(freqs, float).tolist()), float(rate), int(n_bands))


def _apply_bank(sos_list: tuple[np.ndarray, ...], X: np.ndarray) -> np.ndarray:
    """``(n_bands, n, C, N)`` sub-band versions of ``X (n, C, N)`` (zero-phase within window)."""
    pad = min(X.shape[-1] - 1, 27)
    return np.stack([signal.sosfiltfilt(s, X, axis=-1, padlen=pad) for s in sos_list])


class _LengthFitted(Decoder):
    """Stores training trials; fits one model per window length lazily.

    Attributes (after :meth:`fit`)
    ------------------------------
    X_train_ : (n, C, N) training trials
    y_train_ : (n,) their classes
    X_rest_ : (m, C, N) rest trials, or None
    common_period_ : s, or None (see :func:`common_period`)
    """

    calibrated = True
    #: use aligned segments of longer training trials (see :meth:`segment_offsets`)
    augment = True

    def fit(self, X: np.ndarray, y: np.ndarray, X_rest: np.ndarray | None = None) -> Decoder:
        """Store labelled trials ``X (n, C, N)``, ``y (n,)`` and optional rest trials
        ``X_rest (m, C, N)`` (looking at no block); models are fitted per length on use.

        Returns
        -------
        self
        """
        freqs = self.freqs_hz
        Xb, _ = as_batch(X)
        self.y_train_ = check_labels(y, self.n_classes, len(Xb))
        self.X_train_ = Xb
        self.X_rest_ = None if X_rest is None or len(X_rest) == 0 else as_batch(X_rest)[0]
        self.common_period_ = common_period(freqs)
        self.classes_ = np.arange(self.n_classes)
        self._prepare()
        self._models: dict[int, Any] = {}
        return self

    def _prepare(self) -> None:
        """Derive what the parameters imply (filter banks, clamped harmonics) at fit time."""

    @property
    def training_data(self) -> tuple[np.ndarray, np.ndarray]:
        if not hasattr(self, "X_train_"):
            raise NotFittedError(f"{self.name} has not been fitted")
        return self.X_train_, self.y_train_

    def segment_offsets(self, n: int) -> list[int]:
        """Sample offsets of the training segments used for windows of ``n`` samples.

        When every stimulus frequency is a multiple of ``1/P`` Hz, the stimulus phase at
        ``k P`` seconds into a phase-locked trial equals its phase at the onset, so each
        training trial longer than the window yields several aligned segments (offsets
        ``0, P, 2P, ...``).  Windows at test time still start at the onset; this only
        multiplies the training data (e.g. 4 s trials give four 1 s segments at 1 s period).
        """
        N = self.X_train_.shape[2]
        if not self.augment or self.common_period_ is None:
            return [0]
        step = self.common_period_ * float(self.rate)
        if abs(step - round(step)) > 0.01 or round(step) < 1:
            return [0]
        step_i = int(round(step))
        return list(range(0, N - n + 1, step_i))

    def _model(self, n: int) -> Any:
        if not hasattr(self, "X_train_"):
            raise NotFittedError(f"{self.name} must be fitted on calibration trials first")
        if n > self.X_train_.shape[2]:
            raise ValueError(f"window of {n} samples is longer than the training trials "
                             f"({self.X_train_.shape[2]} samples)")
        if n not in self._models:
            offs = self.segment_offsets(n)
            X = np.concatenate([self.X_train_[:, :, o:o + n] for o in offs])
            y = np.tile(self.y_train_, len(offs))
            rest = None if self.X_rest_ is None else np.concatenate(
                [self.X_rest_[:, :, o:o + n] for o in offs])
            self._models[n] = self._fit_length(X, y, rest)
        return self._models[n]

    @abstractmethod
    def _fit_length(self, X: np.ndarray, y: np.ndarray, rest: np.ndarray | None) -> Any: ...

    @abstractmethod
    def _score_length(self, model: Any, X: np.ndarray) -> np.ndarray: ...

    def decision_function(self, X: np.ndarray) -> np.ndarray:
        """Scores ``(n_windows, n_classes)`` of windows ``(n_windows, n_channels, n_samples)``
        (one window gives ``(n_classes,)``) from the model for their length.

        Raises
        ------
        NotFittedError
            Before :meth:`fit`.
        ValueError
            For windows longer than the training trials.
        """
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

    def __init__(self, freqs: Any, rate: float, n_bands: int = 3) -> None:
        super().__init__(freqs, rate)
        self.n_bands = n_bands

    def _prepare(self) -> None:
        self.sos_ = _filter_bank(self.freqs_hz, float(self.rate), self.n_bands)
        self.band_weights_ = band_weights(len(self.sos_))

    def _fit_length(self, X, y, rest):
        bands = _apply_bank(self.sos_, _center(X))  # (B, n, C, N)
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
        bands = _apply_bank(self.sos_, _center(X))
        total = np.zeros((len(X), self.n_classes))
        for w, xb, W, T in zip(self.band_weights_, bands, filters, templates, strict=True):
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

    def __init__(self, freqs: Any, rate: float, n_delays: int = 2, n_components: int = 3,
                 n_harmonics: int = 5, n_bands: int = 5) -> None:
        super().__init__(freqs, rate)
        self.n_delays = n_delays
        self.n_components = n_components
        self.n_harmonics = n_harmonics
        self.n_bands = n_bands

    def _prepare(self) -> None:
        self.n_harmonics_ = harmonics_below_nyquist(self.n_harmonics, self.freqs_hz,
                                                    float(self.rate))
        self.sos_ = _filter_bank(self.freqs_hz, float(self.rate), self.n_bands)
        self.band_weights_ = band_weights(len(self.sos_))

    def _embed(self, X: np.ndarray) -> np.ndarray:
        """``(n, C L, N)``: rows are X delayed by 0..L-1 samples (zeros before the start)."""
        n, c, N = X.shape
        out = np.zeros((n, c * int(self.n_delays), N))
        for lag in range(int(self.n_delays)):
            out[:, lag * c:(lag + 1) * c, lag:] = X[:, :, :N - lag]
        return out

    def _augment(self, E: np.ndarray, q: np.ndarray) -> np.ndarray:
        """``[E, E P]`` with P the projector onto the reference space ``q (N, 2N_h)``."""
        return np.concatenate([E, (E @ q) @ q.T], axis=-1)

    def _fit_length(self, X, y, rest):
        N = X.shape[2]
        qy = _reference_basis(tuple(self.freqs_hz.tolist()), float(self.rate), N,
                              self.n_harmonics_)
        bands = _apply_bank(self.sos_, _center(X))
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
            W = v[:, ::-1][:, : int(self.n_components)]
            templates = np.einsum("cr,kcn->krn", W, means)
            models.append((W, templates, qy))
        return models

    def _score_length(self, model, X):
        bands = _apply_bank(self.sos_, _center(X))
        total = np.zeros((len(X), self.n_classes))
        for w, xb, (W, templates, qy) in zip(self.band_weights_, bands, model, strict=True):
            E = self._embed(xb)
            for k in range(self.n_classes):
                A = self._augment(E, qy[k])
                z = np.einsum("cr,tcn->trn", W, A)
                r = _corr(z, templates[k][None])
                total[:, k] += w * np.sign(r) * r**2
        return total


def shrinkage_lda(shrinkage: float | str) -> Pipeline:
    """Standardised features, then LDA with the within-class covariance shrunk.

    A number ``a`` (0..1) shrinks the pooled within-class covariance ``S`` of the
    standardised features to ``(1 - a) S + a tr(S)/p I`` (``ShrunkCovariance`` as
    the LDA's covariance estimator; shrinking each class's covariance and pooling them
    is the same, the shrinkage being linear).  ``"auto"`` is scikit-learn's
    Ledoit–Wolf shrinkage (``LinearDiscriminantAnalysis(solver="lsqr",
    shrinkage="auto")``), which standardises each class by its own spread.
    """
    if isinstance(shrinkage, str):
        lda = LinearDiscriminantAnalysis(solver="lsqr", shrinkage=shrinkage)
    else:
        lda = LinearDiscriminantAnalysis(
            solver="lsqr", covariance_estimator=ShrunkCovariance(shrinkage=float(shrinkage)))
    return make_pipeline(StandardScaler(), lda)


def _lda_scores(lda: Pipeline, F: np.ndarray) -> np.ndarray:
    """``(n, n_classes)`` discriminant scores; scikit-learn gives one column for 2 classes
    (the difference), which is split symmetrically so the margin is the same."""
    d = lda.decision_function(F)
    if d.ndim == 1:
        return np.column_stack([-d / 2, d / 2])
    return np.asarray(d)


class DSFDecoder(_LengthFitted):
    """Discriminant spatial filters + FBCCA, fused by shrinkage LDA (phase-independent).

    Parameters
    ----------
    n_harmonics : harmonics of each class's subspace
    n_filters : spatial filters per class
    shrinkage : LDA shrinkage of the within-class covariance towards a scaled identity,
        0..1, or ``"auto"`` (Ledoit–Wolf); see :func:`shrinkage_lda`
    reg : ridge added to the non-target covariance, relative to its mean eigenvalue

    Attributes (after :meth:`fit`)
    ------------------------------
    n_harmonics_ : harmonics used (``n_harmonics`` clamped below Nyquist)
    fbcca_ : the FBCCA decoder whose scores are features
    """

    name = "dsf"
    phase_locked = False
    uses_rest = True

    def __init__(self, freqs: Any, rate: float, n_harmonics: int = 2, n_filters: int = 2,
                 shrinkage: float | str = 0.8, reg: float = 0.01) -> None:
        super().__init__(freqs, rate)
        self.n_harmonics = n_harmonics
        self.n_filters = n_filters
        self.shrinkage = shrinkage
        self.reg = reg

    def _prepare(self) -> None:
        self.n_harmonics_ = harmonics_below_nyquist(self.n_harmonics, self.freqs_hz,
                                                    float(self.rate))
        self.fbcca_ = FBCCADecoder(self.freqs, self.rate)

    def _power_features(self, X, filters, norms, qy):
        out = np.empty((len(X), self.n_classes))
        for k, W in enumerate(filters):
            z = np.einsum("cr,tcn->trn", W, X) @ qy[k]
            out[:, k] = np.log((z**2).sum((1, 2)) / norms[k] + 1e-300)
        return out

    def _features(self, X, filters, norms, qy):
        """``(n, 2 n_classes)``: log subspace power per class, then the FBCCA scores."""
        return np.concatenate([self._power_features(X, filters, norms, qy),
                               self.fbcca_.decision_function(X)], 1)

    def _fit_length(self, X, y, rest):
        X = _center(X)
        N = X.shape[2]
        qy = _reference_basis(tuple(self.freqs_hz.tolist()), float(self.rate), N,
                              self.n_harmonics_)
        allx = X if rest is None else np.concatenate([X, _center(rest)])
        ally = y if rest is None else np.concatenate([y, -np.ones(len(rest), np.int64)])
        reg = float(self.reg)
        filters, norms = [], []
        for k in range(self.n_classes):
            a = allx @ qy[k]  # (n, C, 2Nh)
            P = np.einsum("tch,tdh->tcd", a, a)
            S = P[ally == k].mean(0)
            Nn = P[ally != k].mean(0)
            Nn = Nn + reg * np.trace(Nn) / len(Nn) * np.eye(len(Nn))
            _, v = linalg.eigh(S, Nn)
            W = v[:, ::-1][:, : int(self.n_filters)]
            filters.append(W)
            norms.append(float(np.einsum("cr,cd,dr->", W, Nn, W)))
        lda = shrinkage_lda(self.shrinkage)
        lda.fit(self._features(X, filters, norms, qy), y)
        return filters, norms, qy, lda

    def _score_length(self, model, X):
        filters, norms, qy, lda = model
        return _lda_scores(lda, self._features(_center(X), filters, norms, qy))

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """LDA's class posteriors ``(n_windows, n_classes)`` (one window: ``(n_classes,)``)."""
        Xb, single = as_batch(X)
        filters, norms, qy, lda = self._model(Xb.shape[2])
        p = lda.predict_proba(self._features(_center(Xb), filters, norms, qy))
        return p[0] if single else p
