"""The autonomous mode keeps the robot's hard limits: the workspace box (the
one Table 2 translates are refused against) and the inverse kinematics'
tolerance.  A candidate or a box outside the workspace is refused WORKSPACE
with nothing moved, a planned grasp that would take the grasp centre outside
ends PLAN_FAILED before any motion, and a straight-line move whose target
inverse kinematics misses stops with IK_MISS instead of driving on.  A bug
inside a command (the planner, a task's body) or a scan does not end the
physics thread: the command ends INTERNAL with the robot held, a failed scan
keeps the previous candidates.
"""

from __future__ import annotations

import queue

import numpy as np
import pytest
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.pybullet_robot import PyBulletRobot
from telegrasp.executor.robot.sim import Simulation
from telegrasp.protocol.commands import AutoGrasp, AutoPlace, Axis, Translate
from telegrasp.protocol.robot_port import Outcome
from telegrasp.shared.scenario import BoxSpec, Scenario, load_scenario


def _scene(cfg: RobotConfig, cube_mm: tuple[float, float],
           boxes: tuple[BoxSpec, ...] | None = None) -> Scenario:
    """The default scene's cube alone at ``cube_mm`` (and the given boxes)."""
    scene = load_scenario(cfg.scenario)
    cube = scene.object("cube").model_copy(update={"position_mm": cube_mm})
    update: dict[str, object] = {"objects": (cube,)}
    if boxes is not None:
        update["boxes"] = boxes
    return scene.model_copy(update=update)


def _cube_id(sim: Simulation) -> int:
    pos = sim.object_pose("cube")[0] * 1000
    return min(sim.scanner.candidates,
               key=lambda c: np.hypot(c.x_mm - pos[0], c.y_mm - pos[1])).id


def _grasp_cube(sim: Simulation) -> None:
    got: list[Outcome] = []
    assert sim.start(AutoGrasp(_cube_id(sim)), got.append) is None
    assert sim.run_until_idle(30.0)
    assert got[0].ok, got[0]
    sim.run_for(0.5)
    assert sim.state().holding


@pytest.mark.parametrize("cube_mm", [(400.0, 0.0), (-530.0, 400.0)])
def test_candidate_outside_the_workspace_is_not_reported_and_refused(cube_mm):
    cfg = RobotConfig()
    with Simulation(cfg, _scene(cfg, cube_mm)) as sim:
        sim.run_for(0.5)
        # Perceived (it stays an obstacle for the planner) but not offered.
        assert len(sim.scanner.candidates) == 1
        cand = sim.scanner.candidates[0]
        assert np.hypot(cand.x_mm - cube_mm[0], cand.y_mm - cube_mm[1]) < 30
        assert sim.state().objects == ()
        q = sim.arm_q()
        assert sim.start(AutoGrasp(cand.id)) == "WORKSPACE"
        assert not sim.busy
        sim.run_for(1.0)
        assert np.allclose(sim.arm_q(), q, atol=2e-3)
        assert np.linalg.norm(sim.object_pose("cube")[0][:2] * 1000 - cube_mm) < 5


def test_planned_grasp_below_the_workspace_floor_fails_before_moving():
    # The cube's approach ends with the grasp centre about 40 mm above the
    # table; with the workspace floor at 60 mm the plan must not be run.
    cfg = RobotConfig(workspace_min_mm=(-250.0, -250.0, 60.0))
    with Simulation(cfg, _scene(cfg, (0.0, 0.0))) as sim:
        sim.run_for(0.5)
        q = sim.all_joint_q()
        got: list[Outcome] = []
        assert sim.start(AutoGrasp(_cube_id(sim)), got.append) is None
        assert sim.run_until_idle(10.0)
        assert got[0].reason == "PLAN_FAILED", got[0]
        assert "workspace" in got[0].detail
        assert sim.last_plan is not None and sim.last_plan.ok  # a grasp exists, lower
        sim.run_for(0.3)
        assert np.allclose(sim.all_joint_q(), q, atol=2e-3)


def test_box_outside_the_workspace_is_refused_and_nothing_moves():
    cfg = RobotConfig()
    base = load_scenario(cfg.scenario).boxes
    inside = base[0]
    outside = base[1].model_copy(update={"position_mm": (400.0, -300.0)})
    with Simulation(cfg, _scene(cfg, (0.0, 0.0), (inside, outside))) as sim:
        sim.run_for(0.5)
        # Only the reachable box is offered; it keeps its number.
        assert [m.id for m in sim.state().boxes] == [1]
        _grasp_cube(sim)
        q = sim.arm_q()
        z = sim.object_pose("cube")[0][2]
        assert sim.start(AutoPlace(2)) == "WORKSPACE"
        assert not sim.busy
        sim.run_for(0.5)
        assert np.allclose(sim.arm_q(), q, atol=2e-3)
        assert sim.state().holding
        assert sim.object_pose("cube")[0][2] == pytest.approx(z, abs=0.002)


def test_unreachable_box_ends_ik_miss_holding_and_table2_still_works():
    # A workspace reaching farther than the arm: the box at x = 600 mm is
    # inside it but out of the arm's reach, so the carry across stops.
    cfg = RobotConfig(workspace_max_mm=(700.0, 250.0, 420.0))
    box = load_scenario(cfg.scenario).boxes[0].model_copy(update={"position_mm": (600.0, 0.0)})
    with Simulation(cfg, _scene(cfg, (0.0, 0.0), (box,))) as sim:
        sim.run_for(0.5)
        _grasp_cube(sim)
        got: list[Outcome] = []
        assert sim.start(AutoPlace(1), got.append) is None
        assert sim.run_until_idle(30.0)
        assert got[0].reason == "IK_MISS", got[0]
        here = sim.grasp_centre()
        assert abs(here[0]) < 0.05  # it did not start across
        sim.run_for(0.5)
        assert np.linalg.norm(sim.grasp_centre() - here) < 0.003
        assert sim.state().holding
        got.clear()
        assert sim.start(Translate(Axis.Z, -20), got.append) is None
        assert sim.run_until_idle(5.0)
        assert got[0].ok, got[0]


def test_a_line_point_out_of_reach_stops_the_move_there():
    from telegrasp.executor.robot.plant import TaskAbort

    cfg = RobotConfig(autonomous={"enabled": False})
    with Simulation(cfg) as sim:
        here = sim.grasp_centre()
        far = np.array([0.8, 0.0, 0.2])
        mover = sim._move_arm(here, far, 2.0, guard=True)
        with pytest.raises(TaskAbort) as abort:
            for _ in mover:
                sim.step()
        assert abort.value.reason == "IK_MISS"
        # Stopped at the edge of the reach (about 450-500 mm), not driven on.
        assert 0.3 < sim.grasp_centre()[0] < 0.55


def test_a_planner_failure_ends_internal_and_the_robot_keeps_working():
    robot = PyBulletRobot(RobotConfig(realtime=False))
    try:
        def setup(sim: Simulation) -> tuple[int, np.ndarray]:
            sim.run_for(0.5)

            def broken(*_args: object, **_kw: object):
                yield
                raise RuntimeError("planner bug")

            sim.planner.plan = broken  # type: ignore[method-assign]
            return _cube_id(sim), sim.arm_q()

        cid, q = robot.call(setup)  # type: ignore[misc]
        got: queue.Queue[Outcome] = queue.Queue()
        assert robot.execute(AutoGrasp(cid), got.put) is None
        outcome = got.get(timeout=30)
        assert outcome.reason == "INTERNAL" and "planner bug" in outcome.detail, outcome
        assert np.allclose(robot.call(lambda sim: sim.arm_q()), q, atol=2e-3)
        # The physics thread still runs: a Table 2 translate works.
        assert robot.execute(Translate(Axis.Z, -20), got.put) is None
        assert got.get(timeout=30).ok
        assert not robot.state().busy
    finally:
        robot.close()


def test_a_failure_while_placing_keeps_the_object_held(monkeypatch):
    cfg = RobotConfig()
    with Simulation(cfg, _scene(cfg, (0.0, 0.0))) as sim:
        sim.run_for(0.5)
        _grasp_cube(sim)

        moving = sim._move_arm

        def broken(*args: object, **kw: object):
            for k, _ in enumerate(moving(*args, **kw)):
                if k == 150:
                    raise RuntimeError("motion bug")
                yield

        # Fails in the middle of the carry across to the box.
        monkeypatch.setattr(sim, "_move_arm", broken)
        start = sim.grasp_centre()
        got: list[Outcome] = []
        assert sim.start(AutoPlace(1), got.append) is None
        assert sim.run_until_idle(30.0)
        assert got[0].reason == "INTERNAL" and "motion bug" in got[0].detail, got[0]
        failed_at = sim.grasp_centre()
        assert np.linalg.norm(failed_at[:2] - start[:2]) > 0.05  # it was carrying across
        # Braked to rest (not stopped dead, which shook the cube loose), then held.
        sim.run_for(0.3)
        here = sim.grasp_centre()
        assert np.linalg.norm(here - failed_at) < 0.025
        sim.run_for(1.0)
        assert np.linalg.norm(sim.grasp_centre() - here) < 0.003
        assert sim.state().holding
        cube = sim.object_pose("cube")[0]
        assert np.linalg.norm(cube[:2] - here[:2]) < 0.03 and cube[2] > 0.05
        monkeypatch.undo()  # the bug is gone: the arm moves again
        got.clear()
        assert sim.start(Translate(Axis.Z, 20), got.append) is None
        assert sim.run_until_idle(5.0)
        assert got[0].ok, got[0]
        # From where it came to rest, not back to where the place began.
        assert np.linalg.norm(sim.grasp_centre()[:2] - here[:2]) < 0.003
        assert sim.object_pose("cube")[0][2] == pytest.approx(cube[2] + 0.02, abs=0.005)


def test_a_failed_scan_keeps_the_previous_candidates(monkeypatch):
    with Simulation(RobotConfig()) as sim:
        sim.run_for(0.5)
        before = [(c.id, c.x_mm, c.y_mm) for c in sim.scanner.candidates]
        markers = sim.state().objects
        assert before and markers

        def broken(*_args: object, **_kw: object) -> None:
            raise RuntimeError("render bug")

        monkeypatch.setattr(sim.scanner, "scan", broken)
        got: list[Outcome] = []
        assert sim.start(Translate(Axis.Z, 20), got.append) is None
        assert sim.run_until_idle(5.0)
        sim.run_for(0.5)  # the rescan after the motion runs (and fails) here
        assert sim.scan_failures == 1
        assert [(c.id, c.x_mm, c.y_mm) for c in sim.scanner.candidates] == before
        assert {m.id for m in sim.state().objects} == {m.id for m in markers}
        got.clear()
        assert sim.start(Translate(Axis.Z, -20), got.append) is None
        assert sim.run_until_idle(5.0)
        assert got[0].ok
