"""Decoders on ground-truth signals: CCA (Eqs. 1–3), weights (Eqs. 4–6), FBCCA, TRCA, TDCA,
DSF, dynamic stopping and no control."""

from __future__ import annotations

import numpy as np
import pytest
from telegrasp.commander.decoding.base import NotFittedError, Outcome, margin
from telegrasp.commander.decoding.cca import (
    CCADecoder,
    FBCCADecoder,
    WeightedCCADecoder,
    cca_correlations,
    correlation_weights,
    references,
)
from telegrasp.commander.decoding.registry import DECODERS, make_decoder
from telegrasp.commander.decoding.stopping import (
    DynamicStopper,
    StoppingRule,
    learn_margins,
    learn_no_control,
)

FREQS = np.array([5.0, 6.0, 7.0, 8.0, 9.0, 11.0])
RATE = 250.0


def trials(n_per_class: int, seconds: float, snr: float, phase_locked: bool,
           seed: int = 0, n_ch: int = 9):
    """SSVEP-like trials: harmonics with a spatial pattern over spatially correlated noise
    (a strong common component, as volume conduction gives real EEG)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * RATE)) / RATE
    pattern = np.random.default_rng(99).uniform(-0.5, 1.0, (3, n_ch))
    common = 3.0 * np.random.default_rng(98).uniform(0.5, 1.0, (n_ch, 1))
    X, y = [], []
    for k, f in enumerate(FREQS):
        for _ in range(n_per_class):
            ph = 0.3 * k if phase_locked else rng.uniform(0, 2 * np.pi)
            s = sum(0.6 ** h * np.sin(2 * np.pi * (h + 1) * f * t + (h + 1) * ph)[None]
                    * pattern[h][:, None] for h in range(3))
            noise = rng.standard_normal((n_ch, t.size)) + common * rng.standard_normal(t.size)
            X.append(snr * s + noise)
            y.append(k)
    return np.array(X), np.array(y)


def test_references_are_eq1() -> None:
    r = references(FREQS, RATE, 1000, 5)
    assert r.shape == (6, 10, 1000)
    t = np.arange(1, 1001) / RATE
    np.testing.assert_allclose(r[2, 4], np.sin(2 * np.pi * 3 * 7.0 * t))
    np.testing.assert_allclose(r[2, 5], np.cos(2 * np.pi * 3 * 7.0 * t))


def test_cca_correlation_matches_direct_solution() -> None:
    X, _ = trials(1, 2.0, 0.3, False, seed=1)
    rho = cca_correlations(X[:2], FREQS, RATE, 5)
    assert rho.shape == (2, 6) and np.all((rho >= 0) & (rho <= 1))
    # direct generalised eigenproblem for one window / frequency
    x = X[0] - X[0].mean(1, keepdims=True)
    yref = references(FREQS[:1], RATE, x.shape[1], 5)[0]
    yref = yref - yref.mean(1, keepdims=True)
    cxx, cyy, cxy = x @ x.T, yref @ yref.T, x @ yref.T
    m = np.linalg.solve(cxx, cxy) @ np.linalg.solve(cyy, cxy.T)
    assert rho[0, 0] == pytest.approx(np.sqrt(np.max(np.linalg.eigvals(m).real)), rel=1e-6)


def test_cca_and_fbcca_find_the_frequency_without_calibration() -> None:
    X, y = trials(4, 2.0, 0.6, phase_locked=False)
    for dec in (CCADecoder(FREQS, RATE), FBCCADecoder(FREQS, RATE)):
        assert np.mean(dec.predict(X) == y) > 0.9
        single = dec.decision_function(X[0])
        np.testing.assert_allclose(single, dec.decision_function(X[:1])[0])


def test_eq5_weights() -> None:
    counts = np.array([15, 10, 10, 5, 10, 10])
    w = correlation_weights(counts, 10)
    assert np.linalg.norm(w) == pytest.approx(np.sqrt(6))  # same norm as all ones
    assert w[0] < w[1] < w[3]  # over-detected block down, under-detected up
    np.testing.assert_allclose(w / w[1], 10 / np.maximum(counts, 0.5))
    assert np.all(np.isfinite(correlation_weights(np.array([0, 12, 12, 12, 12, 12]), 10)))
    np.testing.assert_allclose(correlation_weights(np.full(6, 10), 10), np.ones(6))


def test_eq5_weights_are_exact_for_balanced_targets() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        n = rng.integers(1, 30, 6).astype(float)
        n_t = 10.0
        eq5 = np.sqrt(6) / (n_t * np.sqrt(np.sum(1 / n**2))) * (1 / (n / n_t))  # the paper's
        np.testing.assert_allclose(correlation_weights(n, n_t), eq5, rtol=1e-12)
        np.testing.assert_allclose(correlation_weights(n, np.full(6, n_t)), eq5, rtol=1e-12)


def test_weights_use_each_blocks_own_target_count_when_unbalanced() -> None:
    # Block 1 was the target 20 times, the others 10, and CCA chose each block exactly as
    # often as it was the target: nothing to correct. With the mean target count (11.7) the
    # weights halved block 1 against the others.
    n_t = np.array([20, 10, 10, 10, 10, 10])
    np.testing.assert_allclose(correlation_weights(n_t, n_t), np.ones(6))
    with pytest.raises(ValueError, match="target at least once"):
        correlation_weights(n_t, np.array([20, 10, 10, 10, 10, 0]))
    X, y = trials(10, 1.0, 3.0, phase_locked=False, seed=5)
    X, y = np.concatenate([X, X[y == 0]]), np.concatenate([y, y[y == 0]])  # 20, 10, ..., 10
    dec = WeightedCCADecoder(FREQS, RATE).fit(X, y)
    assert np.array_equal(dec.counts_, np.bincount(y))  # perfectly decodable
    np.testing.assert_allclose(dec.weights_, np.ones(6))


def test_weighted_cca_corrects_a_biased_block() -> None:
    X, y = trials(10, 1.0, 0.15, phase_locked=False, seed=3)
    # a 5 Hz artefact on every trial makes plain CCA over-detect block 1
    t = np.arange(X.shape[2]) / RATE
    X = X + 0.5 * np.sin(2 * np.pi * 5.0 * t)[None, None]
    plain = CCADecoder(FREQS, RATE)
    wcca = WeightedCCADecoder(FREQS, RATE).fit(X, y)
    assert wcca.counts_[0] > 10
    assert wcca.weights_[0] < 1.0
    assert np.sum(wcca.predict(X) == 0) < np.sum(plain.predict(X) == 0)


@pytest.mark.parametrize("name", ["trca", "tdca"])
def test_phase_locked_decoders_need_phase_locking(name: str) -> None:
    Xtr, ytr = trials(6, 1.0, 0.45, phase_locked=True, seed=4)
    Xte, yte = trials(4, 1.0, 0.45, phase_locked=True, seed=5)
    dec = make_decoder(name, FREQS, RATE).fit(Xtr, ytr)
    cca = np.mean(CCADecoder(FREQS, RATE).predict(Xte) == yte)
    acc = np.mean(dec.predict(Xte) == yte)
    assert acc > 0.85 and acc > cca
    Xf, yf = trials(6, 1.0, 0.45, phase_locked=False, seed=6)
    Xg, yg = trials(4, 1.0, 0.45, phase_locked=False, seed=7)
    free = make_decoder(name, FREQS, RATE).fit(Xf, yf)
    assert np.mean(free.predict(Xg) == yg) < 0.45  # chance is 1/6


def test_dsf_is_phase_independent_and_beats_cca_on_free_running_trials() -> None:
    Xtr, ytr = trials(6, 1.0, 0.45, phase_locked=False, seed=8)
    Xte, yte = trials(6, 1.0, 0.45, phase_locked=False, seed=9)
    dsf = make_decoder("dsf", FREQS, RATE).fit(Xtr, ytr)
    acc = np.mean(dsf.predict(Xte) == yte)
    assert acc >= np.mean(CCADecoder(FREQS, RATE).predict(Xte) == yte)
    assert acc > 0.75


def test_calibrated_decoders_refit_per_window_length_and_refuse_unfitted() -> None:
    dec = make_decoder("trca", FREQS, RATE)
    with pytest.raises(NotFittedError):
        dec.decision_function(np.zeros((9, 250)))
    X, y = trials(3, 2.0, 0.3, phase_locked=True)
    dec.fit(X, y)
    assert dec.decision_function(X[:2, :, :125]).shape == (2, 6)
    assert dec.decision_function(X[:2]).shape == (2, 6)
    with pytest.raises(ValueError, match="longer than the training"):
        dec.decision_function(np.zeros((9, 1000)))
    with pytest.raises(ValueError, match="no training trials for classes"):
        make_decoder("tdca", FREQS, RATE).fit(X[y < 5], y[y < 5])


def test_registry() -> None:
    assert {"cca", "cca_weighted", "fbcca", "trca", "tdca", "dsf"} <= set(DECODERS)
    with pytest.raises(KeyError, match="unknown decoder 'x'"):
        make_decoder("x", FREQS, RATE)


def test_dynamic_stopping_decides_early_on_clear_evidence() -> None:
    X, y = trials(6, 3.0, 0.45, phase_locked=False, seed=10)
    cca = CCADecoder(FREQS, RATE)
    steps = (0.5, 1.0, 2.0, 3.0)
    scores = [cca.decision_function(X[:, :, :int(s * RATE)]) for s in steps]
    rule = StoppingRule(steps, learn_margins(scores, y, 0.9))
    stopper = DynamicStopper(cca, rule)
    choice, when = stopper.simulate(X)
    assert np.mean(choice == y) > 0.8
    assert np.mean(when) < 3.0  # earlier than the maximum on average
    d = stopper.decide(X[0][:, :50])
    assert d.outcome is Outcome.UNDECIDED
    d = stopper.decide(X[0])
    assert d.outcome is Outcome.BLOCK and d.block is not None


def test_a_margin_needs_more_than_a_lucky_handful_of_right_decisions() -> None:
    """Five right decisions at the top margins are no evidence of 95 % precision (the point
    estimate, 5/5, took them for it); sixty are."""
    rng = np.random.default_rng(0)

    def scores(n_right: int, n_wrong: int) -> tuple[np.ndarray, np.ndarray]:
        m = np.concatenate([np.linspace(3, 2, n_right), np.linspace(1, 0.1, n_wrong)])
        s = np.zeros((len(m), 3))
        s[:, 0] = m  # class 0 on top by the margin
        y = np.concatenate([np.zeros(n_right, int), rng.integers(1, 3, n_wrong)])
        return s, y

    s, y = scores(5, 20)
    assert np.isfinite(learn_margins([s], y, 0.95, z=0.0)[0])
    assert learn_margins([s], y, 0.95)[0] == np.inf
    s, y = scores(60, 20)
    assert 1.0 <= learn_margins([s], y, 0.95)[0] <= 2.0  # all sixty, at most one wrong


def test_a_final_margin_sends_nothing_when_the_longest_window_is_unsure() -> None:
    X, y = trials(6, 2.0, 0.25, phase_locked=False, seed=12)
    cca = CCADecoder(FREQS, RATE)
    steps = (1.0, 2.0)
    m = margin(cca.decision_function(X))
    cut = float(np.median(m))
    rule = StoppingRule(steps, (np.inf, np.inf), final_margin=cut)
    stopper = DynamicStopper(cca, rule)
    choice, _ = stopper.simulate(X)
    assert ((choice == -1) == (m < cut)).all()  # unsure: no control, nothing sent
    d = stopper.decide(X[int(np.argmin(m))])
    assert d.outcome is Outcome.NO_CONTROL and "not sure enough" in d.reason
    d = stopper.decide(X[int(np.argmax(m))])
    assert d.outcome is Outcome.BLOCK


def test_no_control_when_looking_at_no_block() -> None:
    X, y = trials(4, 2.0, 0.6, phase_locked=False, seed=11)
    rest, _ = trials(4, 2.0, 0.0, phase_locked=False, seed=12)  # looking at no block
    cca = CCADecoder(FREQS, RATE)
    thr = learn_no_control(cca.decision_function(rest), rest_pass=0.1)
    stopper = DynamicStopper(cca, StoppingRule((2.0,), (np.inf,), thr))
    more_rest, _ = trials(4, 2.0, 0.0, phase_locked=False, seed=13)
    refused = [stopper.decide(r).outcome is Outcome.NO_CONTROL for r in more_rest]
    assert np.mean(refused) > 0.7
    accepted = [stopper.decide(x).outcome is Outcome.BLOCK for x in X]
    assert np.mean(accepted) > 0.9
