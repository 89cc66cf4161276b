"""``bench decode --train``: decoders trained on other people, tested on a new user.

For each subject of ``--dataset``: every calibrated decoder is trained on the people of
``--train`` (the subject itself left out when it is among them, so one folder for both
gives leave-one-subject-out) plus, with ``calibration_trials = K``, the subject's own
first ``K`` labelled trials of each class, weighted as much as one training person.
With recentring (default) each person is recentred by their own mean covariance and the
tested subject causally, trial by trial in recorded order, by what they have shown so
far (:mod:`telegrasp.commander.decoding.transfer`); without it the trials are pooled as
they are.  Decoders that need no training (CCA, FBCCA) are scored as they are.  Every
decoder is scored on the same trials: the subject's labelled trials less the ``K``
per class it was given.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from telegrasp.commander.decoding.registry import make_decoder
from telegrasp.commander.decoding.transfer import RecentredDecoder, new_user_scores
from telegrasp.commander.eeg.base import SourceError
from telegrasp.commander.signal.config import FilterConfig
from telegrasp.commander.signal.filters import filter_epochs


def person_windows(data: dict[str, Any], filters: FilterConfig, start_s: float | None,
                   length_s: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """One person's filtered windows, every trial in recorded order: ``(n, C, N)`` float32,
    their classes (-1 rest), the rate after filtering and the window start used (s after
    the file's t = 0; default the file's ``window_start``, else 1 s).

    Raises
    ------
    SourceError
        When the window does not fit the file's epochs.
    """
    if start_s is None:
        start_s = float(data["window_start"]) if "window_start" in data else 1.0
    X, rate = filter_epochs(np.asarray(data["X"], np.float64), filters, float(data["sfreq"]))
    tmin = float(data["tmin"])
    s0 = int(round((start_s - tmin) * rate))
    n = int(round(length_s * rate))
    if s0 < 0 or s0 + n > X.shape[2]:
        raise SourceError(f"a {length_s:g} s window from {start_s:g} s does not fit epochs of "
                          f"{tmin:g} to {X.shape[2] / rate + tmin:.2f} s")
    y = np.asarray(data["y"]).astype(np.int64) - 1
    return X[:, :, s0:s0 + n].astype(np.float32), y, rate, float(start_s)


def first_per_class(y: np.ndarray, k: int, n_classes: int) -> np.ndarray:
    """Boolean mask of the first ``k`` trials of each class (in recorded order).

    Raises
    ------
    ValueError
        When a class has fewer than ``k + 1`` trials (nothing would be left to test).
    """
    mask = np.zeros(len(y), bool)
    for c in range(n_classes):
        idx = np.nonzero(y == c)[0]
        if len(idx) <= k:
            raise ValueError(f"class {c} has {len(idx)} trials; --calibration-trials {k} "
                             "would leave none to test")
        mask[idx[:k]] = True
    return mask


def evaluate_transfer(train: list[tuple[str, dict[str, Any]]], data: dict[str, Any],
                      decoders: list[str], windows: list[float], start_s: float | None,
                      gaze_shift_s: float, calibration_trials: int = 0, recentre: bool = True,
                      filters: FilterConfig | None = None) -> dict[str, Any]:
    """Benchmark one new user ``data`` with decoders trained on the people ``train``.

    Returns
    -------
    dict with ``decoders`` ``{name: {"1.0": {accuracy, itr_bpm, decision_ms}}}``,
    ``train`` (the people trained on), ``n_test_trials``, and empty ``dynamic`` and
    ``no_control`` (not measured across people).

    Raises
    ------
    SourceError
        When the training people's channels or frequencies differ from the subject's, or
        there is no training person.
    """
    from telegrasp.commander.decoding.bench import _decision_ms, itr_bpm

    filters = filters or FilterConfig()
    length = max(windows)
    W, y_all, rate, _ = person_windows(data, filters, start_s, length)
    freqs = np.asarray(data["freqs"], np.float64)[1:]
    n_cls = len(freqs)
    ch = [str(c) for c in data["ch_names"]]
    people = list(train)
    if not people:
        raise SourceError("no training person (the subject was the only one in --train)")
    Xs, ys, gs, Rs, rgs = [], [], [], [], []
    for i, (p, d) in enumerate(people):
        f = np.asarray(d["freqs"], np.float64)[1:]
        if [str(c) for c in d["ch_names"]] != ch or len(f) != n_cls or not np.allclose(f, freqs):
            raise SourceError(f"{p} (--train) has channels {[str(c) for c in d['ch_names']]} "
                              f"and frequencies {f.tolist()} Hz, the subject {ch} and "
                              f"{freqs.tolist()} Hz")
        Wp, yp, _, _ = person_windows(d, filters, start_s, length)
        Xs.append(Wp[yp >= 0])
        ys.append(yp[yp >= 0])
        gs.append(np.full(int((yp >= 0).sum()), i))
        Rs.append(Wp[yp < 0])
        rgs.append(np.full(int((yp < 0).sum()), i))
    target = y_all >= 0
    calib = np.zeros(len(y_all), bool)
    K = int(calibration_trials)
    test = target.copy()
    if K:
        calib[np.nonzero(target)[0][first_per_class(y_all[target], K, n_cls)]] = True
        # copied to weigh as one training person (TRCA would take the copies' noise for
        # signal; the benchmark's figures are DSF's)
        rep = max(1, int(round(np.mean([len(v) for v in ys]) / (K * n_cls))))
        Xs += [W[calib]] * rep
        ys += [y_all[calib]] * rep
        gs += [np.full(int(calib.sum()), len(people))] * rep
        # scored: the trials after the last calibration trial (none learned from later ones)
        test[:np.nonzero(calib)[0].max() + 1] = False
        if not test.any():
            raise ValueError(f"--calibration-trials {K} leaves no labelled trial after them "
                             "to test")
    X, y, g = (np.concatenate(Xs).astype(np.float64), np.concatenate(ys),
               np.concatenate(gs))
    R, rg = np.concatenate(Rs).astype(np.float64), np.concatenate(rgs)
    Wf = W.astype(np.float64)
    steps = [int(round(w * rate)) for w in windows]
    out: dict[str, Any] = {"decoders": {}, "dynamic": {}, "no_control": {}, "skipped": {},
                           "train": [p for p, _ in people], "n_test_trials": int(test.sum())}
    for dname in decoders:
        dec = make_decoder(dname, freqs, rate)
        if dec.calibrated and recentre:
            dec = RecentredDecoder(freqs, rate, base=dname).fit(X, y, R, groups=g,
                                                                 rest_groups=rg)
            scores = new_user_scores(dec, Wf, steps, scored=test)
        else:
            if dec.calibrated and dec.uses_rest:
                dec.fit(X, y, R)
            elif dec.calibrated:
                dec.fit(X, y)
            scores = [dec.decision_function(Wf[test][:, :, :n]) for n in steps]
            scores = [_spread(s, test) for s in scores]
        res = {}
        for w, n, s in zip(windows, steps, scores, strict=True):
            acc = float(np.mean(np.argmax(s[test], 1) == y_all[test]))
            res[f"{w:.1f}"] = {"accuracy": acc, "itr_bpm": itr_bpm(acc, n_cls, w + gaze_shift_s),
                               "decision_ms": _decision_ms(dec, Wf[test][:, :, :n])}
        out["decoders"][dname] = res
    return out


def _spread(s: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Scores of the ``rows`` trials placed in a full-length array (NaN elsewhere)."""
    full = np.full((len(rows), s.shape[1]), np.nan)
    full[rows] = s
    return full


def bench_transfer_subject(ref: dict[str, Any], train: list[tuple[str, dict[str, Any]]],
                           names: list[str], windows: list[float], start: float | None,
                           gaze_shift: float, calibration_trials: int,
                           recentre: bool) -> dict[str, Any]:
    """One unit of ``bench decode --train``: load the subject and the training people (the
    subject itself left out, by path and by file name, so a copy of it is too) and
    :func:`evaluate_transfer`; its result plus ``n_classes``."""
    from telegrasp.commander.decoding.bench import load_subject

    data = load_subject(ref)
    own = Path(ref["file"]).name if "file" in ref else None
    people = [(p, load_subject(r)) for p, r in train if r != ref and p != own]
    out = evaluate_transfer(people, data, names, windows, start, gaze_shift,
                            calibration_trials, recentre)
    out["n_classes"] = len(np.asarray(data["freqs"])) - 1
    return out
