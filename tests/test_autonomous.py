"""The autonomous mode in the simulation: [A,G,id] refusals leave the robot still,
a planned grasp lifts the cube and [A,P,box] puts it in its box, [S] halts an
autonomous grasp at once, and the Table 2 commands still work after it.
"""

from __future__ import annotations

import numpy as np
import pytest
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.sim import Simulation
from telegrasp.protocol.commands import AutoGrasp, AutoPlace, Axis, Stop, Translate
from telegrasp.protocol.robot_port import Outcome
from telegrasp.shared.scenario import load_scenario


def _candidate(sim: Simulation, name: str) -> int:
    pos = sim.object_pose(name)[0] * 1000
    return min(sim.scanner.candidates,
               key=lambda c: np.hypot(c.x_mm - pos[0], c.y_mm - pos[1])).id


@pytest.fixture()
def sim():
    s = Simulation(RobotConfig())
    s.run_for(0.5)
    yield s
    s.close()


def test_bad_ids_and_boxes_are_refused_and_nothing_moves(sim):
    q = sim.all_joint_q()
    ids = {c.id for c in sim.scanner.candidates}
    missing = max(ids) + 1
    assert sim.start(AutoGrasp(missing)) == "NO_OBJECT"
    assert sim.start(AutoPlace(1)) == "NOT_HOLDING"
    assert sim.start(AutoPlace(len(sim.scenario.boxes) + 1)) == "NO_BOX"
    assert not sim.busy
    sim.run_for(0.2)
    assert np.allclose(sim.all_joint_q(), q, atol=2e-3)
    assert sim.start(AutoGrasp(min(ids))) is None
    assert sim.start(AutoGrasp(min(ids))) == "BUSY"
    sim.start(Stop())


def test_stop_halts_an_autonomous_grasp(sim):
    got: list[Outcome] = []
    assert sim.start(AutoGrasp(_candidate(sim, "cube")), got.append) is None
    sim.run_for(1.0)  # planned; the arm is on its way
    assert sim.busy
    sim.start(Stop())
    assert got and got[0].reason == "STOPPED"
    here = sim.grasp_centre()
    sim.run_for(0.5)
    assert np.linalg.norm(sim.grasp_centre() - here) < 0.01
    assert not sim.busy


def test_stop_during_planning_leaves_the_robot_where_it_was(sim):
    q = sim.all_joint_q()
    got: list[Outcome] = []
    assert sim.start(AutoGrasp(_candidate(sim, "cube")), got.append) is None
    sim.step(2)  # the planner has run a few frames on its twin
    sim.start(Stop())
    assert got and got[0].reason == "STOPPED"
    sim.run_for(0.3)
    assert np.allclose(sim.all_joint_q(), q, atol=2e-3)


def test_plan_failed_moves_nothing():
    # The stick moved to 4.5 mm from the toys box's wall: no finger fits on
    # that side, so no force-closure grasp exists.
    cfg = RobotConfig()
    scene = load_scenario(cfg.scenario)
    stick = scene.object("stick_009").model_copy(update={"position_mm": (-100.0, 100.0)})
    scene = scene.model_copy(update={"objects": tuple(
        stick if o.name == stick.name else o for o in scene.objects)})
    with Simulation(cfg, scene) as sim:
        sim.run_for(0.5)
        q = sim.all_joint_q()
        got: list[Outcome] = []
        assert sim.start(AutoGrasp(_candidate(sim, "stick_009")), got.append) is None
        assert sim.run_until_idle(10.0)
        assert got[0].reason == "PLAN_FAILED", got[0]
        assert not sim.last_plan.ok and sim.last_plan.iterations > 0
        assert np.allclose(sim.all_joint_q(), q, atol=2e-3)


def test_cube_is_grasped_lifted_and_placed_then_table2_works(sim):
    start_xy = sim.object_pose("cube")[0][:2]
    got: list[Outcome] = []
    assert sim.start(AutoGrasp(_candidate(sim, "cube")), got.append) is None
    assert sim.run_until_idle(30.0)
    assert got[0].ok, got[0]
    assert sim.last_plan is not None and sim.last_plan.ok
    assert sim.state().holding
    assert sim.object_pose("cube")[0][2] > 0.1
    # The held cube is no candidate (it is not on the table).
    sim.run_for(0.5)
    assert all(np.hypot(c.x_mm - start_xy[0] * 1000, c.y_mm - start_xy[1] * 1000) > 30
               for c in sim.scanner.candidates)
    box_index = [b.name for b in sim.scenario.boxes].index("toys")
    box = sim.scenario.boxes[box_index]
    got.clear()
    assert sim.start(AutoPlace(box_index + 1), got.append) is None
    assert sim.run_until_idle(30.0)
    assert got[0].ok, got[0]
    sim.run_for(0.5)
    x, y, z = sim.object_pose("cube")[0] * 1000
    assert abs(x - box.position_mm[0]) < box.size_mm[0] / 2
    assert abs(y - box.position_mm[1]) < box.size_mm[1] / 2
    assert z < box.size_mm[2]
    # Table 2 still drives the same robot.
    before = sim.grasp_centre()
    got.clear()
    assert sim.start(Translate(Axis.Z, -50), got.append) is None
    sim.run_until_idle(5.0)
    assert got[0].ok and sim.grasp_centre()[2] == pytest.approx(before[2] - 0.05, abs=0.003)


def test_grasp_while_holding_is_refused_and_the_object_stays_held(sim):
    got: list[Outcome] = []
    assert sim.start(AutoGrasp(_candidate(sim, "cube")), got.append) is None
    assert sim.run_until_idle(30.0)
    assert got[0].ok, got[0]
    sim.run_for(0.5)  # rescanned: the other objects are candidates
    assert sim.state().holding
    z = sim.object_pose("cube")[0][2]
    q = sim.all_joint_q()
    other = _candidate(sim, "mug")
    assert sim.start(AutoGrasp(other)) == "HOLDING"
    assert not sim.busy
    sim.run_for(0.5)
    assert sim.state().holding
    assert sim.object_pose("cube")[0][2] == pytest.approx(z, abs=0.002)
    assert np.allclose(sim.all_joint_q(), q, atol=2e-3)


#: Objects of the default scene the autonomous mode grasps and places there
#: (measured by bench_autonomous): all nine, each resting at least 20 mm from
#: its neighbours and the box walls.
AUTONOMOUS_OK = ("cube", "standing_cylinder", "lying_cylinder", "apple", "mug", "paper_cup",
                 "blob_008", "blob_012", "stick_009")

#: Each shape alone at the table centre (boxes present): all are grasped and
#: placed there too.
ALONE_OK = AUTONOMOUS_OK


@pytest.mark.slow
def test_full_scene_benchmark():
    from telegrasp.executor.planner.bench import bench_autonomous

    result = bench_autonomous()
    assert result["summary"]["found"] == len(result["objects"])
    for name, row in result["objects"].items():
        if name in AUTONOMOUS_OK:
            assert row["grasped"] and row["placed"], (name, row)
        elif not row["grasped"]:
            # A failure is a refusal before any motion, or an empty grasp.
            assert row["grasp_outcome"] in ("PLAN_FAILED", "GRASP_EMPTY"), (name, row)


@pytest.mark.slow
@pytest.mark.parametrize("name", ALONE_OK)
def test_each_shape_alone_is_grasped_and_placed(name):
    from telegrasp.executor.planner.bench import bench_autonomous

    cfg = RobotConfig()
    scene = load_scenario(cfg.scenario)
    obj = scene.object(name).model_copy(update={"position_mm": (0.0, 0.0)})
    row = bench_autonomous(cfg, scene.model_copy(update={"objects": (obj,)}),
                           objects=[name])["objects"][name]
    assert row["grasped"] and row["placed"], row


def test_bench_planner_cli_prints_the_per_object_json(tmp_path):
    import json

    from telegrasp.lab.cli import app
    from typer.testing import CliRunner

    res = CliRunner().invoke(app, ["bench", "planner", "--objects", "cube",
                                   "--json", str(tmp_path / "p.json")])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report == json.loads((tmp_path / "p.json").read_text())
    row = report["objects"]["cube"]
    assert row["grasped"] and row["placed"] and row["planning_s"] > 0
    bad = CliRunner().invoke(app, ["bench", "planner", "--objects", "teapot"])
    assert bad.exit_code == 2 and "teapot" in bad.output
