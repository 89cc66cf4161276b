"""``bench task`` fanned out: the same report, run for run, in this process, in two local
workers, and resumed from a half-finished journal on a Dask cluster."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

#: Fields that measure this machine's wall time, not the experiment.
TIMING = {"wall_s", "files"}


def _strip(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in TIMING}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _bench(out: Path, report: Path, *extra: str) -> tuple[dict[str, Any], str]:
    from telegrasp.lab.cli import app

    res = CliRunner().invoke(app, ["bench", "task", "--runs", "4", "--tasks", "task1,task2",
                                   "--settings", "best", "--out", str(out),
                                   "--json", str(report), *extra])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout.strip().splitlines()[-1]), res.output


def _journal(path: Path) -> dict[str, Any]:
    got = {}
    for line in path.read_text().splitlines()[1:]:
        try:
            d = json.loads(line)
        except json.JSONDecodeError:  # the line the kill cut short
            continue
        got[d["key"]] = _strip(d["record"])
    return got


@pytest.mark.slow
@pytest.mark.realtime  # not for its timing: two workers and a cluster fill both cores
def test_bench_task_is_the_same_with_1_and_2_workers_and_resumed_on_dask(tmp_path):
    distributed = pytest.importorskip("distributed")
    out = tmp_path / "bench"
    one, _ = _bench(out, tmp_path / "one.json")  # calibrates the 4 subjects
    assert one["failed_units"] == {} and one["best"]["task1"]["runs"] == 4
    two, text = _bench(out, tmp_path / "two.json", "--workers", "2")
    assert "in 2 local worker processes" in text
    assert _strip(two) == _strip(one)
    assert _journal(tmp_path / "two.jsonl") == _journal(tmp_path / "one.jsonl")

    # a sweep killed halfway: its journal holds 3 of 8 runs and a line cut short
    lines = (tmp_path / "one.jsonl").read_text().splitlines()
    half = tmp_path / "half.jsonl"
    half.write_text("\n".join(lines[:4]) + "\n" + lines[4][:40])
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None,
                                  silence_logs=40) as cluster:
        resumed, text = _bench(out, tmp_path / "half.json", "--resume", str(half),
                               "--scheduler", cluster.scheduler_address)
    assert text.count("(resumed)") == 3
    assert _strip(resumed) == _strip(one)
    assert _journal(half) == _journal(tmp_path / "one.jsonl")


def test_bench_task_resume_refuses_another_sweeps_journal(tmp_path):
    from telegrasp.lab.cli import app
    from telegrasp.shared.fanout import Unit, fan_out

    journal = tmp_path / "other.jsonl"
    fan_out([Unit("u", abs, (1,))], journal=journal, header={"bench": "select"})
    res = CliRunner().invoke(app, ["bench", "task", "--runs", "1", "--tasks", "task2",
                                   "--settings", "paper", "--out", str(tmp_path),
                                   "--resume", str(journal)])
    assert res.exit_code == 2
    assert "written by a different sweep" in res.output and "Traceback" not in res.output
