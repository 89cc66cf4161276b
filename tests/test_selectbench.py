"""``telegrasp bench select``: the selection mode's whole task in simulated time.

The run joins the loop core in selection mode, the selection operator, the
virtual subject with the live decoder, and the executor's physics, perception
and planner; success is the object at rest in its box (physics).
"""

from __future__ import annotations

import json

from telegrasp.lab import selectbench as sb
from telegrasp.lab import taskbench as tb
from telegrasp.shared.scenario import SCENARIO_DIR
from typer.testing import CliRunner

SCENARIO = SCENARIO_DIR / "default.toml"
PAPER, _BEST = tb.default_settings()


def test_the_standing_cylinder_is_selected_planned_grasped_and_placed():
    r = sb.run_select("standing_cylinder", PAPER, 0, SCENARIO, None)
    assert r.success, r.outcome
    assert r.commands[0].startswith("[A,G,") and r.commands[-1].startswith("[A,P,")
    assert r.aimed_grasps >= 1 and r.lifted_grasps >= 1
    assert r.planning_s and all(p > 0 for p in r.planning_s)
    # at least the object's and the box's selections, each a full 4 s window
    assert r.decided >= 2 and r.completion_s > 2 * 4.0
    assert all(4.0 <= g < 4.5 for g in r.gaze_s)  # the window, the visual latency, a poll


def test_bench_select_cli_reports_the_issue_keys(tmp_path):
    from telegrasp.lab.cli import app

    res = CliRunner().invoke(app, ["bench", "select", "--runs", "1", "--objects", "mug",
                                   "--setting", "paper", "--no-substep", "--out",
                                   str(tmp_path), "--json", str(tmp_path / "r.json")])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout.strip().splitlines()[-1])
    for key in ("selection_accuracy", "planning_s", "grasp_success_rate",
                "select_grasp_place_s", "success_rate", "per_object"):
        assert key in report
    assert report["per_object"]["mug"]["select"]["runs"] == 1
    assert report == json.loads((tmp_path / "r.json").read_text())


def test_bench_select_cli_refuses_an_unknown_object(tmp_path):
    from telegrasp.lab.cli import app

    res = CliRunner().invoke(app, ["bench", "select", "--objects", "teapot",
                                   "--out", str(tmp_path)])
    assert res.exit_code != 0 and "teapot" in res.output
