"""Decoders trained on other people: recentring, causality, the pretrained file, the bench."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from telegrasp.commander import calibration as cal
from telegrasp.commander.decoding.base import Outcome
from telegrasp.commander.decoding.config import DecoderConfig, build_stopper
from telegrasp.commander.decoding.stopping import DynamicStopper, StoppingRule
from telegrasp.commander.decoding.transfer import (
    RecentredDecoder,
    new_user_scores,
    recentre,
    scatter,
    whitener,
)
from telegrasp.commander.virtual.config import PAPER, PopulationConfig
from telegrasp.commander.virtual.dataset import simulate_subject

RATE = 250.0
FREQS = (8.0, 10.0, 12.0)


def _people(n_people: int, n_per_class: int = 8, seed: int = 0, n_ch: int = 6,
            seconds: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Trials of ``n_people`` whose heads mix the same sources with their own gains: a
    free-phase SSVEP at the class frequency in one source, plus noise sources."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    t = np.arange(n) / RATE
    X, y, g = [], [], []
    for p in range(n_people):
        mix = rng.normal(size=(n_ch, n_ch)) * rng.uniform(0.2, 5.0, size=n_ch)[:, None]
        for k, f in enumerate(FREQS):
            for _ in range(n_per_class):
                src = rng.normal(size=(n_ch, n))
                src[0] += 0.6 * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
                X.append(mix @ src * 1e-6)
                y.append(k)
                g.append(p)
    return np.array(X), np.array(y), np.array(g)


def test_the_whitener_maps_the_mean_covariance_to_the_identity() -> None:
    X, _, g = _people(1)
    A = recentre(X, whitener(*scatter(X)))
    S, n = scatter(A)
    assert np.allclose(S / n, np.eye(X.shape[1]), atol=1e-8)


def test_a_new_users_scores_use_nothing_of_their_later_trials() -> None:
    X, y, g = _people(4, seed=1)
    dec = RecentredDecoder(FREQS, RATE, base="dsf").fit(X[g < 3], y[g < 3], groups=g[g < 3])
    user = X[g == 3]
    a = new_user_scores(dec, user, [250, 500])
    changed = user.copy()
    changed[10:] *= 7.0  # later trials at another gain: earlier scores must not move
    b = new_user_scores(dec, changed, [250, 500])
    for sa, sb in zip(a, b, strict=True):
        assert np.array_equal(sa[:10], sb[:10])
        assert not np.allclose(sa[10:], sb[10:])


def test_recentring_makes_the_users_amplifier_gain_irrelevant() -> None:
    """Another lab's amplifier (here 50 times the gain, or microvolts for volts): recentred,
    the new user's scores are the same."""
    X, y, g = _people(5, seed=2)
    tr, te = g < 4, g == 4
    dec = RecentredDecoder(FREQS, RATE, base="dsf").fit(X[tr], y[tr], groups=g[tr])
    a = new_user_scores(dec, X[te], [500])[0]
    b = new_user_scores(dec, 50.0 * X[te], [500])[0]
    assert np.allclose(a, b)
    assert np.mean(np.argmax(a, 1) == y[te]) >= 0.8


def test_the_stopper_shows_the_user_a_window_only_once_it_is_decided() -> None:
    X, y, g = _people(3, seed=3)
    dec = RecentredDecoder(FREQS, RATE, base="dsf").fit(X, y, groups=g)
    stopper = DynamicStopper(dec, StoppingRule((0.5, 1.0), (np.inf, np.inf)))
    d = stopper.decide(X[0][:, :125])
    assert d.outcome is Outcome.UNDECIDED and dec.observed_s == 0.0
    d = stopper.decide(X[0][:, :250])
    assert d.outcome is Outcome.BLOCK and dec.observed_s == pytest.approx(1.0)
    choice, when = stopper.simulate(X[:6])  # a new user: from the start
    assert dec.observed_s == pytest.approx(6.0) and (when == 1.0).all() and (choice >= 0).all()


def _live(damage: Any) -> tuple[Any, RecentredDecoder, float]:
    """A gaze decider on a live virtual source's buffer, its decoder pretrained on two
    simulated people; ``damage(i, chunk)`` may spoil chunk ``i``."""
    from telegrasp.commander.decoding.online import GazeDecider
    from telegrasp.commander.decoding.transferbench import person_windows
    from telegrasp.commander.eeg.virtual import VirtualSource
    from telegrasp.commander.signal.config import FilterConfig, QualityConfig
    from telegrasp.commander.signal.online import SignalBuffer
    from telegrasp.commander.virtual.stimulus import StimulusGenerator
    from telegrasp.commander.virtual.subject import make_subject

    Xs, ys, gs = [], [], []
    for i in range(2):
        W, y, _, _ = person_windows(simulate_subject(PAPER, PopulationConfig(), 7, i),
                                    FilterConfig(), 0.14, 2.0)
        Xs.append(W[y >= 0])
        ys.append(y[y >= 0])
        gs.append(np.full(int((y >= 0).sum()), i))
    dec = RecentredDecoder(PAPER.freqs, RATE, base="dsf").fit(
        np.concatenate(Xs), np.concatenate(ys), groups=np.concatenate(gs))
    vs = make_subject(PAPER, PopulationConfig(ssvep_uv=20.0), 0, 0)
    stim = StimulusGenerator(PAPER.freqs, PAPER.refresh_hz)
    src = VirtualSource(vs, stim, chunk_s=0.1)
    buf = SignalBuffer(src.info, FilterConfig(), QualityConfig())
    decider = GazeDecider(buf, DynamicStopper(dec, StoppingRule((1.0, 2.0), (np.inf, np.inf))))
    vs.look_at(4, 0.5)
    stim.onset(1.0, 4)
    t, i = 0.0, 0
    while t < 3.5:
        c = damage(i, src.read())
        if c is not None:
            buf.feed(c)
        t = float(src.now)
        i += 1
    return decider, dec, t


def test_a_bad_window_is_never_shown_to_the_users_reference() -> None:
    def nan(i: int, c: Any) -> Any:
        if i == 15 and c is not None:
            c.data[2, 1] = np.nan
        return c

    decider, dec, now = _live(nan)
    d = decider.decide(1.0, now)
    assert d.outcome is Outcome.SIGNAL_BAD and dec.observed_s == 0.0
    decider, dec, now = _live(lambda i, c: c)
    d = decider.decide(1.0, now)
    assert d.outcome is Outcome.BLOCK and dec.observed_s == pytest.approx(2.0)


def test_the_real_recordings_of_other_people_beat_standard_cca(ssvep_exo: Path) -> None:
    """Trained on the first half of the subjects, each of the others tested with none of
    its trials, recentred as it goes: the bench's comparison (all six, each left out of
    its own training: README)."""
    from telegrasp.commander.decoding.bench import load_subject
    from telegrasp.commander.decoding.transferbench import evaluate_transfer

    files = sorted(ssvep_exo.glob("*.npz"))
    if len(files) < 4:
        pytest.skip(f"needs 4 SSVEP-Exo subjects, {ssvep_exo} has {len(files)}")
    half = len(files) // 2
    people = [(f.name, load_subject({"file": str(f)})) for f in files[:half]]
    acc: dict[str, dict[str, list[float]]] = {}
    for f in files[half:]:
        out = evaluate_transfer(people, load_subject({"file": str(f)}), ["cca", "dsf"],
                                [1.0, 2.0], None, 1.0)
        assert out["train"] == [f.name for f in files[:half]]
        for d, r in out["decoders"].items():
            for w, v in r.items():
                acc.setdefault(d, {}).setdefault(w, []).append(v["accuracy"])
    for w in ("1.0", "2.0"):
        assert np.mean(acc["dsf"][w]) >= np.mean(acc["cca"][w]) + 0.05, acc


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A pretrained file from three simulated people (population seed 7), as the CLI
    writes it."""
    d = tmp_path_factory.mktemp("people")
    for i in range(3):
        data = simulate_subject(PAPER, PopulationConfig(), 7, i)
        np.savez(d / f"subject{i + 1:02d}.npz", **data)
    out = d / "pretrained.npz"
    p = subprocess.run([sys.executable, "-m", "telegrasp.lab", "pretrain", "--dataset", str(d),
                        "--out", str(out), "--decoder", "tdca", "--start", "0.14"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "leave-one-person-out accuracy" in p.stdout and "pretrained from 3 people" in p.stdout
    return out


def test_the_commander_builds_its_decoder_from_other_people(pretrained: Path) -> None:
    c = cal.load(pretrained)
    assert c.pretrained_from == ("subject01.npz", "subject02.npz", "subject03.npz")
    assert sorted(set(c.groups.tolist())) == [0, 1, 2] and len(c.groups) == len(c.y)
    cfg = DecoderConfig(method="tdca", calibration=pretrained, steps_s=(0.5, 1.0, 2.0),
                        dynamic=True)
    stopper = build_stopper(cfg, np.asarray(PAPER.freqs), RATE, tuple(PAPER.ch_names))
    assert isinstance(stopper.decoder, RecentredDecoder)
    assert stopper.decoder.groups_ == list(c.pretrained_from)
    # the held-out accuracy is leave-one-person-out: well above chance (1/6) here
    assert stopper.rule.held_out_accuracy is not None and stopper.rule.held_out_accuracy > 0.5
    # a new person (another population): decided trial by trial, recentred as it goes
    new = simulate_subject(PAPER, PopulationConfig(), 0, 0)
    from telegrasp.commander.decoding.transferbench import person_windows
    from telegrasp.commander.signal.config import FilterConfig

    W, y, _, _ = person_windows(new, FilterConfig(), 0.14, 2.0)
    choice, _ = stopper.simulate(W[y >= 0].astype(np.float64))
    assert np.mean(choice == y[y >= 0]) > 0.5
    assert stopper.decoder.observed_s > 0


def test_rest_pass_is_refused_with_a_pretrained_file(pretrained: Path) -> None:
    cfg = DecoderConfig(method="tdca", calibration=pretrained, steps_s=(1.0,), rest_pass=0.1)
    with pytest.raises(ValueError, match="calibration of the user"):
        build_stopper(cfg, np.asarray(PAPER.freqs), RATE, tuple(PAPER.ch_names))


def test_pretrain_refuses_bad_input_in_one_line(tmp_path: Path) -> None:
    one = tmp_path / "one"
    one.mkdir()
    np.savez(one / "s.npz", **simulate_subject(PAPER, PopulationConfig(), 7, 0))
    two = tmp_path / "two"
    two.mkdir()
    a = simulate_subject(PAPER, PopulationConfig(), 7, 0)
    np.savez(two / "a.npz", **a)
    np.savez(two / "b.npz", **{**simulate_subject(PAPER, PopulationConfig(), 7, 1),
                               "window_start": np.array(0.5)})
    for args, words in (
            (["--dataset", str(tmp_path / "absent")], "no .npz files"),
            (["--dataset", str(one)], "at least 2 people"),
            (["--dataset", str(two)], "give --start"),
            (["--dataset", str(two), "--start", "4.9"], "a.npz: a 4 s window"),
            (["--dataset", str(two), "--length", "0.3"], "--length")):
        p = subprocess.run([sys.executable, "-m", "telegrasp.lab", "pretrain", *args, "--out",
                            str(tmp_path / "o.npz")], capture_output=True, text=True,
                           timeout=120)
        assert p.returncode == 2 and words in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_bench_decode_trains_on_other_people(tmp_path: Path) -> None:
    d = tmp_path / "people"
    d.mkdir()
    for i in range(3):
        np.savez(d / f"subject{i + 1:02d}.npz", **simulate_subject(PAPER, PopulationConfig(),
                                                                    7, i))
    copy = tmp_path / "copy"  # the same people under the same names elsewhere
    copy.mkdir()
    for f in d.iterdir():
        (copy / f.name).write_bytes(f.read_bytes())
    out = tmp_path / "r.json"
    p = subprocess.run([sys.executable, "-m", "telegrasp.lab", "bench", "decode", "--dataset",
                        str(d), "--train", str(copy), "--decoders", "cca,tdca", "--windows", "1",
                        "--calibration-trials", "2", "--json", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    r = json.loads(out.read_text())
    assert r["calibration_trials"] == 2 and r["recentre"] is True
    assert r["train"] == ["subject01.npz", "subject02.npz", "subject03.npz"]
    for name, people in r["per_subject_train"].items():  # never itself, nor its copy
        assert name not in people and len(people) == 2, r["per_subject_train"]
    assert set(r["decoders"]) == {"cca", "tdca"}
    assert {"accuracy", "itr_bpm", "decision_ms"} <= set(r["decoders"]["tdca"]["1.0"])
    assert r["decoders"]["tdca"]["1.0"]["accuracy"] > 0.5
    p = subprocess.run([sys.executable, "-m", "telegrasp.lab", "bench", "decode", "--dataset",
                        str(d), "--calibration-trials", "2"], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2 and "needs --train" in p.stderr
