"""``bench sweep``: a grid of settings, one table and one plot with 95 % intervals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from telegrasp.lab.sweep import grid_settings, load_sweep
from telegrasp.shared.stats import mean_ci, wilson
from typer.testing import CliRunner

TINY = """
[sweep]
tasks = ["task2"]
runs = 2
[sweep.grid]
decoder = ["cca"]
max_gaze_s = [1.0, 2.0]
subjects = [2]
"""


def _cli(*args: str):  # type: ignore[no-untyped-def]
    from telegrasp.lab.cli import app

    return CliRunner().invoke(app, ["bench", "sweep", *args])


def test_a_tiny_sweep_gives_a_row_per_setting_with_intervals_and_a_plot(tmp_path: Path):
    cfg = tmp_path / "s.toml"
    cfg.write_text(TINY)
    res = _cli(str(cfg), "--out", str(tmp_path / "o"), "--json", str(tmp_path / "r.json"))
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout.strip().splitlines()[-1])
    rows = report["rows"]
    assert [(r["setting"], r["task"], r["runs"]) for r in rows] == [
        ("cca 1s n2", "task2", 2), ("cca 2s n2", "task2", 2)]
    for r in rows:
        lo, hi = r["success_ci95"]
        assert lo <= r["success_rate"] <= hi
        if r["completion_ci95"]:
            assert r["completion_ci95"][0] <= r["completion_s"] <= r["completion_ci95"][1]
    # a longer fixed gaze window takes longer: the sweep measures the setting
    assert rows[1]["completion_s"] > rows[0]["completion_s"]
    assert "success  (95 % CI)" in res.output and "cca 2s n2" in res.output
    assert Path(report["files"]["plot"]).stat().st_size > 10_000
    assert report["failed_units"] == {}


def test_the_grid_crosses_every_axis_and_calibration_free_decoders_are_fixed(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text('[sweep]\n[sweep.grid]\ndecoder = ["tdca", "cca"]\nmax_gaze_s = [1.5, 2]\n'
                   'target_accuracy = [0.9, 0.95]\nsubjects = [4, 10]\n')
    points = grid_settings(load_sweep(cfg))
    assert len(points) == 16
    tdca = [st for st, _ in points if st.method == "tdca"]
    assert all(st.dynamic and st.steps_s[0] == 0.5 for st in tdca)
    assert {(st.gaze_s, st.target_accuracy) for st in tdca} == {
        (1.5, 0.9), (1.5, 0.95), (2.0, 0.9), (2.0, 0.95)}
    cca = [st for st, _ in points if st.method == "cca"]
    assert all(not st.dynamic and len(st.steps_s) == 1 for st in cca)
    assert len({st.name for st, _ in points}) == 12  # cca: the accuracy is not an axis


@pytest.mark.parametrize(("text", "names"), [
    ('[sweep]\nrunz = 3\n', "runz"),
    ('[sweep.grid]\ndecoder = ["ccaa"]\n', "ccaa"),
    ('[sweep]\ntasks = ["task7"]\n', "task7"),
    ('[sweep.grid]\nmax_gaze_s = [20]\n', "max_gaze_s"),
    ('[sweep\n', "not valid TOML"),
])
def test_a_bad_sweep_file_is_one_line_naming_the_problem(tmp_path: Path, text: str,
                                                         names: str):
    cfg = tmp_path / "s.toml"
    cfg.write_text(text)
    res = _cli(str(cfg), "--out", str(tmp_path / "o"))
    assert res.exit_code == 2, res.output
    assert names in res.output and "Traceback" not in res.output


def test_a_missing_sweep_file_is_named(tmp_path: Path):
    res = _cli(str(tmp_path / "none.toml"))
    assert res.exit_code == 2 and "no such sweep file" in res.output


def test_the_intervals():
    assert wilson(0, 0) is None
    lo, hi = wilson(9, 10)  # 0.596-0.982 (Wilson 1927; e.g. Newcombe 1998, table I)
    assert lo == pytest.approx(0.596, abs=1e-3) and hi == pytest.approx(0.982, abs=1e-3)
    assert wilson(10, 10)[1] == 1.0
    assert mean_ci([1.0]) is None
    lo, hi = mean_ci([10.0, 12.0, 14.0])  # 12 +- 4.303 * 2 / sqrt(3)
    assert lo == pytest.approx(7.03, abs=0.01) and hi == pytest.approx(16.97, abs=0.01)
