"""Translate, refusals and stop, in simulated time."""

from __future__ import annotations

import numpy as np
import pytest
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.reasons import REASONS
from telegrasp.executor.robot.sim import Simulation
from telegrasp.protocol.commands import Axis, Grasp, Posture, Release, Stop, Translate
from telegrasp.protocol.robot_port import Outcome
from telegrasp.shared.scenario import Scenario


@pytest.fixture()
def sim():
    with Simulation(RobotConfig(), Scenario()) as s:
        yield s


def _pos(sim: Simulation) -> np.ndarray:
    st = sim.state()
    return np.array([st.x_mm, st.y_mm, st.z_mm])


def test_start_pose_is_above_the_table_centre_pointing_down(sim):
    assert _pos(sim) == pytest.approx([0, 0, 200], abs=0.5)
    _, orn = sim.grasp_centre_pose()
    assert abs(orn[3]) == pytest.approx(1.0, abs=1e-4)  # hand frame = table frame: down
    assert sim.laser_point is not None and sim.laser_point[2] == pytest.approx(0.0, abs=1e-3)


@pytest.mark.parametrize("axis", list(Axis))
@pytest.mark.parametrize("mm", [50, 100, -50, -100])
def test_moves_end_within_2mm_in_under_1s(sim, axis, mm):
    start = _pos(sim)
    target = start.copy()
    target[list(Axis).index(axis)] += mm
    got: list[Outcome] = []
    assert sim.start(Translate(axis, mm), got.append) is None
    assert sim.state().busy
    t0 = sim.time
    path = []
    while not got and sim.time - t0 < 2.0:
        sim.step()
        path.append(sim.grasp_centre() * 1000)
    assert got == [got[0]] and got[0].ok, got
    assert sim.time - t0 < 1.0
    assert np.linalg.norm(_pos(sim) - target) < 2.0
    # Straight line: every sample lies within 2 mm of the segment start -> target.
    d = (target - start) / np.linalg.norm(target - start)
    for pt in path:
        off = (pt - start) - np.dot(pt - start, d) * d
        assert np.linalg.norm(off) < 2.0
    _, orn = sim.grasp_centre_pose()
    assert abs(orn[3]) == pytest.approx(1.0, abs=1e-3)  # orientation held downward


@pytest.mark.parametrize("axis", list(Axis))
def test_motion_is_smooth_step_by_step(sim, axis):
    """The hand's acceleration stays near the minimum-jerk profile's every step.

    A 100 mm minimum-jerk move in 0.75 s peaks at 5.77 d / T^2 = 1.0 m/s^2.
    Inverse kinematics runs every 4 steps; were the joint targets jumped to
    each solution, the hand's speed would be a sawtooth with per-step
    accelerations of 60-70 m/s^2, and a held object would slide out of a
    moderate grip during a grasp's ascent.
    """
    got: list[Outcome] = []
    assert sim.start(Translate(axis, -100 if axis is Axis.Z else 100), got.append) is None
    velocities = []
    while not got:
        sim.step()
        velocities.append(sim.grasp_centre_velocity())
    accel = np.linalg.norm(np.diff(np.array(velocities), axis=0), axis=1) / sim.config.dt
    assert accel.max() < 3.0, f"peak {accel.max():.1f} m/s^2"


def _assert_still(sim: Simulation, refusal: str, command) -> None:
    before = _pos(sim)
    called: list[Outcome] = []
    assert sim.start(command, called.append) == refusal
    assert refusal in REASONS
    assert not sim.state().busy
    sim.run_for(0.5)
    assert np.linalg.norm(_pos(sim) - before) < 0.2
    assert called == []


def test_target_outside_the_workspace_is_refused_and_the_arm_stays(sim):
    # 200 + 100 + 100 = 400 is inside (z max 420); one more 100 is not.
    for _ in range(2):
        sim.start(Translate(Axis.Z, 100))
        sim.run_until_idle()
    _assert_still(sim, "WORKSPACE", Translate(Axis.Z, 100))


def test_unreachable_target_is_refused_with_ik_miss():
    # A workspace that extends beyond the arm's reach: the box check passes,
    # inverse kinematics does not.
    cfg = RobotConfig(workspace_max_mm=(700, 250, 420), start_mm=(450, 0, 200))
    with Simulation(cfg, Scenario()) as sim:
        _assert_still(sim, "IK_MISS", Translate(Axis.X, 100))


def test_busy_while_moving_and_stop_halts_at_once(sim):
    got: list[Outcome] = []
    assert sim.start(Translate(Axis.X, 100), got.append) is None
    sim.run_for(0.3)
    assert sim.start(Translate(Axis.Y, 50)) == "BUSY"
    assert sim.start(Grasp(Posture.PINCH, 1)) == "BUSY"
    stopped: list[Outcome] = []
    assert sim.start(Stop(), stopped.append) is None
    assert stopped == [Outcome(True, None, "stopped")]
    assert got and got[0].reason == "STOPPED"
    assert not sim.state().busy
    at_stop = sim.grasp_centre() * 1000
    sim.run_for(0.5)
    # The arm was moving at about 0.2 m/s; it halts within a few mm and stays.
    assert np.linalg.norm(sim.grasp_centre() * 1000 - at_stop) < 8.0
    still = sim.grasp_centre() * 1000
    sim.run_for(0.5)
    assert np.linalg.norm(sim.grasp_centre() * 1000 - still) < 0.3
    # After a stop, the next translate is measured from where the arm is.
    assert sim.start(Translate(Axis.Y, 50)) is None
    sim.run_until_idle()
    assert sim.state().y_mm == pytest.approx(50, abs=2)


def test_stop_when_idle_is_accepted(sim):
    got: list[Outcome] = []
    assert sim.start(Stop(), got.append) is None
    assert got == [Outcome(True, None, "stopped")]


def test_release_changes_the_posture(sim):
    got: list[Outcome] = []
    assert sim.start(Release(Posture.PARALLEL), got.append) is None
    assert sim.run_until_idle(3.0)
    assert got[0].ok and sim.state().posture is Posture.PARALLEL and sim.state().grip == 0


def test_periodic_hook_runs_at_its_rate_in_sim_time(sim):
    calls: list[float] = []
    sim.add_periodic(30.0, lambda cid, t: calls.append(t))
    sim.run_for(1.0)
    assert 29 <= len(calls) <= 31
    assert np.diff(calls) == pytest.approx(np.full(len(calls) - 1, 1 / 30), abs=1 / 240 + 1e-9)


def test_laser_dot_follows_the_gripper_onto_an_object():
    from telegrasp.shared.scenario import SCENARIO_DIR, load_scenario

    scene = load_scenario(SCENARIO_DIR / "default.toml").only("cube", (0, 0))
    with Simulation(RobotConfig(), scene) as sim:
        sim.run_for(0.2)
        assert sim.laser_point[2] == pytest.approx(0.050, abs=2e-3)  # cube top
        sim.start(Translate(Axis.X, 100))
        sim.run_until_idle()
        sim.run_for(0.05)
        assert sim.laser_point[:2] == pytest.approx((0.1, 0.0), abs=2e-3)
        assert sim.laser_point[2] == pytest.approx(0.0, abs=2e-3)  # table


def test_a_failing_hook_does_not_stop_the_simulation(sim, caplog):
    def broken(cid: int, t: float) -> None:
        raise RuntimeError("camera broke")

    sim.add_periodic(30.0, broken)
    assert sim.start(Translate(Axis.X, 50)) is None
    assert sim.run_until_idle(2.0)
    assert sim.state().x_mm == pytest.approx(50, abs=2)
    assert "camera broke" in caplog.text


def test_a_translate_after_a_stop_starts_from_where_the_arm_stopped():
    from telegrasp.executor.robot.config import RobotConfig
    from telegrasp.executor.robot.sim import Simulation
    from telegrasp.protocol.commands import Axis, Stop, Translate
    from telegrasp.shared.scenario import Scenario

    with Simulation(RobotConfig(), Scenario()) as sim:
        sim.run_for(0.3)
        x0 = sim.state().x_mm
        assert sim.start(Translate(Axis.X, 100)) is None
        sim.run_for(0.35)  # part of the way
        sim.start(Stop())
        sim.run_for(0.3)
        stopped = sim.state()
        assert x0 + 10 < stopped.x_mm < x0 + 90
        assert sim.start(Translate(Axis.Z, 10)) is None
        assert sim.run_until_idle(5.0)
        after = sim.state()
        assert abs(after.x_mm - stopped.x_mm) < 2.0  # not back to the old rest point
        assert abs(after.z_mm - (stopped.z_mm + 10)) < 2.0
