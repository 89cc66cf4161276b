"""The decode benchmark: ITR, JSON shape, CLI, and the figures on the real recordings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from telegrasp.commander.decoding.bench import evaluate, itr_bpm, load_subjects
from telegrasp.commander.virtual.config import EXO, PopulationConfig
from telegrasp.commander.virtual.dataset import simulate_subject
from typer.testing import CliRunner

SMALL_EXO = EXO.model_copy(update={"trials_per_class": 3})


def test_itr() -> None:
    assert itr_bpm(1.0, 2, 1.0) == pytest.approx(60.0)
    assert itr_bpm(0.5, 2, 1.0) == 0.0  # chance carries nothing
    # Wolpaw: N=6, P=0.9, T=5 s
    p, n = 0.9, 6
    bits = np.log2(n) + p * np.log2(p) + (1 - p) * np.log2((1 - p) / (n - 1))
    assert itr_bpm(p, n, 5.0) == pytest.approx(bits * 12)


def test_evaluate_shape_and_cross_validation() -> None:
    d = simulate_subject(SMALL_EXO, PopulationConfig(), 0, 0)
    r = evaluate(d, ["cca", "dsf"], [0.5, 1.0])
    assert set(r["decoders"]) == {"cca", "dsf"}
    for name in ("cca", "dsf"):
        assert set(r["decoders"][name]) == {"0.5", "1.0"}
        for v in r["decoders"][name].values():
            assert set(v) == {"accuracy", "itr_bpm", "decision_ms"}
            assert 0 <= v["accuracy"] <= 1 and v["decision_ms"] > 0
    assert "cca" in r["dynamic"] and "cca" in r["no_control"]
    # one session: the decoders that need no training are reported, the others skipped
    # with the reason (it raised, and bench decode crashed with a traceback)
    one_block = dict(d, session=np.zeros_like(d["session"]))
    r1 = evaluate(one_block, ["cca", "dsf"], [1.0])
    assert set(r1["decoders"]) == {"cca"} and "at least 2 blocks" in r1["skipped"]["dsf"]
    assert "skipped" in r1["dynamic"]["cca"] and "skipped" in r1["no_control"]["cca"]
    with pytest.raises(ValueError, match="does not fit"):
        evaluate(d, ["cca"], [9.0])


def test_cli_simulate_dataset_then_bench(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                        ) -> None:
    from telegrasp.lab.cli import app

    monkeypatch.chdir(tmp_path)  # without --json the sweep's journal goes here
    runner = CliRunner()
    out = tmp_path / "sim"
    res = runner.invoke(app, ["simulate-dataset", "--preset", "exo", "--subjects", "2",
                              "--seed", "1", "--out", str(out)])
    assert res.exit_code == 0, res.output
    files = sorted(out.glob("*.npz"))
    assert [f.name for f in files] == ["subject01.npz", "subject02.npz"]
    d = np.load(files[0])
    assert d["X"].dtype == np.float32 and d["X"].shape[1:] == (8, 1536)
    assert list(d["ch_names"]) == list(EXO.ch_names) and int(d["sfreq"]) == 256
    js = tmp_path / "b.json"
    res = runner.invoke(app, ["bench", "decode", "--dataset", str(out), "--json", str(js),
                              "--decoders", "cca,fbcca", "--windows", "0.5,1"])
    assert res.exit_code == 0, res.output
    last = json.loads(res.stdout.strip().splitlines()[-1])
    assert last == json.loads(js.read_text())
    assert set(last["decoders"]["cca"]) == {"0.5", "1.0"}
    assert set(last["per_subject"]) == {"subject01.npz", "subject02.npz"}
    assert last["itr_gaze_shift_s"] == 1.0
    one = dict(np.load(files[0]))
    one["session"] = np.zeros_like(one["session"])
    np.savez(tmp_path / "one.npz", **one)
    res = runner.invoke(app, ["bench", "decode", "--dataset", str(tmp_path / "one.npz"),
                              "--decoders", "cca,trca", "--windows", "1"])
    assert res.exit_code == 0, res.output
    last = json.loads(res.stdout.strip().splitlines()[-1])
    assert list(last["decoders"]) == ["cca"] and "trca" in last["skipped"]["one.npz"]


@pytest.mark.needs_data
def test_real_recordings_phase_locked_fall_to_chance_dsf_beats_cca(ssvep_exo: Path) -> None:
    name, d = load_subjects(ssvep_exo)[0]
    r = evaluate(d, ["cca", "fbcca", "trca", "tdca", "dsf"], [1.0, 4.0])["decoders"]
    n_target = int(np.sum(d["y"] > 0))
    # free-running LEDs: phase-locked methods at chance (1/3) within binomial noise
    for m in ("trca", "tdca"):
        for w in ("1.0", "4.0"):
            assert r[m][w]["accuracy"] < 1 / 3 + 2.5 * np.sqrt(2 / 9 / n_target), (m, w)
    assert r["cca"]["4.0"]["accuracy"] > 0.5
    assert r["dsf"]["4.0"]["accuracy"] >= r["cca"]["4.0"]["accuracy"]
