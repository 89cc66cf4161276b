"""The experiments, in simulated time.

``telegrasp bench task``: the paper's Tasks 1-4 and the whole task (Kim et al.
2023, Table 3).  ``telegrasp bench select``: the object-selection mode
(Reichert et al. 2015) beside the substep mode.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated, Any

import typer
from telegrasp.shared.report import emit_json


def _table(report: dict[str, Any]) -> str:
    from telegrasp.lab.taskbench import PAPER_TABLE3, TASKS

    names = [n for n in ("paper", "best") if n in report]
    head = f"{'task':8s}" + "".join(f" | {n + ' success':>14s} {n + ' time':>11s}"
                                    for n in ["Table 3", *names])
    lines = [head, "-" * len(head)]
    for t in TASKS:
        if not any(t in report[n] for n in names):
            continue
        row = f"{t:8s}"
        for src in [PAPER_TABLE3, *(report[n] for n in names)]:
            d = src.get(t, {})
            sr, ct = d.get("success_rate"), d.get("completion_s")
            row += f" | {'-' if sr is None else f'{100 * sr:.1f} %':>14s} " \
                   f"{'-' if ct is None else f'{ct:.1f} s':>11s}"
        lines.append(row)
    return "\n".join(lines)


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``bench task`` and ``bench select``."""
    del app
    register_select(bench)

    @bench.command("task")
    def bench_task(
        json_path: Annotated[Path | None, typer.Option(
            "--json", help="Also write the report here.")] = None,
        out: Annotated[Path, typer.Option(
            "--out", help="Folder for the calibrations, the per-run list and the plot.")] =
            Path("bench-task"),
        runs: Annotated[int, typer.Option(
            "--runs", min=1, max=200, help="Runs per task and setting (run i uses virtual "
            "subject i mod --subjects and the i-th random placement).")] = 10,
        subjects: Annotated[int, typer.Option(
            "--subjects", min=1, max=100, help="Virtual subjects (the paper had 10).")] = 10,
        tasks: Annotated[str, typer.Option(
            "--tasks", help="Comma-separated: task1, task2, task3, task4, whole.")] =
            "task1,task2,task3,task4,whole",
        settings: Annotated[str, typer.Option(
            "--settings", help="Comma-separated: paper (standard CCA, 4 s) and/or best "
            "(TDCA, dynamic stopping up to --best-gaze-s).")] = "paper,best",
        best_gaze_s: Annotated[float, typer.Option(
            "--best-gaze-s", min=0.5, max=8.0, help="Longest gaze window of the best "
            "setting, s.")] = 2.0,
        seed: Annotated[int, typer.Option(
            "--seed", min=0, help="Seed of the placements and of the virtual subjects.")] = 0,
        verbose: Annotated[bool, typer.Option(
            "--verbose", "-v", help="Log the loop's and the robot's progress.")] = False,
    ) -> None:
        """Tasks 1-4 and the whole task with the virtual-subject population, in simulated time.

        Runs the trial loop's core, the substep FSM, the simulated operator, the
        virtual subject with the live filters and decoder, and the executor's
        PyBullet robot, in lockstep in simulated time; objects and boxes are
        placed at random on the 5 cm grid.  Prints progress, a table beside the
        paper's Table 3, then the report as JSON (keys ``paper`` and ``best``,
        each ``{task1..task4, whole}`` of ``{runs, success_rate, completion_s}``).
        """
        from telegrasp.lab.taskbench import TASKS, default_settings
        from telegrasp.lab.taskbench import bench_task as run

        logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                            format="%(levelname)s %(name)s: %(message)s")
        chosen = tuple(t.strip() for t in tasks.split(",") if t.strip())
        bad = [t for t in chosen if t not in TASKS]
        if bad or not chosen:
            raise typer.BadParameter(f"unknown task(s) {bad}; choose from {list(TASKS)}",
                                     param_hint="--tasks")
        known = {s.name: s for s in default_settings(best_gaze_s)}
        names = [s.strip() for s in settings.split(",") if s.strip()]
        bad = [n for n in names if n not in known]
        if bad or not names:
            raise typer.BadParameter(f"unknown setting(s) {bad}; choose from {list(known)}",
                                     param_hint="--settings")
        report = run(out, runs=runs, tasks=chosen, settings=tuple(known[n] for n in names),
                     subjects=subjects, seed=seed,
                     progress=lambda s: typer.echo(s, err=True))
        typer.echo(_table(report), err=True)
        if "goal" in report:
            g = report["goal"]
            typer.echo(f"goal: whole task under {g['whole_under_s']} s with a higher success "
                       f"rate than the paper's settings -> time "
                       f"{'met' if g['time_met'] else 'NOT met'} ({g['best_whole_s']} s), "
                       f"success {'higher' if g['success_higher'] else 'NOT higher'}", err=True)
        emit_json(report, json_path)


def register_select(bench: typer.Typer) -> None:
    """Add ``bench select``."""

    @bench.command("select")
    def bench_select(
        json_path: Annotated[Path | None, typer.Option(
            "--json", help="Also write the report here.")] = None,
        out: Annotated[Path, typer.Option(
            "--out", help="Folder for the calibrations and the per-run list.")] =
            Path("bench-select"),
        runs: Annotated[int, typer.Option(
            "--runs", min=1, max=50, help="Runs per object (virtual subjects 0..N-1).")] = 3,
        objects: Annotated[str | None, typer.Option(
            "--objects", help="Comma-separated object names (default: every object of the "
            "scenario that has a box).")] = None,
        setting: Annotated[str, typer.Option(
            "--setting", help="best (TDCA, dynamic stopping) or paper (standard CCA, 4 s).")] =
            "best",
        substep: Annotated[bool, typer.Option(
            "--substep/--no-substep", help="Also run the substep mode's whole task for the "
            "same objects and boxes.")] = True,
        seed: Annotated[int, typer.Option(
            "--seed", min=0, help="Seed of the virtual subjects.")] = 0,
        verbose: Annotated[bool, typer.Option(
            "--verbose", "-v", help="Log the loop's, the planner's and the robot's "
            "progress.")] = False,
    ) -> None:
        """Object selection, autonomous grasp and place, beside the substep mode (simulated time).

        For each object of the default scene (all objects on the table) and each
        virtual subject: select the object by SSVEP, the executor perceives it and
        plans the grasp with the point-pole planner, select its box, it carries the
        object there.  Prints progress, then JSON (``selection_accuracy``,
        ``selection_s``, ``planning_s``, ``grasp_success_rate``,
        ``select_grasp_place_s``, ``success_rate``, ``substep``, ``per_object``).
        """
        from telegrasp.lab.selectbench import bench_select as run
        from telegrasp.lab.taskbench import default_settings
        from telegrasp.shared.scenario import SCENARIO_DIR, load_scenario

        logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                            format="%(levelname)s %(name)s: %(message)s")
        known = {s.name: s for s in default_settings()}
        if setting not in known:
            raise typer.BadParameter(f"unknown setting {setting!r}; choose from {list(known)}",
                                     param_hint="--setting")
        names = None
        if objects:
            names = tuple(n.strip() for n in objects.split(",") if n.strip())
            sc = load_scenario(SCENARIO_DIR / "default.toml")
            have = {o.name for o in sc.objects if o.box is not None}
            bad = [n for n in names if n not in have]
            if bad:
                raise typer.BadParameter(f"unknown object(s) {bad}; the scene has "
                                         f"{sorted(have)}", param_hint="--objects")
        report = run(out, runs=runs, objects=names, setting=known[setting], seed=seed,
                     substep=substep, progress=lambda s: typer.echo(s, err=True))
        typer.echo(f"selection mode: success {report['success_rate']}, "
                   f"{report['select_grasp_place_s']} s select-grasp-place, selection "
                   f"accuracy {report['selection_accuracy']} in {report['selection_s']} s, "
                   f"planning {report['planning_s']} s (max {report['planning_s_max']}), "
                   f"grasp success {report['grasp_success_rate']}", err=True)
        if report["substep"]:
            s = report["substep"]
            typer.echo(f"substep mode, same objects: success {s['success_rate']}, "
                       f"{s['completion_s']} s", err=True)
        emit_json(report, json_path)
