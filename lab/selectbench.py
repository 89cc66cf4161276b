"""The object-selection mode (Reichert et al. 2015) against the substep mode, in simulated time.

``telegrasp bench select`` runs, for each object of the scenario and several
virtual subjects, the selection mode's whole task — select the object by
SSVEP, the executor perceives and plans the grasp on its own, select the box,
it carries the object there — with the live commander's session core, the selection FSM,
the selection operator, the virtual subject with the live decoder, and the
executor's physics, perception and planner, in lockstep in simulated time
(:class:`telegrasp.lab.taskbench.SimulatedSession`).  Beside it, the substep
mode's whole task for the same objects and boxes (same subjects, same
decoder), so the two modes compare on equal terms.

Reported (JSON, last line):

- ``selection_accuracy``: decided selection trials whose block was the one
  the operator looked at (all screens: objects, pages, boxes, go on, stop);
- ``selection_s``: mean gaze window of those decisions, s;
- ``planning_s``: median wall time of the point-pole planner per autonomous
  grasp (this machine), and ``planning_s_max``;
- ``grasp_success_rate``: autonomous grasps aimed at the task's object that
  lifted it (ground truth from the physics);
- ``select_grasp_place_s``: mean time from the first trial to the object at
  rest in its box, over successful runs (simulated s, with the planner's wall
  time on this machine counted as time the robot stands still, as it does in
  the live executor, whose physics thread runs the planner; the perception's
  scans, 130-300 ms after each motion while the robot is at rest, are not
  counted); ``success_rate``;
- ``substep``: the substep mode's ``success_rate`` and ``completion_s`` for
  the same objects; ``per_object``: both modes per object.

The scene is the scenario's whole table in the selection mode (what makes
selection worth having); the substep runs use each object alone with its box,
as ``bench task`` does, since the substep operator steers by the object's
position and other objects would only be in the way of a blind grasp.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from telegrasp.lab import taskbench as tb
from telegrasp.protocol.commands import AutoGrasp, AutoPlace

log = logging.getLogger(__name__)


@dataclass
class SelectRun:
    """One run of the selection mode's whole task."""

    object_name: str
    subject: int
    success: bool
    completion_s: float | None
    outcome: str
    trials: int
    decided: int
    correct: int
    gaze_s: list[float] = field(default_factory=list)
    planning_s: list[float] = field(default_factory=list)
    aimed_grasps: int = 0
    lifted_grasps: int = 0
    commands: list[str] = field(default_factory=list)
    wall_s: float = 0.0


def run_select(object_name: str, setting: tb.Setting, subject: int, scenario_path: Path,
               calibration: Path | None, stopper: Any = None, seed: int = 0,
               max_sim_s: float = 240.0) -> SelectRun:
    """The selection mode's whole task for ``object_name`` on the scenario's full table."""
    from telegrasp.commander.modes import SelectMode
    from telegrasp.commander.operator import SelectOperator, task_from_scenario
    from telegrasp.commander.trials import LoopConfig
    from telegrasp.commander.virtual.config import VirtualSubjectConfig
    from telegrasp.executor.robot.config import RobotConfig
    from telegrasp.executor.robot.sim import Simulation
    from telegrasp.shared.scenario import load_scenario

    wall0 = time.perf_counter()
    scenario = load_scenario(scenario_path)
    spec = scenario.object(object_name)
    box = next(b for b in scenario.boxes if b.name == spec.box)
    task = task_from_scenario(scenario_path, object_name)
    with Simulation(RobotConfig(), scenario) as sim:
        sim.run_for(0.5)  # objects at rest, the first scan done
        z0 = 1000 * float(sim.object_pose(object_name)[0][2])
        mode = SelectMode()
        operator = SelectOperator(task)
        sess = tb.SimulatedSession(sim, tb.decoder_config(setting, calibration),
                                   VirtualSubjectConfig(subject=subject, seed=seed), operator,
                                   mode.initial_state(), LoopConfig(gaze_s=setting.gaze_s),
                                   stopper=stopper, mode=mode)
        run = SelectRun(object_name, subject, False, None, "", 0, 0, 0)
        pending: list[tuple[AutoGrasp, bool]] = []  # grasps sent, and whether at the object
        seen = 0
        try:
            while sess.elapsed < max_sim_s:
                sess.poll()
                for _t, kind, what in sess.events[seen:]:
                    if kind == "send" and isinstance(what, AutoGrasp):
                        pending.append((what, _aims_at(sim, what.obj, object_name)))
                    if kind == "decided":
                        ended, intended = what
                        if ended.outcome == "block" and intended is not None:
                            run.decided += 1
                            run.correct += int(ended.block == intended)
                            run.gaze_s.append(float(ended.gaze_s))
                    if kind != "reply" or not hasattr(what, "ok"):
                        continue
                    cmd = what.command
                    if isinstance(cmd, AutoGrasp):
                        if sim.last_plan is not None:
                            run.planning_s.append(float(sim.last_plan.wall_s))
                        at = next((i for i, (c, _a) in enumerate(pending) if c == cmd), None)
                        if at is not None and pending.pop(at)[1]:
                            run.aimed_grasps += 1
                            run.lifted_grasps += int(bool(what.ok) and _lifted(sim, object_name,
                                                                               z0))
                    if isinstance(cmd, AutoPlace) and what.ok:
                        sess.run_physics_ahead(0.5)
                        if tb.object_in_box(sim, object_name, box):
                            run.success, run.outcome = True, f"in the {box.name} box"
                            run.completion_s = round(sess.elapsed, 2)
                seen = len(sess.events)
                if run.success:
                    break
                if operator.finished and not operator.success:
                    run.outcome = operator.outcome
                    break
            else:
                run.outcome = f"not done in {max_sim_s:.0f} s"
            if not run.success and not run.outcome:
                run.outcome = operator.outcome or "operator finished, object not in its box"
        finally:
            sess.close()
        run.trials = sess.trials
        run.commands = list(sess.commands)
    run.wall_s = round(time.perf_counter() - wall0, 2)
    return run


def _aims_at(sim: Any, candidate_id: int, object_name: str) -> bool:
    """Ground truth (benchmark only): candidate ``candidate_id`` is the task's object."""
    scanner = getattr(sim, "scanner", None)
    if scanner is None:
        return False
    pos = sim.object_pose(object_name)[0]
    for c in scanner.candidates:
        if c.id == candidate_id:
            return math.hypot(c.x_mm - 1000 * pos[0], c.y_mm - 1000 * pos[1]) < 40.0
    return False


def _lifted(sim: Any, name: str, z0_mm: float) -> bool:
    return 1000 * float(sim.object_pose(name)[0][2]) > z0_mm + 50 and sim.state().holding


def _mean(v: list[float]) -> float | None:
    return round(float(np.mean(v)), 3) if v else None


def select_unit(object_name: str, setting: tb.Setting, subject: int, scenario_path: str,
                calibration: str | None, seed: int,
                stopper_file: str | None = None) -> dict[str, Any]:
    """A unit: one run of the selection mode's whole task, as a JSON-ready record."""
    stopper = tb.subject_stopper(setting, calibration, subject, seed, stopper_file)
    r = run_select(object_name, setting, subject, Path(scenario_path),
                   Path(calibration) if calibration else None, stopper, seed=seed)
    return asdict(r)


def _say_unit(say: Callable[[str], None]) -> Callable[[Any], None]:
    def line(d: Any) -> None:
        r = d.record
        if not d.ok:
            say(tb.unit_error_line(d))
        elif "decided" in r:
            say(f"select {r['object_name']} (subject {r['subject']}): {tb.run_result(r)} "
                f"[{r['trials']} trials, {r['decided'] - r['correct']} wrong, "
                f"{r['wall_s']:.1f} s wall]")
        elif "skipped" in r:
            say(f"substep {r['object']} (subject {r['subject']}): set-up failed "
                f"({r['skipped']})")
        else:
            say(f"substep {r['object']} (subject {r['subject']}): {tb.run_result(r)} "
                f"[{r['trials']} trials]")
    return line


def bench_select(out: Path, runs: int = 3, objects: tuple[str, ...] | None = None,
                 setting: tb.Setting | None = None, seed: int = 0,
                 scenario_path: Path | None = None, substep: bool = True,
                 calibration_trials: int = 60,
                 progress: Callable[[str], None] | None = None, *, workers: int = 1,
                 scheduler: str | None = None, journal: Path | None = None,
                 resume: Path | None = None) -> dict[str, Any]:
    """Every object ``runs`` times (virtual subjects 0..runs-1) in both modes; each run is
    a unit of :func:`telegrasp.shared.fanout.fan_out` (see :func:`tb.bench_task`)."""
    from telegrasp.shared.fanout import Unit, failures, fan_out, read_journal
    from telegrasp.shared.scenario import SCENARIO_DIR, load_scenario

    say = progress or (lambda s: None)
    out.mkdir(parents=True, exist_ok=True)
    scenario_path = scenario_path or SCENARIO_DIR / "default.toml"
    scenario = load_scenario(scenario_path)
    setting = setting or tb.default_settings()[1]
    names = objects or tuple(o.name for o in scenario.objects if o.box is not None)
    wall0 = time.perf_counter()
    header = {"bench": "select", "runs": runs, "objects": list(names), "seed": seed,
              "scenario": str(scenario_path), "substep": substep,
              "calibration_trials": calibration_trials,
              "setting": {"name": setting.name, **tb.setting_json(setting)}}
    if resume is not None:
        read_journal(resume, header)
    cals: dict[int, str | None] = {subj: None for subj in range(runs)}
    if tb.needs_calibration(setting):
        tb.calibrate_subjects(out, seed, list(range(runs)), calibration_trials,
                              workers=workers, scheduler=scheduler, progress=say)
        cals = {subj: str(tb.calibration_path(out, seed, subj)) for subj in range(runs)}
    with tb.built_stoppers(out, [(setting, subj) for subj in range(runs)], seed,
                           workers=workers, scheduler=scheduler) as built:
        units = []
        for name in names:
            spec = scenario.object(name)
            box = next(b for b in scenario.boxes if b.name == spec.box)
            pl = tb.Placement(name, (float(spec.position_mm[0]), float(spec.position_mm[1])),
                              (float(box.position_mm[0]), float(box.position_mm[1])))
            for subj in range(runs):
                b = built.get((setting.name, subj))
                units.append(Unit(f"select/{name}/{subj}", select_unit,
                                  (name, setting, subj, str(scenario_path), cals[subj], seed, b),
                                  cost=0.5 * tb.TASK_COST["whole"]))
                if substep:
                    units.append(Unit(f"substep/{name}/{subj}", tb.task_unit,
                                      ("whole", setting, subj, subj, pl, str(scenario_path),
                                       cals[subj], seed, b), cost=tb.TASK_COST["whole"]))
        done = fan_out(units, workers=workers, scheduler=scheduler, journal=journal,
                       resume=resume, header=header, on_done=_say_unit(say), desc="runs")
    rec = {d.key: d.record for d in done if d.ok}

    per_object: dict[str, Any] = {}
    sel_runs: list[dict[str, Any]] = []
    sub_runs: list[dict[str, Any]] = []
    rows: list[dict[str, Any]] = []
    for name in names:
        mine = [rec[k] for subj in range(runs) if (k := f"select/{name}/{subj}") in rec]
        theirs = [r for subj in range(runs)
                  if (r := rec.get(f"substep/{name}/{subj}")) and "skipped" not in r]
        for subj in range(runs):
            r = rec.get(f"select/{name}/{subj}")
            if r is not None:
                rows.append({"mode": "select", "object": name, "subject": subj,
                             "success": r["success"], "completion_s": r["completion_s"],
                             "outcome": r["outcome"], "trials": r["trials"],
                             "commands": r["commands"],
                             "planning_s": [round(p, 3) for p in r["planning_s"]],
                             "wall_s": r["wall_s"]})
            s = rec.get(f"substep/{name}/{subj}")
            if s is not None and "skipped" not in s:
                rows.append({"mode": "substep", "object": name, "subject": subj,
                             "success": s["success"], "completion_s": s["completion_s"],
                             "outcome": s["outcome"], "trials": s["trials"],
                             "commands": s["commands"], "wall_s": s["wall_s"]})
        sel_runs += mine
        sub_runs += theirs
        ok = [r["completion_s"] for r in mine if r["success"] and r["completion_s"] is not None]
        aimed = sum(r["aimed_grasps"] for r in mine)
        per_object[name] = {
            "select": {"runs": len(mine),
                       "success_rate": round(len(ok) / len(mine), 3) if mine else None,
                       "select_grasp_place_s": _mean(ok),
                       "grasp_success_rate": round(sum(r["lifted_grasps"] for r in mine)
                                                   / aimed, 3) if aimed else None,
                       "planning_s": _mean([p for r in mine for p in r["planning_s"]]),
                       "failures": sorted({r["outcome"] for r in mine if not r["success"]})},
            "substep": tb.summarise(theirs) if theirs else None,
        }
    decided = sum(r["decided"] for r in sel_runs)
    plans = [p for r in sel_runs for p in r["planning_s"]]
    aimed = sum(r["aimed_grasps"] for r in sel_runs)
    ok = [r["completion_s"] for r in sel_runs if r["success"] and r["completion_s"] is not None]
    report: dict[str, Any] = {
        "setting": {"name": setting.name, **tb.setting_json(setting)},
        "runs_per_object": runs, "objects": list(names),
        "selection_accuracy": round(sum(r["correct"] for r in sel_runs) / decided, 3)
        if decided else None,
        "selection_s": _mean([g for r in sel_runs for g in r["gaze_s"]]),
        "planning_s": round(float(np.median(plans)), 3) if plans else None,
        "planning_s_max": round(float(np.max(plans)), 3) if plans else None,
        "grasp_success_rate": round(sum(r["lifted_grasps"] for r in sel_runs) / aimed, 3)
        if aimed else None,
        "select_grasp_place_s": _mean(ok),
        "success_rate": round(len(ok) / len(sel_runs), 3) if sel_runs else None,
        "trials_mean": _mean([float(r["trials"]) for r in sel_runs]),
        "substep": tb.summarise(sub_runs) if sub_runs else None,
        "per_object": per_object,
        "failed_units": failures(done),
    }
    report["wall_s"] = round(time.perf_counter() - wall0, 1)
    (out / "select-runs.json").write_text(__import__("json").dumps(rows, indent=1))
    report["files"] = {"runs": str(out / "select-runs.json")}
    if journal is not None:
        report["files"]["journal"] = str(journal)
    return report
