"""The executor's simulated robot: an RB5-850-style arm with an 11-DOF hand in PyBullet.

Modules (imported lazily, so ``import telegrasp.executor.robot`` does not load PyBullet):

- :mod:`telegrasp.executor.robot.config` -- :class:`RobotConfig`, the settings.
- :mod:`telegrasp.executor.robot.urdf` -- the generated arm, hand and combined URDFs.
- :mod:`telegrasp.shared.scenario` -- scenario files (table, objects, boxes).
- :mod:`telegrasp.executor.robot.hand` -- postures and the blind-grasp law (pure).
- :mod:`telegrasp.executor.robot.motion` -- smooth straight-line profile, workspace check (pure).
- :mod:`telegrasp.executor.robot.sim` -- :class:`Simulation`, the core in simulated time.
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
