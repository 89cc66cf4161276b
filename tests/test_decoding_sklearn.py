"""Every decoder is a scikit-learn classifier: its estimator API, cross_val_score on phase-locked
virtual subjects, a subset of sklearn's estimator checks, and (slow) TRCA/TDCA against the
reference implementations meegkit and metabci."""

from __future__ import annotations

import importlib.util
import pickle
from functools import lru_cache

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.model_selection import StratifiedKFold, cross_val_score
from sklearn.utils import estimator_checks as checks
from telegrasp.commander.decoding.base import NotFittedError
from telegrasp.commander.decoding.registry import DECODERS, decoder_class, make_decoder
from telegrasp.commander.signal.config import FilterConfig
from telegrasp.commander.signal.filters import filter_epochs

FREQS = np.array([5.0, 6.0, 7.0, 8.0, 9.0, 11.0])
RATE = 250.0


@lru_cache(maxsize=1)
def subject() -> dict:
    """One phase-locked virtual subject of the paper preset (6 blocks x 12 target trials)."""
    from telegrasp.commander.virtual.config import PAPER, PopulationConfig
    from telegrasp.commander.virtual.dataset import simulate_subject

    return simulate_subject(PAPER, PopulationConfig(), 0, 0)


def windows(seconds: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Target windows ``(n, C, N)`` from the subject's ``window_start``, labels, freqs, rate."""
    d = subject()
    X, rate = filter_epochs(np.asarray(d["X"], float), FilterConfig(), float(d["sfreq"]))
    y = np.asarray(d["y"]).astype(int) - 1
    s0 = int(round((float(d["window_start"]) - float(d["tmin"])) * rate))
    X = X[y >= 0, :, s0:s0 + int(round(seconds * rate))]
    return X, y[y >= 0], np.asarray(d["freqs"], float)[1:], rate


@pytest.mark.parametrize("name", sorted(DECODERS))
def test_estimator_api(name: str) -> None:
    X, y, freqs, rate = windows(1.0)
    dec = make_decoder(name, freqs, rate)
    params = dec.get_params()
    assert params["freqs"] is freqs and params["rate"] == rate  # stored unchanged
    twin = clone(dec)
    assert twin.get_params().keys() == params.keys() and twin is not dec
    assert dec.fit(X, y) is dec
    np.testing.assert_array_equal(dec.classes_, np.arange(len(freqs)))
    s = dec.decision_function(X[:5])
    assert s.shape == (5, len(freqs))
    np.testing.assert_array_equal(dec.predict(X[:5]), np.argmax(s, axis=1))
    assert dec.score(X, y) == pytest.approx(np.mean(dec.predict(X) == y))  # accuracy
    again = pickle.loads(pickle.dumps(dec))
    np.testing.assert_allclose(again.decision_function(X[:5]), s)
    # fitting twice gives the same model (idempotent), and a clone fits to the same
    np.testing.assert_allclose(dec.fit(X, y).decision_function(X[:5]), s)
    np.testing.assert_allclose(clone(dec).fit(X, y).decision_function(X[:5]), s)
    if hasattr(dec, "predict_proba"):
        p = dec.predict_proba(X[:5])
        np.testing.assert_allclose(p.sum(1), 1.0)
        np.testing.assert_array_equal(np.argmax(p, 1), np.argmax(s, 1))


def test_set_params_changes_the_model_and_bad_params_fail_at_fit() -> None:
    X, y, freqs, rate = windows(1.0)
    cca = make_decoder("cca", freqs, rate)
    before = cca.decision_function(X[:3])
    assert cca.set_params(n_harmonics=1) is cca
    assert not np.allclose(cca.decision_function(X[:3]), before)
    bad = make_decoder("trca", [5.0, 200.0], rate)  # construction checks nothing (sklearn)
    with pytest.raises(ValueError, match="Nyquist"):
        bad.fit(X, np.minimum(y, 1))
    with pytest.raises(NotFittedError):
        make_decoder("tdca", freqs, rate).decision_function(X[:1])


@pytest.mark.parametrize("name", sorted(DECODERS))
def test_cross_val_score_on_phase_locked_virtual_subject(name: str) -> None:
    X, y, freqs, rate = windows(1.0)
    dec = make_decoder(name, freqs, rate)
    cv = StratifiedKFold(4, shuffle=True, random_state=0)
    acc = cross_val_score(dec, X, y, cv=cv, error_score="raise")
    assert acc.shape == (4,) and np.all((acc >= 0) & (acc <= 1))
    floor = {"trca": 0.7, "tdca": 0.7}.get(name, 1.5 / len(freqs))  # above chance (1/6)
    assert acc.mean() > floor, (name, acc)


# sklearn's checks that take an estimator and make no 2-D feature data of their own; the
# rest feed (n_samples, n_features) matrices, which a decoder of EEG windows refuses, and
# their substance (fit returns self, idempotent fit, pickling, clone, unfitted errors,
# decision/predict consistency) is tested above on windows
APPLICABLE = ("check_estimator_cloneable", "check_estimator_repr",
              "check_no_attributes_set_in_init", "check_get_params_invariance",
              "check_set_params", "check_mixin_order", "check_valid_tag_types",
              "check_estimator_tags_renamed", "check_do_not_raise_errors_in_init_or_set_params")


@pytest.mark.parametrize("name", sorted(DECODERS))
@pytest.mark.parametrize("check", APPLICABLE)
def test_sklearn_estimator_checks(name: str, check: str) -> None:
    est = decoder_class(name)(FREQS, RATE)
    getattr(checks, check)(type(est).__name__, est)


def _have(pkg: str) -> bool:
    return importlib.util.find_spec(pkg) is not None


@pytest.mark.slow
@pytest.mark.parametrize("ref,pkg", [("meegkit_trca", "meegkit"), ("metabci_tdca", "metabci")])
def test_trca_and_tdca_agree_with_reference_implementations(ref: str, pkg: str) -> None:
    """Leave-one-block-out at 0.5 / 1 / 2 s on one phase-locked virtual subject (72 target
    trials: one trial is 1.4 points).  Ours without the aligned-segment augmentation is the
    like-for-like comparison: within 2 points on average over the windows, 5 at each."""
    if not _have(pkg):
        pytest.skip(f"{pkg} is not installed (pip install 'telegrasp[reference]')")
    from telegrasp.commander.decoding.reference import compare

    try:
        res = compare(subject(), (0.5, 1.0, 2.0), refs=(ref,))
    except ModuleNotFoundError as exc:  # metabci imports packages it does not declare
        pytest.skip(f"{pkg} cannot be imported: {exc}")
    diffs = [100 * (v["ours_plain"] - v["reference"]) for v in res[ref].values()]
    assert abs(np.mean(diffs)) <= 2.0, res
    assert max(abs(d) for d in diffs) <= 5.0, res
