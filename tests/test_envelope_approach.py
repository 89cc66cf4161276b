"""The envelope grasp of the standing cylinder in the cluttered default scene, at the
operator's pace: the same commands give the same outcome however long the robot
waits between them.

The operator's 5 cm descents from the start height reach 50 mm for the cylinder's
70 mm grasp height. There the open envelope's thumb, whose tip reached 103 mm from
the hand's axis, came down on the cube 100 mm away: every descent left it resting on
the cube, and whether the close then swept the cylinder away or not depended on how
long the hand had waited between commands (simulated time, so an operator's pace or
a loaded machine's). The thumb now opens less far with its middle and distal joints
curled: its tip stays 67 mm from the axis, clear of the cube.
"""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.sim import Simulation
from telegrasp.executor.robot.trials import _run
from telegrasp.protocol.commands import Axis, Grasp, Posture, Release, Translate
from telegrasp.shared.scenario import SCENARIO_DIR, load_scenario

E = Posture.ENVELOPE
#: The rig's commands (a wrong y step corrected on the way), then the open, three
#: 5 cm descents and the grasp at level 2.
MOVES = [(Axis.Y, -50), (Axis.X, -50), (Axis.Y, 50), (Axis.X, 50), (Axis.X, 50), (Axis.X, 50)]


def _approach(idle_s: float) -> tuple[Simulation, set[str]]:
    sim = Simulation(RobotConfig(realtime=False), load_scenario(SCENARIO_DIR / "default.toml"))
    try:
        sim.run_for(0.5)
        for axis, mm in MOVES:
            assert _run(sim, Translate(axis, mm)).ok
            sim.run_for(idle_s)
        assert _run(sim, Release(E)).ok
        sim.run_for(idle_s)
        for _ in range(3):
            assert _run(sim, Translate(Axis.Z, -50)).ok
            sim.run_for(idle_s)
    except BaseException:
        sim.close()  # the caller closes it when the approach went as planned
        raise
    names = {o.body: n for n, o in sim.objects.items()}
    touched = {names[c[2]] for c in p.getContactPoints(bodyA=sim.robot,
                                                        physicsClientId=sim.client_id)
               if c[2] in names}
    return sim, touched


def _grasp_holds(idle_s: float) -> None:
    sim, touched = _approach(idle_s)
    with sim:
        assert np.allclose(sim.grasp_centre()[:2] * 1000, (100.0, 0.0), atol=1.0)
        assert touched == set(), f"the open hand rests on {touched} before the grasp"
        thumb = sim.fingertips(("thumb",))[0]
        assert np.linalg.norm((thumb - sim.grasp_centre())[:2]) * 1000 < 75.0  # cube at 75
        outcome = _run(sim, Grasp(E, 2))
        assert outcome.ok, outcome
        assert sim.state().holding


def test_the_grasp_holds_after_the_pause_that_lost_it() -> None:
    _grasp_holds(0.8)


@pytest.mark.slow
@pytest.mark.parametrize("idle_s", [0.3, 1.5, 2.5])
def test_the_grasp_holds_at_any_pace(idle_s: float) -> None:
    _grasp_holds(idle_s)
