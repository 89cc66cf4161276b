"""Blind grasps in simulated time: the posture x object x level matrix, the paper
cup, an empty grasp, and release into a box.

The matrix below is the specification: for each cell the expected result and
the one-line reason why that is what physics should give with this hand.
``HOLD``: the object is lifted at least 10 cm and moves less than 5 mm in the
hand.  ``CRUSH``: the cup is crushed.  ``FAIL``: the grasp is expected not to
hold (no cell is expected to fail at present: with a smooth ascent even
level 1 carries the heaviest object).  Cells left out have no firm
expectation (the result depends on the exact placement); the benchmark
measures them all over seven placements.
"""

from __future__ import annotations

import pytest
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.sim import Simulation
from telegrasp.executor.robot.trials import run_grasp_trial
from telegrasp.protocol.commands import Axis, Grasp, Posture, Release, Translate
from telegrasp.protocol.robot_port import Outcome
from telegrasp.shared.scenario import SCENARIO_DIR, BoxSpec, load_scenario

HOLD, CRUSH, FAIL = "hold", "crush", "fail"
G, P, M, E = Posture.THREE_FINGER, Posture.PARALLEL, Posture.PINCH, Posture.ENVELOPE

#: Level 1's 6 N summed normal force with friction 1.2 x 0.9 = 1.08 (Bullet
#: multiplies the two coefficients) carries about 6.5 N of weight, more than
#: twice the heaviest object (mug, 300 g, 2.9 N), so level 1 holds every
#: object a posture grips squarely, provided the ascent is smooth.
_L1 = "6 N x mu 1.08 ~ 6.5 N of friction > weight"

#: (posture, object, level) -> (expected result, why).  Levels ask for a
#: summed normal force of 6, 15 and 30 N (max_grip_force_n = 30).  Friction:
#: finger links 1.2, objects 0.9.
EXPECTED: dict[tuple[Posture, str, int], tuple[str, str]] = {
    # Paper cup, 20 g, strength 10 N (Kim et al. 2023, Fig. 7).
    (G, "paper_cup", 1): (HOLD, "6 N carries 20 g many times over, below the 10 N strength"),
    (P, "paper_cup", 1): (HOLD, "6 N carries 20 g many times over, below the 10 N strength"),
    (M, "paper_cup", 1): (HOLD, "6 N carries 20 g many times over, below the 10 N strength"),
    (E, "paper_cup", 1): (HOLD, "the wrap at 6 N carries 20 g, below the 10 N strength"),
    (G, "paper_cup", 2): (CRUSH, "15 N exceeds the cup's 10 N strength"),
    (P, "paper_cup", 2): (CRUSH, "15 N exceeds the cup's 10 N strength"),
    (M, "paper_cup", 2): (CRUSH, "15 N exceeds the cup's 10 N strength"),
    (E, "paper_cup", 2): (CRUSH, "15 N exceeds the cup's 10 N strength"),
    (G, "paper_cup", 3): (CRUSH, "30 N exceeds the cup's 10 N strength"),
    (P, "paper_cup", 3): (CRUSH, "30 N exceeds the cup's 10 N strength"),
    (M, "paper_cup", 3): (CRUSH, "30 N exceeds the cup's 10 N strength"),
    (E, "paper_cup", 3): (CRUSH, "30 N exceeds the cup's 10 N strength"),
    # Cube, 150 g (1.5 N), flat faces.
    (G, "cube", 1): (HOLD, _L1 + " (1.5 N)"),
    (P, "cube", 1): (HOLD, "flat pads on flat faces; " + _L1 + " (1.5 N)"),
    (M, "cube", 1): (HOLD, "two opposed tips on flat faces; " + _L1 + " (1.5 N)"),
    (P, "cube", 2): (HOLD, "flat pads on flat faces (the paper's choice for boxes)"),
    (P, "cube", 3): (HOLD, "flat pads on flat faces (the paper's choice for boxes)"),
    (M, "cube", 2): (HOLD, "two opposed fingers press flat faces squarely"),
    # Standing cylinder, 200 g (2.0 N), 28 mm radius.
    (G, "standing_cylinder", 1): (HOLD, "three fingers at 120 deg centre a round section; " + _L1),
    (P, "standing_cylinder", 1): (HOLD, "opposed pads on a round section; " + _L1 + " (2.0 N)"),
    (M, "standing_cylinder", 1): (HOLD, "opposed tips on a diameter; " + _L1 + " (2.0 N)"),
    (E, "standing_cylinder", 1): (HOLD, "the wrap (the paper's cylinder grasp); " + _L1),
    (P, "standing_cylinder", 2): (HOLD, "opposed pads on a round section; 15 N"),
    (E, "standing_cylinder", 2): (HOLD, "the wrap (the paper's cylinder grasp) at 15 N"),
    (G, "standing_cylinder", 3): (HOLD, "three fingers centre a round section; 30 N"),
    (M, "standing_cylinder", 2): (HOLD, "opposed tips on a diameter; 15 N"),
    (M, "standing_cylinder", 3): (HOLD, "opposed tips on a diameter; 30 N"),
    # Apple: a 37 mm sphere, 180 g (1.8 N).
    (G, "apple", 1): (HOLD, "three fingers cage a sphere; " + _L1 + " (1.8 N)"),
    (P, "apple", 1): (HOLD, "opposed pads on a sphere's diameter; " + _L1 + " (1.8 N)"),
    (M, "apple", 1): (HOLD, "opposed tips on a sphere's diameter; " + _L1 + " (1.8 N)"),
    (E, "apple", 1): (HOLD, "the wrap cages a sphere; " + _L1 + " (1.8 N)"),
    (G, "apple", 2): (HOLD, "three fingers cage a sphere at 15 N"),
    (G, "apple", 3): (HOLD, "three fingers cage a sphere at 30 N"),
    (P, "apple", 2): (HOLD, "opposed pads on a sphere's diameter at 15 N"),
    (E, "apple", 2): (HOLD, "the wrap cages a sphere at 15 N"),
    # Mug, 300 g (2.9 N), the heaviest; its handle is on the +x side.
    (G, "mug", 1): (HOLD, "three fingers centre the round body; " + _L1 + " (2.9 N)"),
    (M, "mug", 1): (HOLD, "opposed tips on the body's diameter; " + _L1 + " (2.9 N)"),
    (G, "mug", 3): (HOLD, "three fingers centre the round body; 30 N"),
    (M, "mug", 3): (HOLD, "opposed tips on the body's diameter; 30 N"),
    # Objects nobody modelled (pybullet_data random_urdfs).
    (G, "blob_012", 3): (HOLD, "three fingers find opposing contacts on a 100 g blob; 30 N"),
    (M, "blob_012", 2): (HOLD, "two opposed tips on a 100 g blob; 15 N"),
    (P, "stick_009", 2): (HOLD, "the thin 60 g stick lies across the parallel pads; 15 N"),
}

#: The reduced matrix of the default test run (the full one is marked slow).
QUICK = [
    (G, "paper_cup", 1), (P, "cube", 2), (P, "cube", 1), (E, "standing_cylinder", 2),
    (M, "standing_cylinder", 1), (G, "standing_cylinder", 3), (G, "apple", 2), (G, "mug", 1),
    (G, "mug", 3), (G, "blob_012", 3), (P, "stick_009", 2),
]


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(SCENARIO_DIR / "default.toml")


def _check(result, cell: tuple[str, str]) -> None:
    expected, why = cell
    detail = (f"expected {expected} ({why}): {result.outcome} lift {result.lift_mm:.1f} mm "
              f"slip {result.slip_mm:.1f} mm crushed {result.crushed}")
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
def test_grasp_matrix_full(scenario, cell, offset, request):
    posture, obj, level = cell
    if (cell, offset) == ((M, "standing_cylinder", 3), (0.0, 0.0)):
        # Known marginal cell: held and lifted 131 mm everywhere, but on some CPUs (AMD EPYC
        # here; not on the Intel Xeon the figures came from) the cylinder pivots about the
        # axis through the two tips during the ascent, 8.2 mm at its centre, which the slip
        # limit counts. Two point contacts resist that rotation only by torsional friction.
        request.applymarker(pytest.mark.xfail(
            reason="pinch at 30 N, centred: the cylinder may pivot about the tip axis "
                   "(CPU-dependent floating point)", strict=False))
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
