"""The point-pole planner: the closure test on known contact sets, the pole
forces of Eqs. 1-3, and planned grasps on the twin that reach force closure
with no accepted frame penetrating the table or an object (checked both by the
planner's own record and against the true object bodies of the live scene).
"""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
from telegrasp.executor.planner.closure import force_closure
from telegrasp.executor.planner.planner import pole_forces
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.sim import Simulation

C = np.zeros(3)


def _pad(x: float, normal_x: float, n: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A finger pad touching the plane x = ``x`` at several points (a patch)."""
    pts = np.array([[x, y, z] for y in (-0.008, 0.008) for z in np.linspace(-0.008, 0.008, n)])
    return pts, np.tile([normal_x, 0.0, 0.0], (len(pts), 1))


def test_antipodal_pinch_with_friction_is_closure():
    a, na = _pad(-0.025, 1.0)
    b, nb = _pad(0.025, -1.0)
    res = force_closure(np.vstack([a, b]), np.vstack([na, nb]), 0.5, C, 0.025)
    assert res.closed and res.quality > 0.01


def test_antipodal_without_friction_is_not_closure():
    a, na = _pad(-0.025, 1.0)
    b, nb = _pad(0.025, -1.0)
    assert not force_closure(np.vstack([a, b]), np.vstack([na, nb]), 0.0, C, 0.025).closed


def test_single_contact_is_not_closure():
    assert not force_closure(np.array([[0.025, 0, 0]]), np.array([[-1.0, 0, 0]]), 0.8, C,
                             0.025).closed


def test_three_contacts_on_one_face_are_not_closure():
    pts = np.array([[0.025, 0.01, 0.0], [0.025, -0.01, 0.005], [0.025, 0.0, -0.01]])
    nrm = np.tile([-1.0, 0, 0], (3, 1))
    res = force_closure(pts, nrm, 0.8, C, 0.025)
    assert not res.closed and res.quality == 0.0


def test_two_single_points_cannot_resist_the_torque_about_their_line():
    pts = np.array([[-0.025, 0, 0], [0.025, 0, 0]])
    nrm = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    assert not force_closure(pts, nrm, 1.0, C, 0.025).closed


def test_pole_forces_attract_only_opposing_normals():
    m_pos = np.array([[0.0, 0, 0]])
    m_nrm = np.array([[1.0, 0, 0]])
    o_pos = np.array([[0.02, 0, 0], [0.0, 0.02, 0]])
    o_nrm = np.array([[-1.0, 0, 0], [1.0, 0, 0]])  # facing / same way
    f = pole_forces(m_pos, m_nrm, o_pos, o_nrm, unit=0.01)
    assert f[0] == pytest.approx([np.exp(-2.0), 0.0, 0.0])
    assert np.all(pole_forces(m_pos, m_nrm, o_pos[1:], o_nrm[1:], 0.01) == 0)


def _plan(sim: Simulation, name: str):
    pos = sim.object_pose(name)[0] * 1000
    cands = sim.scanner.candidates
    c = min(cands, key=lambda c: np.hypot(c.x_mm - pos[0], c.y_mm - pos[1]))
    gen = sim.planner.plan(c.model, [o.model for o in cands if o is not c], sim.all_joint_q())
    while True:
        try:
            next(gen)
        except StopIteration as stop:
            return stop.value


@pytest.fixture(scope="module")
def scene():
    sim = Simulation(RobotConfig())
    sim.run_for(0.5)
    yield sim
    sim.close()


@pytest.mark.parametrize("name", ["cube", "standing_cylinder"])
def test_plan_reaches_closure_without_penetration(scene, name):
    q_live = scene.all_joint_q()
    plan = _plan(scene, name)
    assert plan.ok, plan.reason
    assert plan.closure.closed and plan.closure.quality > 0
    assert plan.iterations <= scene.config.autonomous.planner.max_iterations
    # The planner's own record: every accepted posture kept its clearance.
    clearance = scene.config.autonomous.planner.clearance_mm / 1000
    assert min(plan.min_clearance) >= clearance - 1e-6
    # The live robot did not move while planning.
    assert np.allclose(scene.all_joint_q(), q_live, atol=1e-9)
    # Against the real bodies: put the live robot at each accepted posture
    # (kinematics only) and measure its distance to the table and every object.
    c = scene.client_id
    movable = scene._movable
    try:
        for q in plan.path[:: max(1, len(plan.path) // 15)] + [plan.path[-1]]:
            for j, v in zip(movable, q, strict=True):
                p.resetJointState(scene.robot, j, float(v), physicsClientId=c)
            for body in [scene.table] + [ob.body for ob in scene.objects.values()]:
                for cp in p.getClosestPoints(scene.robot, body, 0.0, physicsClientId=c):
                    assert cp[3] < 0 or cp[8] >= -0.0015, (name, body, cp[3], cp[8])
    finally:
        for j, v in zip(movable, q_live, strict=True):
            p.resetJointState(scene.robot, j, float(v), physicsClientId=c)
