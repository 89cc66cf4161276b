"""``telegrasp bench robot``: grasp matrix, move accuracy, real-time factor, cup.

Everything but the real-time factor runs in simulated time (as fast as the
CPU allows); the real-time factor runs :class:`PyBulletRobot` unpaced for a
few seconds while a camera renders through the physics thread's periodic hook
and measures simulated seconds per wall-clock second.

Each grasp trial (posture, object, level, placement) is one unit of
:mod:`telegrasp.shared.fanout` (:func:`grasp_unit`, keyed
``object/posture/Llevel/dx,dy``), so the matrix can be spread over local workers
or a Dask cluster and resumed from its journal; the moves, the real-time factor
(a wall-clock measurement, taken before any worker starts) and the cup check
run in this process.
"""

from __future__ import annotations

import importlib
import importlib.util
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.trials import run_grasp_trial, run_moves
from telegrasp.protocol.commands import Axis, Posture, Translate
from telegrasp.shared.fanout import Done, Unit, failures, fan_out, read_journal
from telegrasp.shared.scenario import Scenario, load_scenario

#: Camera used for the real-time-factor measurement when no project camera
#: (``telegrasp.executor.video.camera.Camera``) is available: the paper's webcam size.
CAMERA_SIZE = (640, 480)
CAMERA_FPS = 30.0

#: Placements of a grasp trial: the object off the gripper axis by up to 1 cm,
#: like an operator whose 5 cm steps and laser cue leave a small error.
OFFSETS_MM: tuple[tuple[float, float], ...] = (
    (0.0, 0.0), (10.0, 0.0), (-10.0, 0.0), (0.0, 10.0), (0.0, -10.0),
    (7.0, 7.0), (-7.0, -7.0),
)

#: Objects of the matrix (the default scenario's names).
MATRIX_OBJECTS = (
    "cube", "standing_cylinder", "lying_cylinder", "apple", "mug", "paper_cup",
    "blob_008", "blob_012", "stick_009",
)

Progress = Callable[[str], None]


def grasp_key(obj: str, posture: Posture, level: int, offset: tuple[float, float]) -> str:
    """The unit key of one grasp trial, e.g. ``cube/p/L2/-7,7``."""
    return f"{obj}/{posture.value}/L{level}/{offset[0]:g},{offset[1]:g}"


def grasp_unit(config: RobotConfig, scenario: Scenario, obj: str, posture: Posture,
               level: int, offset: tuple[float, float]) -> dict[str, Any]:
    """One unit of the matrix: :func:`run_grasp_trial` as a JSON-ready record
    (``success`` is what the matrix counts)."""
    r = run_grasp_trial(config, scenario, obj, posture, level, (offset[0], offset[1]))
    return {"success": r.success, "ok": r.outcome.ok, "reason": r.outcome.reason,
            "lift_mm": r.lift_mm, "slip_mm": r.slip_mm, "shift_mm": r.shift_mm,
            "crushed": r.crushed, "normal_force_n": r.normal_force_n}


def _cells(objects: Iterable[str], postures: Iterable[Posture], levels: Iterable[int]
           ) -> list[tuple[str, Posture, int]]:
    return [(obj, posture, level) for obj in objects for posture in postures
            for level in levels]


def grasp_units(config: RobotConfig, scenario: Scenario, objects: Iterable[str],
                postures: Iterable[Posture], levels: Iterable[int],
                offsets: tuple[tuple[float, float], ...]) -> list[Unit]:
    """One :class:`~telegrasp.shared.fanout.Unit` per trial, in the matrix's order."""
    return [Unit(grasp_key(obj, posture, level, off), grasp_unit,
                 (config, scenario, obj, posture, level, (float(off[0]), float(off[1]))))
            for obj, posture, level in _cells(objects, postures, levels) for off in offsets]


def grasp_header(config: RobotConfig, scenario: Scenario, objects: Iterable[str],
                 postures: Iterable[Posture], levels: Iterable[int],
                 offsets: tuple[tuple[float, float], ...]) -> dict[str, Any]:
    """Every setting the trials depend on: the journal's header, so that ``--resume``
    refuses the journal of another sweep."""
    return {"bench": "robot", "config": config.model_dump(mode="json"),
            "scenario": scenario.model_dump(mode="json"), "objects": list(objects),
            "postures": [p.value for p in postures], "levels": list(levels),
            "offsets_mm": [list(o) for o in offsets]}


def run_grasp_trials(
    config: RobotConfig,
    scenario: Scenario,
    objects: Iterable[str] = MATRIX_OBJECTS,
    postures: Iterable[Posture] = tuple(Posture),
    levels: Iterable[int] = (1, 2, 3),
    offsets: tuple[tuple[float, float], ...] = OFFSETS_MM,
    progress: Progress | None = None,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    journal: Path | None = None,
    resume: Path | None = None,
    run: Callable[..., list[Done]] = fan_out,
) -> list[Done]:
    """Every trial of the matrix through ``run`` (:func:`~telegrasp.shared.fanout.fan_out`
    with ``workers``, ``scheduler``, ``journal``, ``resume``); ``progress`` hears of
    each trial as it finishes."""
    objects, postures, levels = list(objects), list(postures), list(levels)
    cell = {grasp_key(obj, posture, level, off): f"{posture.value} {obj} L{level}"
            for obj, posture, level in _cells(objects, postures, levels) for off in offsets}

    def done(d: Done) -> None:
        if progress:
            progress(cell[d.key] if d.ok else f"{cell[d.key]} failed: {d.error}")

    return run(grasp_units(config, scenario, objects, postures, levels, offsets),
               workers=workers, scheduler=scheduler, journal=journal, resume=resume,
               header=grasp_header(config, scenario, objects, postures, levels, offsets),
               on_done=done, desc="grasp trials")


def grasp_rows(done: list[Done], objects: Iterable[str] = MATRIX_OBJECTS,
               postures: Iterable[Posture] = tuple(Posture), levels: Iterable[int] = (1, 2, 3),
               offsets: tuple[tuple[float, float], ...] = OFFSETS_MM) -> list[dict[str, Any]]:
    """Success counts per (posture, object, level) from the trials ``done``; a trial
    that failed (raised) is not counted in ``trials``."""
    by_key = {d.key: d for d in done}
    rows = []
    for obj, posture, level in _cells(objects, postures, levels):
        ran = [by_key[grasp_key(obj, posture, level, off)] for off in offsets]
        ran = [d for d in ran if d.ok]
        rows.append({"posture": posture.value, "object": obj, "level": level,
                     "trials": len(ran), "successes": sum(bool(d.record["success"])
                                                          for d in ran)})
    return rows


def grasp_matrix(
    config: RobotConfig,
    scenario: Scenario,
    objects: Iterable[str] = MATRIX_OBJECTS,
    postures: Iterable[Posture] = tuple(Posture),
    levels: Iterable[int] = (1, 2, 3),
    offsets: tuple[tuple[float, float], ...] = OFFSETS_MM,
    progress: Progress | None = None,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    journal: Path | None = None,
    resume: Path | None = None,
    run: Callable[..., list[Done]] = fan_out,
) -> list[dict[str, Any]]:
    """Success counts per (posture, object, level) over ``offsets`` (see
    :func:`run_grasp_trials` and :func:`grasp_rows`)."""
    objects, postures, levels = list(objects), list(postures), list(levels)
    done = run_grasp_trials(config, scenario, objects, postures, levels, offsets, progress,
                            workers=workers, scheduler=scheduler, journal=journal,
                            resume=resume, run=run)
    return grasp_rows(done, objects, postures, levels, offsets)


def cup_check(config: RobotConfig, scenario: Scenario, posture: Posture = Posture.THREE_FINGER
              ) -> dict[str, bool]:
    """Paper cup at each level: intact (and held) at 1, crushed at 2 and 3."""
    res = {lv: run_grasp_trial(config, scenario, "paper_cup", posture, lv) for lv in (1, 2, 3)}
    return {
        "level1_intact": (not res[1].crushed) and res[1].outcome.ok,
        "level2_crushed": res[2].crushed,
        "level3_crushed": res[3].crushed,
    }


def move_accuracy(config: RobotConfig) -> dict[str, Any]:
    """Moves of 50 and 100 mm along +-x, +-y, +-z from the start pose."""
    results = run_moves(config)
    return {
        "moves": len(results),
        "all_ok": all(r.outcome.ok for r in results),
        "max_error_mm": max(r.error_mm for r in results),
        "max_duration_s": max(r.duration_s for r in results),
    }


def _default_camera() -> tuple[Callable[[int, float], None], list[int], str]:
    """A 640x480 camera looking at the table, rendered with the EGL plugin."""
    import pybullet as p

    w, h = CAMERA_SIZE
    view = p.computeViewMatrix([0.55, -0.45, 0.55], [0.0, 0.0, 0.05], [0, 0, 1])
    proj = p.computeProjectionMatrixFOV(60.0, w / h, 0.02, 3.0)
    frames = [0]

    def render(cid: int, _t: float) -> None:
        p.getCameraImage(w, h, view, proj, renderer=p.ER_BULLET_HARDWARE_OPENGL,
                         flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=cid)
        frames[0] += 1

    return render, frames, f"built-in {w}x{h} EGL camera"


def realtime_factor(config: RobotConfig, seconds: float = 5.0) -> dict[str, Any]:
    """Simulated s per wall s of the unpaced physics thread with a 30 fps camera.

    The arm keeps moving (translate commands back and forth) so the
    measurement includes motion planning, not only idle stepping.
    """
    from telegrasp.executor.robot.pybullet_robot import PyBulletRobot

    cfg = config.model_copy(update={"realtime": False, "render": True})
    robot = PyBulletRobot(cfg)
    try:
        camera_note, frames, hook = _camera_hook(robot)
        done = threading.Event()
        sign = [1]

        def next_move(_o: object = None) -> None:
            sign[0] = -sign[0]
            done.set()

        t_wall0, t_sim0 = time.monotonic(), robot.sim_time
        while time.monotonic() - t_wall0 < seconds:
            done.clear()
            if robot.execute(Translate(Axis.X, 50 * sign[0]), next_move) is None:
                done.wait(5.0)
            else:
                next_move()
        wall = time.monotonic() - t_wall0
        sim = robot.sim_time - t_sim0
        n_frames = frames() if callable(frames) else 0
    finally:
        robot.close()
    return {
        "realtime_factor": sim / wall,
        "sim_s": sim,
        "wall_s": wall,
        "frames": n_frames,
        "camera": camera_note,
        "camera_fps_sim": n_frames / sim if sim > 0 else 0.0,
    }


def _camera_hook(robot: Any) -> tuple[str, Callable[[], int], Any]:
    """Register the project's camera (``telegrasp.executor.video.camera.Camera``) if it
    exists, else a built-in 640x480 EGL render, on the physics thread at 30 fps."""
    try:
        cam_mod = importlib.import_module("telegrasp.executor.video.camera")
        cfg_mod = importlib.import_module("telegrasp.executor.video.config")
        camera_cls = cam_mod.Camera
        cam_cfg = cfg_mod.CameraConfig()
    except (ImportError, AttributeError):
        render, frames, note = _default_camera()
        robot.add_periodic(CAMERA_FPS, render)
        return note, lambda: frames[0], None
    holder: dict[str, Any] = {}
    count = [0]

    def render_project(cid: int, _t: float) -> None:
        # Built on first use: the camera must be created on the physics thread.
        if "cam" not in holder:
            holder["cam"] = camera_cls(cid, cam_cfg)
        holder["cam"].render()
        count[0] += 1

    robot.add_periodic(CAMERA_FPS, render_project)
    note = (f"telegrasp.executor.video.camera.Camera, renders {cam_cfg.render_width}x"
            f"{cam_cfg.render_height} (EGL={cam_cfg.egl}), output 640x480")
    return note, lambda: count[0], holder


def run_bench(config: RobotConfig, *, quick: bool = False, rtf_seconds: float = 5.0,
              progress: Progress | None = None, objects: Iterable[str] = MATRIX_OBJECTS,
              postures: Iterable[Posture] = tuple(Posture),
              levels: Iterable[int] = (1, 2, 3), workers: int = 1,
              scheduler: str | None = None, journal: Path | None = None,
              resume: Path | None = None,
              run: Callable[..., list[Done]] = fan_out) -> dict[str, Any]:
    """The whole benchmark as one JSON-ready dict.

    The grasp trials are units of ``run`` (:func:`run_grasp_trials`); a trial that failed
    is left out of ``grasp`` and ``grasp_success_rate`` and listed, with its traceback,
    in ``failed_units``.

    Raises
    ------
    FanOutError
        When ``resume`` is not this sweep's journal (before anything runs).
    """
    import os
    import platform

    scenario = load_scenario(config.scenario)
    offsets = OFFSETS_MM[:2] if quick else OFFSETS_MM
    objects, postures, levels = list(objects), list(postures), list(levels)
    if resume is not None:  # refused now, not after the moves and the real-time factor
        read_journal(resume, grasp_header(config, scenario, objects, postures, levels, offsets))
    out: dict[str, Any] = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "processor": platform.processor() or platform.machine()},
        "config": {"physics_hz": config.physics_hz,
                   "solver_iterations": config.solver_iterations,
                   "max_grip_force_n": config.max_grip_force_n},
    }
    t0 = time.monotonic()
    out["move"] = move_accuracy(config)
    if progress:
        progress("moves done")
    # a wall-clock measurement: before any worker competes for the CPU
    rtf = realtime_factor(config, rtf_seconds)
    out["realtime_factor"] = rtf["realtime_factor"]
    out["realtime"] = rtf
    if progress:
        progress(f"real-time factor {rtf['realtime_factor']:.2f}")
    out["cup"] = cup_check(config, scenario)
    done = run_grasp_trials(config, scenario, objects, postures, levels, offsets, progress,
                            workers=workers, scheduler=scheduler, journal=journal,
                            resume=resume, run=run)
    out["grasp"] = grasp_rows(done, objects, postures, levels, offsets)
    total = sum(r["trials"] for r in out["grasp"])
    out["grasp_success_rate"] = sum(r["successes"] for r in out["grasp"]) / max(total, 1)
    out["elapsed_s"] = time.monotonic() - t0
    out["placements_mm"] = [list(o) for o in offsets]
    # trials whose unit raised (left out of grasp and its rate), with the traceback
    out["failed_units"] = failures(done)
    return out


def summarise(rows: list[dict[str, Any]]) -> str:
    """A posture x object table of success counts per level, for humans."""
    objs = sorted({r["object"] for r in rows}, key=list(MATRIX_OBJECTS).index)
    lines = ["object              " + "  ".join(f"{p.value}:L1/L2/L3" for p in Posture)]
    cell = {(r["posture"], r["object"], r["level"]): r for r in rows}
    for o in objs:
        parts = []
        for p in Posture:
            vals = [cell.get((p.value, o, lv)) for lv in (1, 2, 3)]
            parts.append("/".join(f"{v['successes']}" if v else "-" for v in vals).ljust(11))
        lines.append(f"{o:20s}" + "  ".join(parts))
    n = rows[0]["trials"] if rows else 0
    lines.append(f"(successes out of {n} placements each)")
    return "\n".join(lines)


__all__ = ["run_bench", "grasp_matrix", "grasp_unit", "grasp_units", "grasp_rows",
           "grasp_key", "grasp_header", "run_grasp_trials", "cup_check", "move_accuracy",
           "realtime_factor", "summarise", "np"]
