"""What every SSVEP decoder offers, and the decision value it produces.

A decoder maps windows ``(n_windows, n_channels, n_samples)`` (or one window
``(n_channels, n_samples)``) to scores ``(n_windows, n_classes)``, higher =
more likely; class ``k`` is the block flickering at ``freqs[k]``.  Calibrated
decoders are first fitted on labelled trials; they keep the training trials
and refit lazily for each window length they are asked about (templates are
truncated to the same length), so one calibration serves every window.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from enum import Enum

import numpy as np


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


class NotFittedError(RuntimeError):
    """A calibrated decoder was used before :meth:`Decoder.fit`."""


class Decoder(ABC):
    """Base of all decoders.

    Parameters
    ----------
    freqs : (n_classes,) stimulus frequencies in Hz
    rate : sampling rate of the windows in Hz
    """

    #: Registry name.
    name: str = ""
    #: True when the decoder must be fitted on labelled trials first.
    calibrated: bool = False
    #: True when the decoder relies on the stimulus phase being locked to the window start.
    phase_locked: bool = False

    def __init__(self, freqs: np.ndarray | list[float], rate: float) -> None:
        self.freqs = np.asarray(freqs, dtype=np.float64)
        if self.freqs.ndim != 1 or self.freqs.size < 2:
            raise ValueError(f"freqs must be a 1-D list of at least 2 frequencies, got {freqs!r}")
        if not np.all(self.freqs > 0):
            raise ValueError(f"freqs must be positive Hz, got {self.freqs.tolist()}")
        self.rate = float(rate)
        if self.freqs.max() >= self.rate / 2:
            raise ValueError(f"stimulus {self.freqs.max()} Hz is not below Nyquist {rate / 2} Hz")

    @property
    def n_classes(self) -> int:
        return int(self.freqs.size)

    def fit(self, X: np.ndarray, y: np.ndarray, X_rest: np.ndarray | None = None) -> Decoder:
        """Fit on labelled trials ``X (n_trials, n_channels, n_samples)``, ``y (n_trials,)``
        class indices 0..n_classes-1, and optionally rest trials ``X_rest`` (looking at no
        block) for decoders that use them.  Uncalibrated decoders ignore it."""
        return self

    @abstractmethod
    def score(self, X: np.ndarray) -> np.ndarray:
        """Scores ``(n_windows, n_classes)`` for windows ``(n_windows, n_channels, n_samples)``;
        a single window ``(n_channels, n_samples)`` gives ``(n_classes,)``."""

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Class index of the top score per window."""
        return np.argmax(self.score(X), axis=-1)


def as_batch(X: np.ndarray) -> tuple[np.ndarray, bool]:
    """``(n, C, N)`` view of ``X`` and whether the input was a single ``(C, N)`` window."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim == 2:
        return X[None], True
    if X.ndim != 3:
        raise ValueError(f"expected (n_channels, n_samples) or (n, n_channels, n_samples), "
                         f"got shape {X.shape}")
    return X, False


def check_labels(y: np.ndarray, n_classes: int, n_trials: int) -> np.ndarray:
    """Validate class labels; returns them as int64."""
    y = np.asarray(y)
    if y.shape != (n_trials,):
        raise ValueError(f"y has shape {y.shape}, expected ({n_trials},)")
    if y.size and (y.min() < 0 or y.max() >= n_classes):
        raise ValueError(f"labels must be 0..{n_classes - 1}, got {sorted(set(y.tolist()))}")
    missing = sorted(set(range(n_classes)) - set(y.tolist()))
    if missing:
        raise ValueError(f"no training trials for classes {missing}")
    return y.astype(np.int64)


def margin(scores: np.ndarray) -> np.ndarray:
    """Top score minus runner-up, per window: ``(..., n_classes) -> (...)``."""
    s = np.sort(scores, axis=-1)
    return s[..., -1] - s[..., -2]
