"""``bench decode`` and ``bench robot`` fanned out: the same report in this process and in
two local workers, a journal resumed without running its finished units again, and a
unit that raised left out of the figures and listed with its traceback."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

#: Fields that measure this machine's wall time, not the experiment.
TIMING = {"decision_ms", "elapsed_s", "realtime_factor", "realtime"}

#: A small, fast decode sweep: 2 virtual subjects, 2 decoders, 2 windows.
DECODE = ["bench", "decode", "--simulated", "2", "--decoders", "cca,trca",
          "--windows", "0.5,1", "--dynamic", "cca"]


def _strip(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in TIMING}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _same(a: Any, b: Any) -> bool:
    """Equal apart from timing, NaN equal to NaN (compared as JSON text)."""
    return json.dumps(_strip(a), sort_keys=True) == json.dumps(_strip(b), sort_keys=True)


def _decode(*args: str) -> tuple[dict[str, Any], str]:
    from telegrasp.lab.cli import app

    res = CliRunner().invoke(app, [*DECODE, *args])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout.strip().splitlines()[-1]), res.output


def test_bench_decode_is_the_same_with_1_and_2_workers(tmp_path: Path) -> None:
    one, text = _decode("--json", str(tmp_path / "one.json"))
    assert one["failed_units"] == {} and set(one["per_subject"]) == {"sim-paper-00",
                                                                      "sim-paper-01"}
    assert "sim-paper-01: cca@1.0s=" in text  # a subject's line as it finishes
    two, _ = _decode("--json", str(tmp_path / "two.json"), "--workers", "2")
    assert _same(two, one)
    assert json.loads((tmp_path / "two.json").read_text()) == two
    assert (tmp_path / "one.jsonl").is_file() and (tmp_path / "two.jsonl").is_file()


def test_bench_decode_resume_skips_the_finished_subjects(tmp_path: Path) -> None:
    from telegrasp.lab.cli import app

    full, _ = _decode("--json", str(tmp_path / "full.json"))
    # a sweep killed after its first subject: the header, one unit, a line cut short
    lines = (tmp_path / "full.jsonl").read_text().splitlines()
    half = tmp_path / "half.jsonl"
    half.write_text(lines[0] + "\n" + lines[1] + "\n" + lines[2][:40])
    resumed, text = _decode("--json", str(tmp_path / "resumed.json"), "--resume", str(half))
    assert text.count("(resumed)") == 1 and "sim-paper-00: cca@1.0s=" in text
    # the resumed subject's record is the journal's, its timings included
    assert resumed["per_subject"]["sim-paper-00"] == full["per_subject"]["sim-paper-00"]
    assert _same(resumed, full)
    assert len((tmp_path / "resumed.jsonl").read_text().splitlines()) == 3
    # the journal of another sweep (another window) is refused, in one line
    res = CliRunner().invoke(app, [*DECODE[:-4], "--windows", "1", "--resume", str(half)])
    assert res.exit_code == 2
    assert "written by a different sweep" in res.output and "Traceback" not in res.output


def test_bench_decode_a_subject_that_fails_is_listed_not_counted(tmp_path: Path) -> None:
    from telegrasp.commander.virtual.config import EXO, PopulationConfig
    from telegrasp.commander.virtual.dataset import simulate_subject
    from telegrasp.lab.cli import app

    data = tmp_path / "data"
    data.mkdir()
    small = EXO.model_copy(update={"trials_per_class": 3})
    np.savez(data / "good.npz", **simulate_subject(small, PopulationConfig(), 0, 0))
    np.savez(data / "odd.npz", a=np.zeros(3))  # not of the SSVEP-Exo layout
    res = CliRunner().invoke(app, ["bench", "decode", "--dataset", str(data), "--decoders",
                                   "cca", "--windows", "1", "--json", str(tmp_path / "r.json")])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert list(report["per_subject"]) == ["good.npz"]
    assert report["decoders"]["cca"] == report["per_subject"]["good.npz"]["cca"]
    failed = report["failed_units"]["odd.npz"]
    assert "lacks keys" in failed["error"] and "Traceback" in failed["traceback"]


# -- bench robot --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def robot():
    from telegrasp.executor.robot.config import RobotConfig
    from telegrasp.shared.scenario import load_scenario

    config = RobotConfig()
    return config, load_scenario(config.scenario)


def test_bench_robot_is_the_same_with_1_and_2_workers(robot, tmp_path: Path) -> None:
    from telegrasp.executor.robot.bench import run_bench
    from telegrasp.protocol.commands import Posture

    config, _ = robot
    cells = {"objects": ("cube",), "postures": (Posture.PARALLEL,), "levels": (1, 2)}
    one = run_bench(config, quick=True, rtf_seconds=1.0, journal=tmp_path / "one.jsonl",
                    **cells)
    assert one["failed_units"] == {}
    assert [(r["level"], r["trials"]) for r in one["grasp"]] == [(1, 2), (2, 2)]
    two = run_bench(config, quick=True, rtf_seconds=1.0, workers=2,
                    journal=tmp_path / "two.jsonl", **cells)
    assert _same(two, one)
    # trial for trial, not only the counts: lift, slip and force to the last bit
    trials = [(tmp_path / f"{n}.jsonl").read_text().splitlines()[1:] for n in ("one", "two")]
    records = [sorted((d["key"], d["record"]) for d in map(json.loads, t)) for t in trials]
    assert records[0] == records[1] and len(records[0]) == 4


def test_bench_robot_resume_skips_the_finished_trials(robot, tmp_path: Path) -> None:
    from telegrasp.executor.robot.bench import grasp_rows, run_grasp_trials
    from telegrasp.protocol.commands import Posture
    from telegrasp.shared.fanout import FanOutError

    config, scenario = robot
    cells = (("cube",), (Posture.PARALLEL,), (1,), ((0.0, 0.0), (10.0, 0.0)))
    heard: list[str] = []
    first = run_grasp_trials(config, scenario, *cells, journal=tmp_path / "a.jsonl")
    assert [d.key for d in first] == ["cube/p/L1/0,0", "cube/p/L1/10,0"]
    lines = (tmp_path / "a.jsonl").read_text().splitlines()
    half = tmp_path / "half.jsonl"
    half.write_text(lines[0] + "\n" + lines[1] + "\n")
    again = run_grasp_trials(config, scenario, *cells, heard.append, resume=half,
                             journal=half)
    assert [d.resumed for d in again] == [True, False]
    assert [d.record for d in again] == [d.record for d in first]
    assert heard == ["p cube L1", "p cube L1"]
    assert grasp_rows(again, *cells) == grasp_rows(first, *cells)
    assert len(half.read_text().splitlines()) == 3  # the trial run again, appended
    with pytest.raises(FanOutError, match="differs in levels"):
        run_grasp_trials(config, scenario, cells[0], cells[1], (2,), cells[3], resume=half)


def test_bench_robot_options_and_a_bad_resume(tmp_path: Path) -> None:
    from telegrasp.lab.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["bench", "robot", "--help"])
    assert all(o in res.output for o in ("--workers", "--scheduler", "--resume"))
    res = runner.invoke(app, ["bench", "robot", "--quick", "--rtf-seconds", "1",
                              "--resume", str(tmp_path / "none.jsonl")])
    assert res.exit_code == 2, res.output
    assert "no such journal" in res.output and "Traceback" not in res.output


@pytest.mark.slow
def test_both_benches_on_a_dask_cluster_give_the_same_figures(robot, tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    from telegrasp.executor.robot.bench import grasp_matrix
    from telegrasp.protocol.commands import Posture

    config, scenario = robot
    cells = (("apple",), (Posture.THREE_FINGER,), (1,), ((0.0, 0.0), (0.0, 10.0)))
    here, _ = _decode("--json", str(tmp_path / "here.json"))
    rows = grasp_matrix(config, scenario, *cells)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None,
                                  silence_logs=40) as cluster:
        there, _ = _decode("--json", str(tmp_path / "there.json"), "--scheduler",
                           cluster.scheduler_address)
        rows_there = grasp_matrix(config, scenario, *cells,
                                  scheduler=cluster.scheduler_address)
    assert _same(there, here)
    assert rows_there == rows and rows[0]["trials"] == 2
