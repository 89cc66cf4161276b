"""``telegrasp bench robot`` and ``bench planner``: the simulated robot's benchmarks."""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Annotated

import typer
from telegrasp.shared.report import emit_json


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``bench robot`` and ``bench planner`` to the CLI."""

    @bench.command("planner")
    def bench_planner(
        json_path: Annotated[Path | None, typer.Option(
            "--json", help="Also write the JSON result to this file.")] = None,
        objects: Annotated[str | None, typer.Option(
            "--objects", help="Comma-separated object names (default: all of the scene).")] =
            None,
        scenario: Annotated[Path | None, typer.Option(
            "--scenario",
            help="Scenario TOML (default: configs/scenarios/default.toml).")] = None,
    ) -> None:
        """The autonomous mode alone, per object, in simulated time: perceive, plan
        (point-pole planner, wall time), grasp, lift and place into the object's box;
        judged against the physics.  No EEG: ``bench select`` adds the operator.
        """
        from telegrasp.executor.planner.bench import bench_autonomous
        from telegrasp.shared.scenario import ScenarioError, load_scenario

        scene = None
        try:
            if scenario is not None:
                scene = load_scenario(scenario)
            names = [n.strip() for n in objects.split(",") if n.strip()] if objects else None
            result = bench_autonomous(scenario=scene, objects=names)
        except (ScenarioError, KeyError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from exc
        s = result["summary"]
        typer.echo(f"{s['objects']} objects: found {s['found']}, grasped {s['grasped']}, "
                   f"placed {s['placed']}; planning median {s['planning_s_median']} s, "
                   f"max {s['planning_s_max']} s", err=True)
        emit_json(result, json_path)

    @bench.command("robot")
    def bench_robot(
        json_path: Annotated[Path | None, typer.Option(
            "--json", help="Also write the JSON result to this file.")] = None,
        quick: Annotated[bool, typer.Option(
            "--quick",
            help="Two placements per grasp cell instead of seven (about 3x faster).")] = False,
        rtf_seconds: Annotated[float, typer.Option(
            "--rtf-seconds", min=1.0,
            help="Wall-clock seconds of the real-time-factor run (camera at 30 fps).")] = 5.0,
        scenario: Annotated[Path | None, typer.Option(
            "--scenario",
            help="Scenario TOML (default: configs/scenarios/default.toml).")] = None,
        solver_iterations: Annotated[int | None, typer.Option(
            "--solver-iterations",
            help="Override the solver iterations (default 150).")] = None,
    ) -> None:
        """Grasp success matrix (posture x object x level over placements up to 1 cm
        off), move accuracy and duration, the paper cup's crush levels, and the
        real-time factor while a camera renders at 30 fps.

        Progress goes to stderr; the JSON object is the last line of stdout.
        """
        from telegrasp.executor.robot.bench import MATRIX_OBJECTS, OFFSETS_MM, run_bench, summarise
        from telegrasp.executor.robot.config import RobotConfig
        from tqdm import tqdm

        logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
        updates: dict[str, object] = {}
        if scenario is not None:
            updates["scenario"] = scenario
        if solver_iterations is not None:
            updates["solver_iterations"] = solver_iterations
        config = RobotConfig.model_validate(updates)
        n_off = 2 if quick else len(OFFSETS_MM)
        total = len(MATRIX_OBJECTS) * 4 * 3 * n_off + 2
        bar = tqdm(total=total, file=sys.stderr, desc="bench robot", unit="trial")

        def progress(msg: str) -> None:
            bar.set_postfix_str(msg)
            bar.update(1)

        result = run_bench(config, quick=quick, rtf_seconds=rtf_seconds, progress=progress)
        bar.close()
        typer.echo(summarise(result["grasp"]), err=True)
        m = result["move"]
        typer.echo(
            f"moves: max error {m['max_error_mm']:.3f} mm, max duration {m['max_duration_s']:.3f}"
            f" s; real-time factor {result['realtime_factor']:.2f} "
            f"({result['realtime']['camera']}); cup {result['cup']}",
            err=True,
        )
        emit_json(result, json_path)
