"""Benchmark of the autonomous mode: perceive -> plan -> execute -> place, per object.

:func:`bench_autonomous` runs, for every object of a scenario, a fresh
simulation (simulated time), finds the object among the perception's
candidates (the benchmark alone uses the ground truth to say which candidate
is which), sends ``[A,G,id]`` and, when it holds, ``[A,P,box]`` with the
scenario's box for that object, and measures the result against the
simulation's ground truth.  No CLI here: ``telegrasp bench`` wires it.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.sim import Simulation
from telegrasp.protocol.commands import AutoGrasp, AutoPlace, Command
from telegrasp.protocol.robot_port import Outcome
from telegrasp.shared.scenario import Scenario, load_scenario


def _run(sim: Simulation, command: Command, timeout_s: float) -> tuple[Outcome, float]:
    got: list[Outcome] = []
    t0 = sim.time
    refusal = sim.start(command, got.append)
    if refusal is not None:
        return Outcome(False, refusal, "refused"), 0.0
    end = sim.time + timeout_s
    while not got and sim.time < end:
        sim.step()
    if not got:
        return Outcome(False, "TIMEOUT", f"no outcome in {timeout_s} s"), sim.time - t0
    return got[0], sim.time - t0


def bench_autonomous(config: RobotConfig | None = None, scenario: Scenario | None = None,
                     objects: list[str] | None = None, settle_s: float = 0.5,
                     timeout_s: float = 40.0) -> dict[str, Any]:
    """Autonomous grasp and place of each scenario object, one fresh scene each.

    Parameters
    ----------
    config : RobotConfig, optional
        Robot settings (default: the defaults, autonomous mode on).
    scenario : Scenario, optional
        The scene (default: ``config.scenario``).
    objects : list of str, optional
        Object names to run (default: all).
    settle_s : float
        Simulated seconds before the first command (objects at rest, rescan done).
    timeout_s : float
        Longest simulated time per command, s.

    Returns
    -------
    dict
        ``{"objects": {name: {...}}, "summary": {...}}``.  Per object:
        ``candidate`` (id or None), ``planning_s`` (wall time of the
        planner), ``plan_iterations``, ``closure_quality``, ``grasp_outcome``
        (reason or "ok"), ``grasped`` (held and lifted >= 50 mm),
        ``placed`` (at rest inside its box), ``execute_s`` (simulated time of
        the grasp command, planning included), ``place_s`` (simulated),
        ``select_free_s`` (grasp + place, simulated), ``wall_s``.
    """
    cfg = config or RobotConfig()
    scene = scenario or load_scenario(cfg.scenario)
    names = objects or [o.name for o in scene.objects]
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        w0 = time.perf_counter()
        row: dict[str, Any] = {"candidate": None, "planning_s": None, "plan_iterations": 0,
                               "closure_quality": 0.0, "grasp_outcome": None, "grasped": False,
                               "placed": False, "execute_s": None, "place_s": None,
                               "select_free_s": None}
        with Simulation(cfg, scene) as sim:
            sim.run_for(settle_s)
            if sim.scanner is None:
                raise ValueError("the autonomous mode is switched off in this config")
            pos = sim.object_pose(name)[0]
            cands = sim.scanner.candidates
            if cands:
                best = min(cands, key=lambda c: np.hypot(c.x_mm - pos[0] * 1000,
                                                         c.y_mm - pos[1] * 1000))
                if np.hypot(best.x_mm - pos[0] * 1000, best.y_mm - pos[1] * 1000) < 40:
                    row["candidate"] = best.id
            if row["candidate"] is not None:
                outcome, t_grasp = _run(sim, AutoGrasp(row["candidate"]), timeout_s)
                plan = sim.last_plan
                if plan is not None:
                    row["planning_s"] = round(plan.wall_s, 3)
                    row["plan_iterations"] = plan.iterations
                    row["closure_quality"] = round(plan.closure.quality, 4) if plan.closure \
                        else 0.0
                row["grasp_outcome"] = "ok" if outcome.ok else outcome.reason
                row["execute_s"] = round(t_grasp, 2)
                lifted = sim.object_pose(name)[0][2] - pos[2]
                row["grasped"] = bool(outcome.ok and lifted > 0.05)
                spec = scene.object(name)
                if row["grasped"] and spec.box is not None:
                    idx = [b.name for b in scene.boxes].index(spec.box)
                    box = scene.boxes[idx]
                    placed, t_place = _run(sim, AutoPlace(idx + 1), timeout_s)
                    sim.run_for(0.5)
                    x, y, z = sim.object_pose(name)[0] * 1000
                    row["place_s"] = round(t_place, 2)
                    row["placed"] = bool(
                        placed.ok and abs(x - box.position_mm[0]) < box.size_mm[0] / 2
                        and abs(y - box.position_mm[1]) < box.size_mm[1] / 2
                        and z < box.size_mm[2])
                    if row["placed"]:
                        row["select_free_s"] = round(t_grasp + t_place, 2)
        row["wall_s"] = round(time.perf_counter() - w0, 2)
        out[name] = row
    planned = [r["planning_s"] for r in out.values() if r["planning_s"] is not None]
    summary = {
        "objects": len(out),
        "found": sum(r["candidate"] is not None for r in out.values()),
        "grasped": sum(r["grasped"] for r in out.values()),
        "placed": sum(r["placed"] for r in out.values()),
        "planning_s_median": round(float(np.median(planned)), 3) if planned else None,
        "planning_s_max": round(float(np.max(planned)), 3) if planned else None,
    }
    return {"objects": out, "summary": summary}
