"""Cross-validated accuracy, by window length, of the decoders a calibration trains.

A calibration session has one block of trials, so the bench's
leave-one-block-out (:mod:`telegrasp.commander.decoding.bench`) does not apply:
here the folds are *stratified* k-fold over the session's trials, each block's
trials dealt to the folds in session order, so every fold holds each block
about equally often and every training part holds every block.  As in the
bench, each decoder is fitted on the training folds' whole gaze windows (as a
calibration records them) and asked about every window length of the held-out
fold (its first ``w`` seconds).  Rest trials are never scored; decoders that
learn from them (DSF) get them all as "no block" examples.

Standard CCA learns nothing, so its accuracy (the reference) is over every
trial.  Every training part must hold at least two trials of each block (the
spatial filters need a within-block spread), so with fewer than three trials
of some block the calibrated decoders are reported as skipped, with the
reason; so is a decoder whose fit fails on the data (a singular scatter).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
from telegrasp.commander.decoding.registry import make_decoder

#: The decoders a calibration trains (registry names), and the reference.
CALIBRATED = ("cca_weighted", "trca", "tdca", "dsf")
REFERENCE = "cca"
#: Trials of every block a session needs for cross-validation (2 in each training part).
MIN_PER_BLOCK = 3


def stratified_folds(y: np.ndarray, k: int) -> np.ndarray:
    """The fold (0..k-1) of each trial: each class's trials dealt round-robin in order.

    Each class starts where the previous one stopped, so the folds' sizes differ
    by at most one.
    """
    y = np.asarray(y)
    folds = np.empty(len(y), np.int64)
    start = 0
    for c in np.unique(y):
        idx = np.flatnonzero(y == c)
        folds[idx] = (start + np.arange(len(idx))) % k
        start = (start + len(idx)) % k
    return folds


def cross_validate(X: np.ndarray, y: np.ndarray, freqs: np.ndarray, rate: float,
                   windows: Iterable[float], decoders: Iterable[str] = CALIBRATED,
                   k: int = 5, X_rest: np.ndarray | None = None) -> dict[str, Any]:
    """Accuracy by window of standard CCA and of each calibrated decoder, cross-validated.

    Parameters
    ----------
    X : (n, C, N) gaze windows from onset + latency; y : (n,) blocks 0..K-1
    freqs : (K,) Hz; rate : Hz of ``X``
    windows : lengths, s (those longer than the windows are left out)
    decoders : registry names of calibrated decoders
    k : folds at most (fewer when some block has fewer trials)
    X_rest : rest trials (looking at no block), for the decoders that use them

    Returns
    -------
    dict
        ``scheme`` (in words), ``folds`` (0 when none could be trained),
        ``decoders`` ``{name: {"1.0": accuracy}}`` and ``skipped`` ``{name: reason}``.
    """
    y = np.asarray(y, np.int64)
    freqs = np.asarray(freqs, np.float64)
    K = len(freqs)
    wins = [w for w in windows if int(round(w * rate)) <= X.shape[2]]
    counts = np.bincount(y, minlength=K)
    fewest = int(counts.min()) if len(y) else 0
    folds_n = int(min(k, fewest)) if fewest >= MIN_PER_BLOCK else 0
    reference = f"{REFERENCE} needs no training and is scored on every trial"
    scheme = (f"stratified {folds_n}-fold over the session's trials (each block's trials "
              "dealt to the folds in order); fitted on the training folds' whole windows, "
              f"scored on the held-out fold's first w seconds; {reference}"
              if folds_n else f"none (too few trials of some block); {reference}")
    out: dict[str, Any] = {"scheme": scheme, "folds": folds_n, "decoders": {}, "skipped": {}}
    ref = make_decoder(REFERENCE, freqs, rate)
    out["decoders"][REFERENCE] = {
        f"{w:.1f}": float(np.mean(ref.predict(X[:, :, :int(round(w * rate))]) == y))
        for w in wins}
    names = [d for d in decoders if d != REFERENCE]
    if not folds_n:
        block = int(np.argmin(counts)) + 1
        for name in names:
            out["skipped"][name] = (f"block {block} has {fewest} trial(s): cross-validation "
                                    f"needs at least {MIN_PER_BLOCK} of every block")
        return out
    fold = stratified_folds(y, folds_n)
    rest = None if X_rest is None or len(X_rest) == 0 else X_rest
    for name in names:
        try:
            pred = _held_out(name, X, y, fold, folds_n, freqs, rate, wins, rest)
        except (np.linalg.LinAlgError, ValueError) as exc:
            out["skipped"][name] = f"could not be fitted on these trials: {exc}"
            continue
        out["decoders"][name] = {f"{w:.1f}": float(np.mean(pred[w] == y)) for w in wins}
    return out


def _held_out(name: str, X: np.ndarray, y: np.ndarray, fold: np.ndarray, n_folds: int,
              freqs: np.ndarray, rate: float, wins: list[float], rest: np.ndarray | None
              ) -> dict[float, np.ndarray]:
    """Each trial's prediction by decoder ``name`` fitted without its fold, per window."""
    pred = {w: np.empty(len(y), np.int64) for w in wins}
    for f in range(n_folds):
        tr, te = fold != f, fold == f
        dec = make_decoder(name, freqs, rate)
        if getattr(dec, "uses_rest", False) and rest is not None:
            dec.fit(X[tr], y[tr], rest)
        else:
            dec.fit(X[tr], y[tr])
        for w in wins:
            pred[w][te] = dec.predict(X[te][:, :, :int(round(w * rate))])
    return pred
