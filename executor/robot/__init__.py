"""The executor's simulated robot: an RB5-850-style arm with an 11-DOF hand in PyBullet.

Modules (imported lazily, so ``import telegrasp.executor.robot`` does not load PyBullet):

- :mod:`telegrasp.executor.robot.config` -- :class:`RobotConfig`, the settings.
- :mod:`telegrasp.executor.robot.urdf` -- the generated arm, hand and combined URDFs.
- :mod:`telegrasp.shared.scenario` -- scenario files (table, objects, boxes).
- :mod:`telegrasp.executor.robot.hand` -- postures and the blind-grasp law (pure).
- :mod:`telegrasp.executor.robot.motion` -- smooth straight-line profile, workspace check (pure).
- :mod:`telegrasp.executor.robot.reasons` -- what this robot means by each reason code.
- :mod:`telegrasp.executor.robot.plant` -- :class:`Plant`, what the command tasks may read
  and ask of the robot, and the data they share with it (no PyBullet).
- :mod:`telegrasp.executor.robot.tasks` -- the command tasks (translate, grasp, release,
  [A,G], [A,P]) and :class:`TaskRunner`, written against the plant only.
- :mod:`telegrasp.executor.robot.scene` -- the PyBullet clients, table, boxes, objects and
  the robot model (joint index, collision groups, crushed shapes).
- :mod:`telegrasp.executor.robot.kinematics` -- the arm: inverse kinematics on the twin,
  straight-line moves, holding and braking.
- :mod:`telegrasp.executor.robot.grip` -- the hand: shaping, guarded close, balancing grip,
  contact sensing, crush detection.
- :mod:`telegrasp.executor.robot.laser` -- the laser pointer's dot.
- :mod:`telegrasp.executor.robot.sensing` -- the autonomous mode's perception, planner and
  planning twin, and the markers of the state report.
- :mod:`telegrasp.executor.robot.sim` -- :class:`Simulation`, which composes them into the
  robot in simulated time (the tasks' plant).
- :mod:`telegrasp.executor.robot.pybullet_robot` -- :class:`PyBulletRobot`, the real-time
  physics thread implementing :class:`telegrasp.protocol.robot_port.Robot`.
- :mod:`telegrasp.executor.robot.trials`, :mod:`telegrasp.executor.robot.bench` -- grasp/move trials
  and the ``telegrasp bench robot`` benchmark.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "RobotConfig": "telegrasp.executor.robot.config",
    "Simulation": "telegrasp.executor.robot.sim",
    "REASONS": "telegrasp.executor.robot.reasons",
    "PyBulletRobot": "telegrasp.executor.robot.pybullet_robot",
    "Scenario": "telegrasp.shared.scenario",
    "ScenarioError": "telegrasp.shared.scenario",
    "load_scenario": "telegrasp.shared.scenario",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'telegrasp.executor.robot' has no attribute {name!r}")
