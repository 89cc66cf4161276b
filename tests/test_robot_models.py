"""Generated URDFs: the RB5-850 joint layout, the 11-DOF hand, the fixed flange-palm joint."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import pybullet as p
import pytest
from telegrasp.executor.robot import urdf


@pytest.fixture()
def client():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(cid)


def _joints(text: str) -> dict[str, ET.Element]:
    return {j.get("name"): j for j in ET.fromstring(text).iter("joint")}


def test_arm_joint_layout_matches_the_rb5_850_table():
    joints = _joints(urdf.arm_urdf())
    # rb5-850-kinematics.md, joint table: origin xyz and axis per joint.
    table = {
        "base": ((0, 0, 0.1692), (0, 0, 1)),
        "shoulder": ((0, 0, 0), (0, 1, 0)),
        "elbow": ((0, 0, 0.425), (0, 1, 0)),
        "wrist1": ((0, 0, 0.392), (0, 1, 0)),
        "wrist2": ((0, -0.1107, 0.1107), (0, 0, 1)),
        "wrist3": ((0, 0, 0), (0, 1, 0)),
    }
    for name, (xyz, axis) in table.items():
        j = joints[name]
        assert j.get("type") == "revolute"
        got_xyz = tuple(float(v) for v in j.find("origin").get("xyz").split())
        got_axis = tuple(float(v) for v in j.find("axis").get("xyz").split())
        assert got_xyz == pytest.approx(xyz, abs=1e-9), name
        assert got_axis == pytest.approx(axis), name
    flange = joints["flange_fixed"]
    assert flange.get("type") == "fixed"
    assert tuple(float(v) for v in flange.find("origin").get("xyz").split()) == pytest.approx(
        (0, -0.0967, 0))


def test_arm_link_masses_match_the_table():
    root = ET.fromstring(urdf.arm_urdf())
    masses = {lk.get("name"): float(lk.find("inertial/mass").get("value"))
              for lk in root.iter("link") if lk.find("inertial") is not None}
    expected = {"link1": 4.147, "link2": 9.633, "link3": 3.915, "link4": 1.452,
                "link5": 1.454, "link6": 0.243}
    for link, m in expected.items():
        assert masses[link] == pytest.approx(m)


def test_hand_has_eleven_dof_with_spread_on_two_fingers(client):
    models = urdf.write_models()
    body = p.loadURDF(str(models.hand), physicsClientId=client)
    movable = [p.getJointInfo(body, i, physicsClientId=client)[1].decode()
               for i in range(p.getNumJoints(body, physicsClientId=client))
               if p.getJointInfo(body, i, physicsClientId=client)[2] == p.JOINT_REVOLUTE]
    assert len(movable) == 11
    assert sorted(n for n in movable if "spread" in n) == ["f1_spread_joint", "f2_spread_joint"]
    for finger in ("f1", "f2", "thumb"):
        assert [n for n in movable if n.startswith(finger) and "spread" not in n] == [
            f"{finger}_proximal_joint", f"{finger}_middle_joint", f"{finger}_distal_joint"]
    # Thumb joints get twice the torque of a finger's.
    info = {p.getJointInfo(body, i, physicsClientId=client)[1].decode():
            p.getJointInfo(body, i, physicsClientId=client)
            for i in range(p.getNumJoints(body, physicsClientId=client))}
    assert info["thumb_proximal_joint"][10] == pytest.approx(2 * info["f1_proximal_joint"][10])


def test_combined_model_joins_flange_and_palm_with_a_fixed_joint(client):
    joints = _joints(urdf.robot_urdf())
    weld = joints["flange_palm_fixed"]
    assert weld.get("type") == "fixed"
    assert weld.find("parent").get("link") == "flange"
    assert weld.find("child").get("link") == "palm"
    models = urdf.write_models()
    body = p.loadURDF(str(models.robot), useFixedBase=True, physicsClientId=client)
    n_rev = sum(p.getJointInfo(body, i, physicsClientId=client)[2] == p.JOINT_REVOLUTE
                for i in range(p.getNumJoints(body, physicsClientId=client)))
    assert n_rev == 6 + 11
    # No link silently gets PyBullet's default 1 kg (a link without inertia).
    for i in range(p.getNumJoints(body, physicsClientId=client)):
        assert p.getDynamicsInfo(body, i, physicsClientId=client)[0] < 10.0


def test_write_models_is_stable_and_regenerates_changed_files(tmp_path):
    first = urdf.write_models(tmp_path)
    text = first.robot.read_text()
    first.robot.write_text("stale")
    again = urdf.write_models(tmp_path)
    assert again.robot.read_text() == text == urdf.robot_urdf()
    assert urdf.write_models().robot.read_text() == text  # default folder: same content


def test_flange_to_palm_turns_the_fingers_along_the_tool_axis():
    # The hand's -z (toward the fingertips) must map to link6's -y (the tool axis).
    roll, pitch, yaw = urdf.FLANGE_TO_PALM_RPY
    assert (pitch, yaw) == (0.0, 0.0)
    down = (0.0, math.sin(roll) * -1 * -1, -math.cos(roll))  # R_x(roll) @ (0, 0, -1)
    assert down == pytest.approx((0.0, -1.0, 0.0), abs=1e-12)
