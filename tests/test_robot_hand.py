"""The pure parts: Bae's balancing law, the guarded close, gain regulation, profiles."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from telegrasp.executor.robot.hand import (
    POSTURES,
    FingerAction,
    ForceWindow,
    balance_forces,
    guarded_close_step,
    regulate_gain,
)
from telegrasp.executor.robot.motion import line_point, min_jerk, outside_workspace
from telegrasp.executor.robot.urdf import FINGERS
from telegrasp.protocol.commands import Posture

coords = st.floats(-0.1, 0.1, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(coords, coords, coords), min_size=2, max_size=4, unique=True))
def test_balanced_forces_sum_to_zero_with_no_moment_about_the_centroid(pts):
    points = np.array(pts)
    centroid = points.mean(axis=0)
    # Inward normals pointing at the centroid: the law's forces stay inside the cone.
    normals = centroid - points
    norms = np.linalg.norm(normals, axis=1)
    if np.any(norms < 1e-3):
        return
    normals /= norms[:, None]
    f = balance_forces(points, normals, k=100.0)
    assert np.allclose(f.sum(axis=0), 0.0, atol=1e-9)
    moment = np.cross(points - centroid, f).sum(axis=0)
    assert np.allclose(moment, 0.0, atol=1e-9)


def test_force_outside_the_friction_cone_is_turned_onto_the_normal():
    points = np.array([[0.03, 0.0, 0.0], [-0.03, 0.0, 0.0]])
    # Second finger's surface normal is sideways: pushing toward the centroid would slide.
    normals = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    f = balance_forces(points, normals, k=100.0)
    assert np.allclose(f[0], [-3.0, 0, 0])
    assert np.allclose(f[1], [0, 3.0, 0])  # same magnitude, along its normal


def test_guarded_close_holds_touching_fingers_until_all_touch():
    active = ("f1", "f2", "thumb")
    actions, done = guarded_close_step(
        active, {"f1": True, "f2": False, "thumb": False}, dict.fromkeys(active, False))
    assert actions == {"f1": FingerAction.HOLD, "f2": FingerAction.CLOSE,
                       "thumb": FingerAction.CLOSE}
    assert not done
    _, done = guarded_close_step(active, dict.fromkeys(active, True),
                                 dict.fromkeys(active, False))
    assert done
    # A finger that closed fully without touching also ends its part of the close.
    _, done = guarded_close_step(active, {"f1": True, "f2": True, "thumb": False},
                                 {"f1": False, "f2": False, "thumb": True})
    assert done


def test_gain_regulation_converges_and_is_rate_limited():
    k = 10.0
    stiffness = 0.05  # a toy plant: force = k * 0.05
    for _ in range(400):
        k = regulate_gain(k, target_n=15.0, measured_n=k * stiffness)
    assert k * stiffness == pytest.approx(15.0, rel=0.01)
    assert regulate_gain(10.0, 1.0, 1000.0) == pytest.approx(9.0)  # a spike: at most -10 %


def test_force_window_smooths_a_spike():
    w = ForceWindow(12)
    for _ in range(11):
        w.push(5.0)
    assert w.push(60.0) < 10.0


def test_postures_table_is_complete():
    assert set(POSTURES) == set(Posture)
    for posture, spec in POSTURES.items():
        assert set(spec.open_shape) == set(FINGERS), posture
        assert len(spec.active) >= 2, posture
    assert POSTURES[Posture.PINCH].active == ("f1", "f2")
    # The thumb opposes two fingers in the parallel and envelope postures.
    for posture in (Posture.PARALLEL, Posture.ENVELOPE):
        share = POSTURES[posture].torque_share
        assert share["thumb"] == pytest.approx(2 * share["f1"])


def test_min_jerk_profile_and_line():
    assert min_jerk(0.0) == 0.0 and min_jerk(1.0) == 1.0 and min_jerk(0.5) == 0.5
    eps = 1e-4
    assert (min_jerk(eps) - min_jerk(0.0)) / eps < 1e-6  # zero start velocity
    a, b = np.zeros(3), np.array([0.1, 0.0, 0.0])
    mid = line_point(a, b, 0.3, 0.75)
    assert mid[1] == mid[2] == 0.0 and 0.0 < mid[0] < 0.1  # on the straight line


def test_workspace_check_names_the_axis():
    lo, hi = (-250, -250, 20), (250, 250, 420)
    assert outside_workspace((0, 0, 200), lo, hi) is None
    assert "y" in outside_workspace((0, 300, 200), lo, hi)
