"""What every SSVEP decoder offers, and the decision value it produces.

Decoders are scikit-learn classifiers (``fit``, ``predict``, ``decision_function``,
``score``, ``get_params``/``set_params``, usable in ``cross_val_score`` and
``clone``), with one difference in what ``X`` is: windows ``(n_windows,
n_channels, n_samples)`` rather than a feature matrix.  ``decision_function``
maps them (or one window ``(n_channels, n_samples)``) to scores ``(n_windows,
n_classes)``, higher = more likely; class ``k`` is the block flickering at
``freqs[k]``, so the labels are the class indices ``0..n_classes-1``.
``score(X, y)`` is the accuracy, as for every scikit-learn classifier.

As scikit-learn requires, the constructor only stores its arguments; they
are checked, and whatever follows from them (clamped harmonics, filter
banks) is derived, when the decoder is fitted or, for the decoders that
need no calibration, when it is first used.  Calibrated decoders are first
fitted on labelled trials; they keep the training trials and refit lazily for
each window length they are asked about (templates are truncated to the same
length), so one calibration serves every window.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from enum import Enum
from functools import lru_cache
from typing import Any

import numpy as np
from sklearn import exceptions as sk_exceptions  # type: ignore[import-untyped]
from sklearn.base import BaseEstimator, ClassifierMixin  # type: ignore[import-untyped]


class Outcome(Enum):
    """Why a :class:`Decision` is what it is."""

    BLOCK = "block"  # a block was chosen
    NO_CONTROL = "no_control"  # the evidence says: looking at no block
    SIGNAL_BAD = "signal_bad"  # the window was unusable (gap, NaN, flat, ...)
    UNDECIDED = "undecided"  # dynamic stopping: not enough evidence yet


@dataclass(frozen=True)
class Decision:
    """One decoding result.

    Attributes
    ----------
    outcome : Outcome
    block : int | None
        Chosen class index (only for ``Outcome.BLOCK``).
    scores : (n_classes,) float64
        The decoder's scores (empty when the signal was bad).
    confidence : float
        Decoder-specific margin of the top score over the runner-up (>= 0).
    window_s : float
        Length of the window the decision used, seconds.
    reason : str
        Human-readable explanation (what was wrong, for ``SIGNAL_BAD``).
    """

    outcome: Outcome
    block: int | None
    scores: np.ndarray = field(repr=False)
    confidence: float = 0.0
    window_s: float = 0.0
    reason: str = ""


class NotFittedError(sk_exceptions.NotFittedError, RuntimeError):
    """A calibrated decoder was used before :meth:`Decoder.fit` (scikit-learn's
    ``NotFittedError``, so its checks and ``check_is_fitted`` recognise it)."""


@lru_cache(maxsize=64)
def _checked_freqs(freqs: tuple[float, ...], rate: float) -> np.ndarray:
    f = np.asarray(freqs, dtype=np.float64)
    if f.ndim != 1 or f.size < 2:
        raise ValueError(f"freqs must be a 1-D list of at least 2 frequencies, got {freqs!r}")
    if not np.all(f > 0):
        raise ValueError(f"freqs must be positive Hz, got {f.tolist()}")
    if not rate > 0:
        raise ValueError(f"rate must be positive Hz, got {rate!r}")
    if f.max() >= rate / 2:
        raise ValueError(f"stimulus {f.max()} Hz is not below Nyquist {rate / 2} Hz")
    f.setflags(write=False)
    return f


def harmonics_below_nyquist(n_harmonics: int, freqs: np.ndarray, rate: float) -> int:
    """``n_harmonics`` clamped to ``1..`` the most whose top harmonic is below Nyquist."""
    ok = int(np.floor((rate / 2 - 1e-9) / float(np.max(freqs))))
    return max(1, min(int(n_harmonics), ok))


class Decoder(ClassifierMixin, BaseEstimator, ABC):
    """Base of all decoders: a scikit-learn classifier of EEG windows.

    Parameters
    ----------
    freqs : (n_classes,) stimulus frequencies in Hz; class ``k`` flickers at ``freqs[k]``
    rate : sampling rate of the windows in Hz

    Attributes
    ----------
    classes_ : (n_classes,) int64
        ``0..n_classes-1`` (set by :meth:`fit`).
    """

    #: Registry name.
    name: str = ""
    #: True when the decoder must be fitted on labelled trials first.
    calibrated: bool = False
    #: True when the decoder relies on the stimulus phase being locked to the window start.
    phase_locked: bool = False
    #: True when :meth:`fit` uses rest trials (``X_rest``).
    uses_rest: bool = False

    def __init__(self, freqs: Any, rate: float) -> None:
        self.freqs = freqs
        self.rate = rate

    def __sklearn_tags__(self) -> Any:
        tags = super().__sklearn_tags__()
        tags.input_tags.two_d_array = False
        tags.input_tags.three_d_array = True
        tags.requires_fit = self.calibrated
        return tags

    @property
    def freqs_hz(self) -> np.ndarray:
        """``freqs`` checked, as a read-only float64 array ``(n_classes,)``.

        Raises
        ------
        ValueError
            Naming the argument: fewer than 2 frequencies, one not positive, or one not
            below Nyquist (``rate / 2``).
        """
        return _checked_freqs(tuple(float(f) for f in np.ravel(self.freqs)), float(self.rate))

    @property
    def n_classes(self) -> int:
        return int(np.size(self.freqs))

    def fit(self, X: np.ndarray, y: np.ndarray, X_rest: np.ndarray | None = None) -> Decoder:
        """Fit on labelled trials ``X (n_trials, n_channels, n_samples)``, ``y (n_trials,)``
        class indices 0..n_classes-1, and optionally rest trials ``X_rest`` (looking at no
        block) for decoders that use them.  Uncalibrated decoders only check the arguments.

        Returns
        -------
        self
        """
        _ = self.freqs_hz  # checks the parameters
        Xb, _ = as_batch(X)
        if y is not None:
            check_labels(y, self.n_classes, len(Xb), require_all=False)
        self.classes_ = np.arange(self.n_classes)
        return self

    @abstractmethod
    def decision_function(self, X: np.ndarray) -> np.ndarray:
        """Scores ``(n_windows, n_classes)`` for windows ``(n_windows, n_channels, n_samples)``;
        a single window ``(n_channels, n_samples)`` gives ``(n_classes,)``."""

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Class index of the top score per window: ``(n_windows,)``, or a scalar for one
        window ``(n_channels, n_samples)``."""
        return np.argmax(self.decision_function(X), axis=-1)


def as_batch(X: np.ndarray) -> tuple[np.ndarray, bool]:
    """``(n, C, N)`` view of ``X`` and whether the input was a single ``(C, N)`` window."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim == 2:
        return X[None], True
    if X.ndim != 3:
        raise ValueError(f"expected (n_channels, n_samples) or (n, n_channels, n_samples), "
                         f"got shape {X.shape}")
    return X, False


def check_labels(y: np.ndarray, n_classes: int, n_trials: int,
                 require_all: bool = True) -> np.ndarray:
    """Validate class labels (every class present unless ``require_all`` is False);
    returns them as int64."""
    y = np.asarray(y)
    if y.shape != (n_trials,):
        raise ValueError(f"y has shape {y.shape}, expected ({n_trials},)")
    if y.size and (y.min() < 0 or y.max() >= n_classes):
        raise ValueError(f"labels must be 0..{n_classes - 1}, got {sorted(set(y.tolist()))}")
    missing = sorted(set(range(n_classes)) - set(y.tolist()))
    if missing and require_all:
        raise ValueError(f"no training trials for classes {missing}")
    return y.astype(np.int64)


def margin(scores: np.ndarray) -> np.ndarray:
    """Top score minus runner-up, per window: ``(..., n_classes) -> (...)``."""
    s = np.sort(scores, axis=-1)
    return s[..., -1] - s[..., -2]
