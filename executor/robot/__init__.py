"""The executor's simulated robot: an RB5-850-style arm with an 11-DOF hand in PyBullet.

Modules (imported lazily, so ``import executor.robot`` does not load PyBullet):

- :mod:`executor.robot.config` -- :class:`RobotConfig`, the settings.
- :mod:`executor.robot.urdf` -- the generated arm, hand and combined URDFs.
- :mod:`executor.robot.scenario` -- scenario files (table, objects, boxes).
- :mod:`executor.robot.hand` -- postures and the blind-grasp law (pure).
- :mod:`executor.robot.motion` -- smooth straight-line profile, workspace check (pure).
- :mod:`executor.robot.sim` -- :class:`Simulation`, the core in simulated time.
- :mod:`executor.robot.pybullet_robot` -- :class:`PyBulletRobot`, the real-time
  physics thread implementing :class:`executor.interface.Robot`.
- :mod:`executor.robot.trials`, :mod:`executor.robot.bench` -- grasp/move trials
  and the ``telegrasp bench robot`` benchmark.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "RobotConfig": "executor.robot.config",
    "Simulation": "executor.robot.sim",
    "REASONS": "executor.robot.sim",
    "PyBulletRobot": "executor.robot.pybullet_robot",
    "Scenario": "executor.robot.scenario",
    "ScenarioError": "executor.robot.scenario",
    "load_scenario": "executor.robot.scenario",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'executor.robot' has no attribute {name!r}")
