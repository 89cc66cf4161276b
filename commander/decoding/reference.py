"""TRCA and TDCA against reference implementations: meegkit's TRCA, metabci's FBTDCA.

Both are optional (the ``reference`` extra).  Each subject is prepared as
``bench decode`` prepares it (the live path's causal filters, windows from the
file's ``window_start``, rest trials left out) and split leave-one-block-out
over its ``session`` index; for every window length, each implementation is
fitted on the training blocks' windows of that length and predicts the held-out
block.  The references get the same filter bank (our band edges, their own
filter design) and the same sub-band weights ``m^-1.25 + 0.25``; our decoders
are run as they are (``trca``, ``tdca``, which also learn from phase-aligned
segments of longer trials) and without that augmentation (``*_plain``), the like
for like comparison.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
from telegrasp.commander.decoding.cca import band_weights, filter_bank, references
from telegrasp.commander.decoding.registry import make_decoder
from telegrasp.commander.signal.config import FilterConfig
from telegrasp.commander.signal.filters import filter_epochs

#: reference name -> (our decoder, the package it needs)
REFERENCES = {"meegkit_trca": ("trca", "meegkit"), "metabci_tdca": ("tdca", "metabci")}


def missing_packages() -> dict[str, str]:
    """``{reference: why it cannot run}`` for the references whose package is missing."""
    import importlib.util

    out = {}
    for ref, (_, pkg) in REFERENCES.items():
        if importlib.util.find_spec(pkg) is None:
            out[ref] = f"{pkg} is not installed (pip install 'telegrasp[reference]')"
    return out


def _bands(freqs: np.ndarray, rate: float, n_bands: int) -> list[tuple[float, float]]:
    """``(low, high)`` pass bands of our filter bank (see :func:`filter_bank`)."""
    top = min(90.0, 0.45 * rate)
    base = max(float(freqs.min()) - 2.0, 1.0)
    n = len(filter_bank(tuple(freqs.tolist()), rate, n_bands))
    return [(m * base, top) for m in range(1, n + 1)]


def _meegkit_trca(freqs: np.ndarray, rate: float, n_bands: int = 3) -> Any:
    from meegkit.trca import TRCA  # type: ignore[import-untyped]

    bank = [[(lo, hi), (max(lo - 2.0, 0.5), min(hi + 5.0, rate / 2 - 1.0))]
            for lo, hi in _bands(freqs, rate, n_bands)]
    trca = TRCA(rate, bank, ensemble=True, method="original")

    class _Adapter:  # meegkit's layout is (n_samples, n_channels, n_trials)
        def fit(self, X: np.ndarray, y: np.ndarray) -> _Adapter:
            trca.fit(np.transpose(X, (2, 1, 0)), y)
            return self

        def predict(self, X: np.ndarray) -> np.ndarray:
            return np.asarray(trca.predict(np.transpose(X, (2, 1, 0))))

    return _Adapter()


def _metabci_tdca(freqs: np.ndarray, rate: float, n_bands: int = 5, n_delays: int = 2,
                  n_components: int = 3, n_harmonics: int = 5) -> Any:
    from metabci.brainda.algorithms.decomposition import FBTDCA  # type: ignore[import-untyped]
    from metabci.brainda.algorithms.decomposition.base import generate_filterbank  # type: ignore[import-untyped]

    bands = _bands(freqs, rate, n_bands)
    bank = generate_filterbank(bands, [(max(lo - 2.0, 0.5), min(hi + 5.0, rate / 2 - 1.0))
                                       for lo, hi in bands], int(round(rate)))
    nh = max(1, min(n_harmonics, int(np.floor((rate / 2 - 1e-9) / freqs.max()))))
    pad = n_delays - 1
    model = FBTDCA(bank, pad, n_components=n_components,
                   filterweights=band_weights(len(bank)))

    class _Adapter:  # metabci takes windows ``pad`` samples longer than it decodes
        def fit(self, X: np.ndarray, y: np.ndarray) -> _Adapter:
            n = X.shape[2] - pad
            Yf = references(freqs, rate, n, nh)
            model.fit(X.copy(), y, Yf=Yf)
            return self

        def predict(self, X: np.ndarray) -> np.ndarray:
            return np.asarray(model.predict(X.copy()))

    return _Adapter()


def compare(data: dict[str, Any], windows: Iterable[float] = (0.5, 1.0, 2.0),
            refs: Iterable[str] = tuple(REFERENCES), start_s: float | None = None,
            progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Leave-one-block-out accuracy of each reference and of our decoder beside it.

    Parameters
    ----------
    data : npz contents of the SSVEP-Exo layout (``X, y, freqs, session, sfreq, tmin``)
    windows : window lengths, seconds
    refs : names from :data:`REFERENCES`

    Returns
    -------
    ``{reference: {"1.0": {reference, ours, ours_plain}}}`` accuracies (0..1), and
    ``skipped`` ``{reference: reason}``.
    """
    if start_s is None:
        start_s = float(data["window_start"]) if "window_start" in data else 1.0
    X, rate = filter_epochs(np.asarray(data["X"], np.float64), FilterConfig(),
                            float(data["sfreq"]))
    y_all = np.asarray(data["y"]).astype(np.int64) - 1
    target = y_all >= 0
    X, y = X[target], y_all[target]
    freqs = np.asarray(data["freqs"], np.float64)[1:]
    sess = np.asarray(data["session"])[target] if "session" in data else np.zeros(len(y), int)
    s0 = int(round((start_s - float(data["tmin"])) * rate))
    wins = list(windows)
    n_max = int(round(max(wins) * rate)) + 1  # metabci trains on one more sample
    if s0 + n_max > X.shape[2]:
        raise ValueError(f"window {max(wins)} s from {start_s} s does not fit the epochs")
    makers = {"meegkit_trca": _meegkit_trca, "metabci_tdca": _metabci_tdca}
    out: dict[str, Any] = {"skipped": {}}
    missing = missing_packages()
    for ref in refs:
        if ref in missing:
            out["skipped"][ref] = missing[ref]
            continue
        ours_name = REFERENCES[ref][0]
        res = {}
        for w in wins:
            n = int(round(w * rate))
            pred = {k: np.empty(len(y), np.int64) for k in ("reference", "ours", "ours_plain")}
            for b in np.unique(sess):
                tr, te = sess != b, sess == b
                Xtr, Xte = X[tr, :, s0:s0 + n], X[te, :, s0:s0 + n]
                extra = 1 if ref == "metabci_tdca" else 0
                # metabci wants the extra sample at test time too, and ignores it there
                r = makers[ref](freqs, rate).fit(X[tr, :, s0:s0 + n + extra], y[tr])
                pred["reference"][te] = r.predict(X[te, :, s0:s0 + n + extra])
                pred["ours"][te] = make_decoder(ours_name, freqs, rate).fit(
                    X[tr, :, s0:s0 + int(round(max(wins) * rate))], y[tr]).predict(Xte)
                plain = make_decoder(ours_name, freqs, rate)
                plain.augment = False  # type: ignore[attr-defined]
                pred["ours_plain"][te] = plain.fit(Xtr, y[tr]).predict(Xte)
            res[f"{w:.1f}"] = {k: float(np.mean(p == y)) for k, p in pred.items()}
            if progress:
                progress(f"{ref} {w:.1f} s: " + ", ".join(f"{k} {v:.3f}"
                                                          for k, v in res[f"{w:.1f}"].items()))
        out[ref] = res
    return out


def mean_comparison(per_subject: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean over subjects of :func:`compare`'s accuracies, with ``ours - reference`` in
    points (``diff_points``, ``diff_plain_points``)."""
    out: dict[str, Any] = {"skipped": per_subject[0]["skipped"] if per_subject else {}}
    for ref in REFERENCES:
        rows = [s[ref] for s in per_subject if ref in s]
        if not rows:
            continue
        res = {}
        for w in rows[0]:
            m = {k: float(np.mean([r[w][k] for r in rows])) for k in rows[0][w]}
            m["diff_points"] = 100 * (m["ours"] - m["reference"])
            m["diff_plain_points"] = 100 * (m["ours_plain"] - m["reference"])
            res[w] = m
        out[ref] = res
    return out
