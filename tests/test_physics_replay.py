"""A physics outcome depends on the commands and the steps they start on, not on the
machine's load.

The live robot (:class:`PyBulletRobot`, real-time pacing) runs the rig's cylinder
approach and grasp beside four CPU-bound processes (two per core here), the
operator's pauses between commands drawn at random; every command takes effect on
a step boundary, and the test records which.  The same commands started on the
same steps in a simulation stepped at full speed, alone, must leave every object
and joint where the loaded run left them: a load that slows the physics thread
only stretches wall time.  (What does change an outcome is the simulated time
between commands, an operator's pace: ``test_envelope_approach.py``.)
"""

from __future__ import annotations

import random
import threading

import numpy as np
import pybullet as p
import pytest
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.pybullet_robot import PyBulletRobot
from telegrasp.executor.robot.sim import Simulation
from telegrasp.lab.soak import Hogs
from telegrasp.protocol.commands import Axis, Command, Grasp, Posture, Release, Translate
from telegrasp.protocol.robot_port import Outcome
from telegrasp.shared.scenario import SCENARIO_DIR, load_scenario

E = Posture.ENVELOPE
COMMANDS: list[Command] = [
    Translate(Axis.Y, -50), Translate(Axis.X, -50), Translate(Axis.Y, 50),
    Translate(Axis.X, 50), Translate(Axis.X, 50), Translate(Axis.X, 50), Release(E),
    Translate(Axis.Z, -50), Translate(Axis.Z, -50), Translate(Axis.Z, -50), Grasp(E, 2),
]
CONFIG = RobotConfig(realtime=True, raise_priority=False, autonomous={"enabled": False})


def _world(sim: Simulation) -> tuple[int, np.ndarray]:
    """The step count and every object's pose and robot joint's angle, as one vector."""
    c = sim.client_id
    parts = []
    for name in sorted(sim.objects):
        pos, orn = sim.object_pose(name)
        parts += [np.asarray(pos), np.asarray(orn)]
    joints = [p.getJointState(sim.robot, j, physicsClientId=c)[0]
              for j in range(p.getNumJoints(sim.robot, physicsClientId=c))]
    parts.append(np.asarray(joints))
    return sim.steps, np.concatenate(parts)


def _live_under_load(seed: int) -> tuple[list[tuple[int, Command]], int, np.ndarray, float]:
    """Run COMMANDS on the live robot beside four hogs; returns each command's start step,
    the world at a step after the last one, and the real-time factor."""
    rng = random.Random(seed)
    started: list[tuple[int, Command]] = []
    dt = CONFIG.dt
    with Hogs(4):
        robot = PyBulletRobot(CONFIG, load_scenario(SCENARIO_DIR / "default.toml"))
        try:
            for cmd in COMMANDS:
                done = threading.Event()
                outcome: list[Outcome] = []

                def verdict(reason: str | None, cmd: Command = cmd) -> None:
                    if reason is None:  # on the physics thread, between two steps
                        started.append((round(robot.sim_time / dt), cmd))

                def finished(o: Outcome, done: threading.Event = done,
                             outcome: list[Outcome] = outcome) -> None:
                    outcome.append(o)
                    done.set()

                robot.submit(cmd, verdict, finished)
                assert done.wait(60.0), f"{cmd} did not finish"
                assert outcome[0].ok, (cmd, outcome[0])
                threading.Event().wait(rng.uniform(0.0, 0.4))  # the operator's pause
            steps, world = robot.call(_world, timeout_s=10.0)  # type: ignore[misc]
            rtf = robot.realtime_factor()
        finally:
            robot.close()
    return started, steps, world, rtf


def _replay(started: list[tuple[int, Command]], steps: int, late: int = -1) -> np.ndarray:
    """The world after ``started`` at full speed, alone (command ``late`` one step late)."""
    with Simulation(CONFIG, load_scenario(SCENARIO_DIR / "default.toml")) as sim:
        for k, (step, cmd) in enumerate(started):
            sim.step(step + (k == late) - sim.steps)
            assert sim.start(cmd) is None, cmd
        sim.step(steps - sim.steps)
        at, world = _world(sim)
    assert at == steps
    return world


@pytest.mark.slow
def test_the_same_commands_on_the_same_steps_leave_the_same_world_under_load() -> None:
    started, steps, loaded, rtf = _live_under_load(seed=1)
    assert [c for _, c in started] == COMMANDS
    diff = float(np.max(np.abs(_replay(started, steps) - loaded)))
    assert diff == 0.0, (f"the loaded run (real-time factor {rtf:.2f}) left the world "
                         f"{diff:.3g} (m, rad) from the same commands at full speed")
    # the comparison sees a difference as small as the open starting one step later
    assert float(np.max(np.abs(_replay(started, steps, late=6) - loaded))) > 1e-5
