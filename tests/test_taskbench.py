"""The paper's experiments in simulated time (``telegrasp bench task``).

The runs join the live loop's core, the FSM, the operator, the virtual subject
with the live decoder, and the executor's physics; success is judged from the
physics.  The assertions are about behaviour (the task ends the way the paper
defines it, the clock is the simulated one), with wide margins on times.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.sim import Simulation
from telegrasp.lab import taskbench as tb
from telegrasp.shared.scenario import SCENARIO_DIR, load_scenario
from typer.testing import CliRunner

SCENARIO = SCENARIO_DIR / "default.toml"
PAPER, BEST = tb.default_settings()


def test_placements_are_two_moves_away_on_the_grid_and_the_box_is_reachable():
    rng = np.random.default_rng(3)
    for _ in range(200):
        pl = tb.draw_placement(rng)
        ox, oy = pl.object_xy
        bx, by = pl.box_xy
        assert ox % 50 == 0 and oy % 50 == 0 and bx % 50 == 0 and by % 50 == 0
        assert abs(ox) + abs(oy) == 100  # two 5 cm moves from the origin
        assert (abs(bx - ox), abs(by - oy)) in ((200, 0), (0, 200))  # two 10 cm moves
        assert abs(bx) <= 250 and abs(by) <= 250
        assert pl.object_name in tb.OBJECTS


def test_task2_with_the_paper_settings_takes_one_4_s_decision():
    pl = tb.Placement("cube", (0.0, 100.0), (200.0, 100.0))
    r = tb.run_task("task2", PAPER, 0, pl, SCENARIO, None)
    assert r.success, r.outcome
    assert r.trials == 1 and r.commands_sent == ["[O,R,p,0]"]
    # 0.5 s gaze shift + 4 s window + 0.14 s latency + the pre-shape's motion
    assert 4.5 < r.completion_s < 7.0
    assert r.sim_s >= r.completion_s


def test_task1_moves_twice_to_the_object():
    pl = tb.Placement("mug", (50.0, -50.0), (50.0, 150.0))
    r = tb.run_task("task1", PAPER, 0, pl, SCENARIO, None)
    assert r.success, r.outcome
    assert len(r.commands_sent) >= 2 and all(c.startswith("[O,T,") for c in r.commands_sent)
    assert r.completion_s > 2 * 4.0


def test_a_task_fails_when_the_trial_budget_runs_out(monkeypatch):
    monkeypatch.setattr(tb, "MAX_TRIALS", {**tb.MAX_TRIALS, "task1": 1})
    pl = tb.Placement("mug", (50.0, -50.0), (50.0, 150.0))
    r = tb.run_task("task1", PAPER, 0, pl, SCENARIO, None)
    # one trial cannot make the two moves the task needs
    assert not r.success and r.completion_s is None
    assert "1 trials" in r.outcome


def test_ground_truth_in_box_is_the_physics_not_the_operator():
    sc = load_scenario(SCENARIO)
    pl = tb.Placement("cube", (0.0, 100.0), (200.0, 100.0))
    scene, box = tb.placed_scene(sc, pl)
    with Simulation(RobotConfig(), scene) as sim:
        sim.run_for(0.3)
        assert not tb.object_in_box(sim, "cube", box)  # it stands on the table, beside it
        moved = box.model_copy(update={"position_mm": (0.0, 100.0)})
        assert tb.object_in_box(sim, "cube", moved)


@pytest.mark.slow
def test_whole_task_with_the_paper_settings_succeeds_and_takes_paper_like_time():
    pl = tb.Placement("mug", (50.0, 50.0), (50.0, 250.0))
    r = tb.run_task("whole", PAPER, 4, pl, SCENARIO, None)
    assert r.success, r.outcome
    # at least the 13 trials the task needs, each with a 4 s window
    assert r.trials >= 13 and r.completion_s > 13 * 4.0


def test_bench_task_cli_prints_the_report_as_its_last_line(tmp_path):
    from telegrasp.lab.cli import app

    out = tmp_path / "bench"
    res = CliRunner().invoke(app, ["bench", "task", "--runs", "1", "--tasks", "task2",
                                   "--settings", "paper", "--out", str(out),
                                   "--json", str(tmp_path / "r.json")])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report == json.loads((tmp_path / "r.json").read_text())
    t2 = report["paper"]["task2"]
    assert set(t2) >= {"runs", "success_rate", "completion_s"} and t2["runs"] == 1
    runs = json.loads((out / "runs.json").read_text())
    assert runs[0]["task"] == "task2" and runs[0]["setting"] == "paper"


def test_bench_task_cli_refuses_unknown_tasks_and_settings(tmp_path):
    from telegrasp.lab.cli import app

    for args in (["--tasks", "task9"], ["--settings", "fastest"]):
        res = CliRunner().invoke(app, ["bench", "task", "--out", str(tmp_path), *args])
        assert res.exit_code != 0
        assert "unknown" in res.output


def test_a_tasks_summary_carries_its_95_percent_intervals(tmp_path):
    """The plot and the report show how far 10 runs pin a rate and a time down."""
    runs = [{"success": i < 9, "completion_s": 40.0 + 2 * i if i < 9 else None,
             "trials": 13, "wrong_decisions": 0, "outcome": "in the box" if i < 9 else "dropped"}
            for i in range(10)]
    s = tb.summarise(runs)
    assert s["success_rate"] == 0.9
    lo, hi = s["success_ci95"]
    assert lo == pytest.approx(0.596, abs=1e-3) and hi == pytest.approx(0.982, abs=1e-3)
    lo, hi = s["completion_ci95"]  # 48 +- 2.306 * 5.477 / 3
    assert lo == pytest.approx(48 - 4.21, abs=0.01) and hi == pytest.approx(48 + 4.21, abs=0.01)
    report = {"runs_per_task": 10, "subjects": 10,
              "paper": {t: s for t in tb.TASKS}, "best": {t: tb.summarise(runs[:1])
                                                         for t in tb.TASKS}}
    path = tb.plot_report(report, tmp_path / "task-bench.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_calibration_near_chance_is_refused_as_a_live_session_would() -> None:
    """The run fails at once, no trial, no command, the robot never moves."""
    from telegrasp.commander.decoding.cca import CCADecoder
    from telegrasp.commander.decoding.stopping import DynamicStopper, StoppingRule
    from telegrasp.commander.virtual.config import PAPER as PRESET

    weak = DynamicStopper(CCADecoder(PRESET.freqs, 250.0),
                          StoppingRule(BEST.steps_s, tuple(np.inf for _ in BEST.steps_s),
                                       held_out_accuracy=0.2))
    pl = tb.Placement("cube", (0.0, 100.0), (200.0, 100.0))
    r = tb.run_task("whole", BEST, 0, pl, SCENARIO, None, stopper=weak)
    assert not r.success and r.outcome == tb.REFUSED
    assert r.trials == 0 and r.commands == 0 and r.sim_s == 0.0
