"""Blind grasps in simulated time: the posture x object x level matrix, the paper
cup, an empty grasp, and release into a box.

The matrix below is the specification: for each cell the expected result and,
in the comment beside its group, why that is what physics should give with
this hand.  ``HOLD``: the object is lifted at least 10 cm and moves less than
5 mm in the hand.  ``CRUSH``: the cup is crushed.  ``FAIL``: the grasp is
expected not to hold (the object slips or is pushed out).  Cells left out have
no firm expectation (the result depends on the exact placement); the benchmark
measures them all over seven placements.
"""

from __future__ import annotations

import pytest

from executor.interface import Outcome
from executor.robot.config import SCENARIO_DIR, RobotConfig
from executor.robot.scenario import BoxSpec, load_scenario
from executor.robot.sim import Simulation
from executor.robot.trials import run_grasp_trial
from protocol.commands import Axis, Grasp, Posture, Release, Translate

HOLD, CRUSH, FAIL = "hold", "crush", "fail"
G, P, M, E = Posture.THREE_FINGER, Posture.PARALLEL, Posture.PINCH, Posture.ENVELOPE

#: (posture, object, level) -> expected result.  Levels ask for a summed
#: normal force of 6, 15 and 30 N (max_grip_force_n = 30).  Friction: finger
#: links 1.2, objects 0.9.
EXPECTED: dict[tuple[Posture, str, int], str] = {
    # Paper cup, 20 g, strength 10 N: at level 1 (6 N) every posture holds it
    # (6 N of squeeze carries 20 g many times over) and it stays intact; 15 N
    # and 30 N exceed its strength, so it is crushed whatever the posture
    # (Kim et al. 2023, Fig. 7: only the minimum force keeps its shape).  The
    # envelope wraps the tapered cup and lets it shift by about the 5 mm
    # limit at level 1, so that cell has no firm expectation.
    (G, "paper_cup", 1): HOLD, (P, "paper_cup", 1): HOLD, (M, "paper_cup", 1): HOLD,
    (G, "paper_cup", 2): CRUSH, (P, "paper_cup", 2): CRUSH, (M, "paper_cup", 2): CRUSH,
    (E, "paper_cup", 2): CRUSH,
    (G, "paper_cup", 3): CRUSH, (P, "paper_cup", 3): CRUSH, (M, "paper_cup", 3): CRUSH,
    (E, "paper_cup", 3): CRUSH,
    # Minimum force on the heavier objects (cube 150 g, standing cylinder
    # 200 g, mug 300 g): 6 N summed over two or three small fingertip/pad
    # contacts lets them slide down through the fingers during the ascent
    # (the contacts stay put on the fingertips while the object slides), so
    # level 1 is for light or fragile things, as in the paper.
    (G, "cube", 1): FAIL, (P, "cube", 1): FAIL, (M, "cube", 1): FAIL,
    (G, "standing_cylinder", 1): FAIL, (P, "standing_cylinder", 1): FAIL,
    (M, "standing_cylinder", 1): FAIL, (E, "standing_cylinder", 1): FAIL,
    (G, "mug", 1): FAIL, (P, "mug", 1): FAIL, (M, "mug", 1): FAIL, (E, "mug", 1): FAIL,
    # Cube: flat faces suit the parallel posture's flat pads (the paper's
    # choice for boxes), which hold it from the moderate level up; the pinch's
    # two opposed fingers also press flat faces squarely at 15 N.
    (P, "cube", 2): HOLD, (P, "cube", 3): HOLD, (M, "cube", 2): HOLD,
    # Standing cylinder: the envelope wrap (the paper's choice for
    # cylinders) holds it at 15 N; three fingers at 120 degrees centre on a
    # round section and hold it at 30 N; the pinch's opposed pair from 15 N.
    (E, "standing_cylinder", 2): HOLD, (G, "standing_cylinder", 3): HOLD,
    (M, "standing_cylinder", 2): HOLD, (M, "standing_cylinder", 3): HOLD,
    # Apple (a 37 mm sphere, 180 g): three fingers, the parallel pads and the
    # envelope wrap all cage a sphere at 15 N; three fingers also at 30 N.
    (G, "apple", 2): HOLD, (G, "apple", 3): HOLD, (P, "apple", 2): HOLD,
    (E, "apple", 2): HOLD,
    # Mug, 300 g, the heaviest: three fingers at full force carry it, and the
    # pinch's two opposed fingers at full force.
    (G, "mug", 3): HOLD, (M, "mug", 3): HOLD,
    # Objects nobody modelled (pybullet_data random_urdfs): three fingers from
    # above find opposing contacts on an irregular blob (100 g) at 30 N, the
    # pinch at 15 N; the thin stick (60 g) lies across the parallel pads.
    (G, "blob_012", 3): HOLD, (M, "blob_012", 2): HOLD, (P, "stick_009", 2): HOLD,
}

#: The reduced matrix of the default test run (the full one is marked slow).
QUICK = [
    (G, "paper_cup", 1), (P, "cube", 2), (P, "cube", 1), (E, "standing_cylinder", 2),
    (G, "standing_cylinder", 3), (G, "apple", 2), (G, "mug", 1), (G, "mug", 3),
    (G, "blob_012", 3), (P, "stick_009", 2),
]


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(SCENARIO_DIR / "default.toml")


def _check(result, expected: str) -> None:
    detail = (f"{result.outcome} lift {result.lift_mm:.1f} mm slip {result.slip_mm:.1f} mm "
              f"crushed {result.crushed}")
    if expected == HOLD:
        assert result.success, detail
        assert result.outcome.ok and result.outcome.reason is None, detail
    elif expected == CRUSH:
        assert result.crushed, detail
        assert result.outcome.reason == "CRUSHED", detail
    else:
        assert not result.success, detail


@pytest.mark.parametrize("cell", QUICK, ids=lambda c: f"{c[0].value}-{c[1]}-L{c[2]}")
def test_grasp_matrix_reduced(scenario, cell):
    posture, obj, level = cell
    result = run_grasp_trial(RobotConfig(), scenario, obj, posture, level)
    _check(result, EXPECTED[cell])


@pytest.mark.slow
@pytest.mark.parametrize("cell", sorted(EXPECTED, key=lambda c: (c[1], c[0].value, c[2])),
                         ids=lambda c: f"{c[0].value}-{c[1]}-L{c[2]}")
@pytest.mark.parametrize("offset", [(0.0, 0.0), (8.0, 0.0)], ids=["centred", "off8mm"])
def test_grasp_matrix_full(scenario, cell, offset):
    posture, obj, level = cell
    result = run_grasp_trial(RobotConfig(), scenario, obj, posture, level, offset)
    _check(result, EXPECTED[cell])


@pytest.mark.parametrize("level, crushed", [(1, False), (2, True), (3, True)])
def test_paper_cup_survives_only_the_minimum_level(scenario, level, crushed):
    result = run_grasp_trial(RobotConfig(), scenario, "paper_cup", G, level)
    assert result.crushed is crushed
    if crushed:
        assert result.outcome == Outcome(False, "CRUSHED", result.outcome.detail)
    else:
        assert result.success


def test_crush_is_logged_and_reported_in_state(scenario):
    with Simulation(RobotConfig(), scenario.only("paper_cup", (0, 0))) as sim:
        sim.run_for(0.3)
        sim.teleport((0, 0, scenario.object("paper_cup").grasp_height_mm))
        got: list[Outcome] = []
        assert sim.start(Grasp(G, 3), got.append) is None
        sim.run_until_idle(10)
        assert got[0].reason == "CRUSHED"
        assert sim.state().crushed and sim.state().grip == 3
        assert [name for _, name, _ in sim.crush_log] == ["paper_cup"]
        assert sim.crush_log[0][2] > scenario.object("paper_cup").strength_n


def test_grasp_of_nothing_reports_not_holding(scenario):
    scene = scenario.model_copy(update={"objects": (), "boxes": ()})
    with Simulation(RobotConfig(), scene) as sim:
        sim.teleport((0, 0, 60))
        got: list[Outcome] = []
        assert sim.start(Grasp(P, 2), got.append) is None
        assert sim.run_until_idle(10)
        assert got == [got[0]] and got[0].reason == "GRASP_EMPTY" and not got[0].ok
        st = sim.state()
        assert not st.holding and not st.crushed
        assert st.z_mm == pytest.approx(200, abs=2)  # ascended anyway


def test_release_drops_the_object_into_the_box_below(scenario):
    cube = scenario.object("cube").model_copy(update={"position_mm": (0, 0), "box": "toys"})
    box = BoxSpec(name="toys", position_mm=(0, 200), size_mm=(170, 170, 60))
    scene = scenario.model_copy(update={"objects": (cube,), "boxes": (box,)})
    with Simulation(RobotConfig(), scene) as sim:
        sim.run_for(0.3)
        sim.teleport((0, 0, cube.grasp_height_mm))
        for cmd in (Release(P), Grasp(P, 3), Translate(Axis.Y, 100), Translate(Axis.Y, 100)):
            got: list[Outcome] = []
            assert sim.start(cmd, got.append) is None, cmd
            assert sim.run_until_idle(10)
            assert got[0].ok, (cmd, got)
        assert sim.state().holding
        assert sim.start(Release(P)) is None
        sim.run_until_idle(5)
        sim.run_for(1.0)
        pos, _ = sim.object_pose("cube")
        assert not sim.state().holding and sim.state().grip == 0
        assert abs(pos[0]) < 0.085 - 0.025 and abs(pos[1] - 0.2) < 0.085 - 0.025
        assert pos[2] < 0.06  # inside, below the walls' top


def test_stop_during_grasp_keeps_the_grip(scenario):
    with Simulation(RobotConfig(), scenario.only("cube", (0, 0))) as sim:
        sim.run_for(0.3)
        sim.teleport((0, 0, scenario.object("cube").grasp_height_mm))
        sim.start(Release(P))
        sim.run_until_idle()
        got: list[Outcome] = []
        sim.start(Grasp(P, 3), got.append)
        while sim.grasp_centre()[2] < 0.1:  # stop half-way up the ascent
            sim.step()
        sim.halt("WATCHDOG", "test")
        assert got[0].reason == "WATCHDOG"
        z_obj = sim.object_pose("cube")[0][2]
        sim.run_for(1.0)
        assert sim.object_pose("cube")[0][2] == pytest.approx(z_obj, abs=0.005)  # still held
        assert sim.state().holding
