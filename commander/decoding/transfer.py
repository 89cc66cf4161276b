"""Decoders trained on other people: recentring (Euclidean alignment) of each person's EEG.

A calibrated decoder learns spatial filters and feature distributions that belong to
one head: the same filters on another person's EEG see other channel gains, another
noise covariance, another alpha.  Recentring (He & Wu 2019, "Euclidean alignment"; the
Riemannian form is Zanini et al. 2018) maps each person's EEG so that its mean spatial
covariance is the identity: ``x -> R^(-1/2) x`` with ``R`` that person's mean
covariance.  It needs no labels, so a new user's ``R`` can be estimated from their own
EEG as it comes.

:class:`RecentredDecoder` wraps any registered decoder:

- ``fit(X, y, X_rest, groups)`` recentres each training person (``groups`` names
  whose trial is whose) by the mean covariance of all their trials, then fits the
  decoder on the pooled, recentred trials;
- ``decision_function(X)`` recentres each window by the new user's reference: the
  windows passed to :meth:`~RecentredDecoder.observe` so far plus the window itself,
  shrunk towards a scaled identity while there is little of it (``prior_s``).  Nothing
  from later windows is used: it is causal, as the live path needs.  The dynamic
  stopper observes every trial's window once the trial is decided.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import linalg
from telegrasp.commander.decoding.base import Decoder, NotFittedError, as_batch, check_labels
from telegrasp.commander.decoding.registry import make_decoder


def scatter(X: np.ndarray) -> tuple[np.ndarray, int]:
    """Summed outer products of the centred windows ``X (n, C, N)`` and their sample count."""
    Xc = X - X.mean(axis=-1, keepdims=True)
    return np.einsum("tcn,tdn->cd", Xc, Xc), int(X.shape[0] * X.shape[2])


def whitener(S: np.ndarray, n: int, prior_n: float = 0.0) -> np.ndarray:
    """``R^(-1/2)`` of the covariance ``R = S / n``, shrunk towards ``tr(R)/C I`` with the
    weight of ``prior_n`` samples (so a short stretch of EEG cannot make it singular)."""
    R = S / max(n, 1)
    C = len(R)
    R = (n * R + prior_n * np.trace(R) / C * np.eye(C)) / (n + prior_n)
    w, v = linalg.eigh(R)
    w = np.maximum(w, w.max() * 1e-12)
    return (v * w ** -0.5) @ v.T


def recentre(X: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``M x`` for every window of ``X (n, C, N)``."""
    return np.einsum("cd,tdn->tcn", M, X)


class RecentredDecoder(Decoder):
    """A decoder trained on other people, recentred per person (see the module docs).

    Parameters
    ----------
    base : the registry name of the decoder trained on the recentred trials
    prior_s : seconds of EEG the new user's reference is shrunk with (towards a scaled
        identity) while it holds little of their EEG

    Attributes (after :meth:`fit`)
    ------------------------------
    decoder_ : the fitted base decoder
    groups_ : the training persons' names, in order of first appearance
    """

    name = "recentred"
    calibrated = True

    def __init__(self, freqs: Any, rate: float, base: str = "dsf", prior_s: float = 4.0) -> None:
        super().__init__(freqs, rate)
        self.base = base
        self.prior_s = prior_s

    def _inner(self) -> Decoder:
        """The fitted base decoder, else a fresh one of ``base`` (for its class traits)."""
        fitted = getattr(self, "decoder_", None)
        return fitted if fitted is not None else make_decoder(self.base, self.freqs, self.rate)

    @property
    def phase_locked(self) -> bool:  # type: ignore[override]
        return bool(self._inner().phase_locked)

    @property
    def uses_rest(self) -> bool:  # type: ignore[override]
        return bool(self._inner().uses_rest)

    def fit(self, X: np.ndarray, y: np.ndarray, X_rest: np.ndarray | None = None,
            groups: Any = None, rest_groups: Any = None) -> RecentredDecoder:
        """Fit on the labelled trials of several people.

        Parameters
        ----------
        X, y : trials ``(n, C, N)`` and their classes
        X_rest : optional rest trials (looking at no block), for bases that use them
        groups : ``(n,)`` whose trial each one is (default: all one person's)
        rest_groups : ``(m,)`` whose rest trial each one is (default: all one person's)

        Each person is recentred by the mean covariance of all their trials, rest
        included; the user's reference starts empty.
        """
        Xb, _ = as_batch(X)
        y = check_labels(y, self.n_classes, len(Xb))
        g = np.zeros(len(Xb), int) if groups is None else np.asarray(groups)
        if g.shape != (len(Xb),):
            raise ValueError(f"groups has shape {g.shape}, expected ({len(Xb)},)")
        R = None if X_rest is None or len(X_rest) == 0 else as_batch(X_rest)[0]
        if R is not None:
            rg = np.full(len(R), g[0]) if rest_groups is None else np.asarray(rest_groups)
            if rg.shape != (len(R),):
                raise ValueError(f"rest_groups has shape {rg.shape}, expected ({len(R)},)")
        Xa = np.empty_like(Xb)
        Ra = None if R is None else np.empty_like(R)
        for person in dict.fromkeys(g.tolist()):
            sel = g == person
            S, n = scatter(Xb[sel])
            if R is not None:
                S2, n2 = scatter(R[rg == person])
                S, n = S + S2, n + n2
            M = whitener(S, n)
            Xa[sel] = recentre(Xb[sel], M)
            if R is not None and Ra is not None:
                Ra[rg == person] = recentre(R[rg == person], M)
        dec = make_decoder(self.base, self.freqs, self.rate)
        if dec.uses_rest and Ra is not None:
            dec.fit(Xa, y, Ra)
        else:
            dec.fit(Xa, y)
        self.decoder_ = dec
        self.groups_ = list(dict.fromkeys(g.tolist()))
        self.classes_ = np.arange(self.n_classes)
        self.reset_user()
        return self

    def reset_user(self) -> None:
        """Forget the user's reference (a new user, or a new session)."""
        self._S: np.ndarray | None = None
        self._n = 0

    def observe(self, X: np.ndarray) -> None:
        """Add the user's windows ``X (C, N)`` or ``(n, C, N)`` to their reference (no
        labels needed)."""
        if not hasattr(self, "decoder_"):
            raise NotFittedError(f"{self.name} must be fitted before it observes a user")
        Xb, _ = as_batch(X)
        S, n = scatter(Xb)
        self._S = S if self._S is None else self._S + S
        self._n += n

    @property
    def observed_s(self) -> float:
        """Seconds of the user's EEG in their reference."""
        return self._n / float(self.rate)

    def decision_function(self, X: np.ndarray) -> np.ndarray:
        """Scores of each window, recentred by the user's reference plus the window itself.

        Raises
        ------
        NotFittedError
            Before :meth:`fit`.
        """
        if not hasattr(self, "decoder_"):
            raise NotFittedError(f"{self.name} must be fitted on other people's trials first")
        Xb, single = as_batch(X)
        prior = float(self.prior_s) * float(self.rate)
        out = np.empty((len(Xb), self.n_classes))
        for i, x in enumerate(Xb):
            S, n = scatter(x[None])
            if self._S is not None:
                S, n = S + self._S, n + self._n
            out[i] = self.decoder_.decision_function(recentre(x[None], whitener(S, n, prior)))[0]
        return out[0] if single else out


def new_user_scores(decoder: RecentredDecoder, X: np.ndarray, steps_n: list[int],
                    scored: np.ndarray | None = None) -> list[np.ndarray]:
    """Scores ``(n, n_classes)`` at each window length of ``steps_n`` for the trials
    ``X (n, C, N)`` of one new user, in order, as a live decoder with windows of that
    length sees them: each trial recentred by the windows of the trials before it plus
    itself, and its window observed once scored (a live session observes the window
    each trial was decided on, nothing after it).  ``scored`` (bool, ``(n,)``) limits
    which trials are scored (the others, e.g. rest trials, are only observed); unscored
    rows are NaN."""
    scored = np.ones(len(X), bool) if scored is None else np.asarray(scored, bool)
    out = [np.full((len(X), decoder.n_classes), np.nan) for _ in steps_n]
    for k, n in enumerate(steps_n):
        decoder.reset_user()
        for i, x in enumerate(X):
            if scored[i]:
                out[k][i] = decoder.decision_function(x[:, :n])
            decoder.observe(x[:, :n])
    decoder.reset_user()
    return out


def held_out_person_scores(base: str, freqs: Any, rate: float, X: np.ndarray, y: np.ndarray,
                           groups: np.ndarray, steps_n: list[int],
                           X_rest: np.ndarray | None = None,
                           rest_groups: np.ndarray | None = None) -> list[np.ndarray]:
    """Leave-one-person-out scores at each window length: each person's trials scored (as
    :func:`new_user_scores`) by a decoder trained on everyone else."""
    out = [np.empty((len(X), np.size(freqs))) for _ in steps_n]
    for person in np.unique(groups):
        tr, te = groups != person, groups == person
        rest_kw: dict[str, Any] = {}
        if X_rest is not None and rest_groups is not None and len(X_rest):
            keep = rest_groups != person
            rest_kw = {"X_rest": X_rest[keep], "rest_groups": rest_groups[keep]}
        d = RecentredDecoder(freqs, rate, base=base).fit(X[tr], y[tr], groups=groups[tr],
                                                         **rest_kw)
        for k, s in enumerate(new_user_scores(d, X[te], steps_n)):
            out[k][te] = s
    return out
