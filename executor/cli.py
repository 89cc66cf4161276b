"""The executor's commands: ``telegrasp executor`` (the robot host), ``bench robot``
and ``bench planner`` (the simulated robot's benchmarks).

:func:`register` adds them to the root app (:mod:`telegrasp.lab.cli`).
"""

from __future__ import annotations

import asyncio
import logging
import os
import signal
from pathlib import Path
from typing import Annotated

import typer
from telegrasp.shared.choices import LOG_LEVELS, choice
from telegrasp.shared.config import ConfigError, load_config
from telegrasp.shared.fanout_options import ResumeOption, SchedulerOption, WorkersOption
from telegrasp.shared.logs import setup_logging
from telegrasp.shared.report import emit_json


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``executor`` to ``app``, ``bench planner`` and ``bench robot`` to ``bench``."""
    app.command("executor")(executor)
    bench.command("planner")(bench_planner)
    bench.command("robot")(bench_robot)


def executor(
    config: Path | None = typer.Option(
        None,
        "--config",
        "-c",
        help="TOML file with an [executor] table (default configs/executor.toml).",
    ),
    bind: str | None = typer.Option(
        None, "--bind", help="UDP HOST:PORT for commands [default 127.0.0.1:47800]."
    ),
    video_bind: str | None = typer.Option(
        None,
        "--video-bind",
        help="TCP HOST:PORT for the HEVC stream [default: command port + 1].",
    ),
    no_video: bool = typer.Option(
        False, "--no-video", help="Do not render or stream the camera."
    ),
    scenario: Path | None = typer.Option(
        None, "--scenario", help="Scenario TOML (objects, boxes)."
    ),
    key_file: Path | None = typer.Option(
        None, "--key-file", help="File with the pre-shared HMAC key (or set TELEGRASP_KEY)."
    ),
    log_level: str = typer.Option("info", "--log-level", help="How much to log.",
                                  **choice(LOG_LEVELS)),
    insecure_no_key: bool = typer.Option(
        False,
        "--insecure-no-key",
        help="Serve beyond loopback without a key: anyone who can reach the ports can move "
        "the robot and watch its camera. An isolated test network only.",
    ),
    state: Path | None = typer.Option(
        None,
        "--state",
        help="Keep the world in this JSON file: restored from it at start, written "
        "atomically after every command and twice a second, so that after a crash the "
        "executor goes on where it was (a held object still held). A damaged file, or "
        "one of another scenario or robot, is refused.",
    ),
    state_reset: bool = typer.Option(
        False,
        "--state-reset",
        help="With --state: discard the state file and begin a new world.",
    ),
    beside_commander: bool = typer.Option(
        False,
        "--beside-commander",
        help="This machine also runs the commander (a rehearsal on one host): the "
        "physics and the encoder keep ordinary priority (robot.raise_priority and "
        "video.raise_priority off) and the whole executor runs at nice 10, so the "
        "commander's display keeps its refresh. On its own host, leave it off.",
    ),
) -> None:
    """Run the executor: PyBullet robot, UDP command server and camera stream.

    Precedence: defaults < TOML file < TELEGRASP_EXECUTOR__* environment < these flags.
    Stop with Ctrl-C (the robot holds, the stream closes).
    """
    from telegrasp.executor.config import ExecutorConfig
    from telegrasp.executor.runner import run_executor

    setup_logging(log_level)
    if state_reset and state is None:
        typer.echo("error: --state-reset needs --state PATH (the state file to discard)",
                   err=True)
        raise typer.Exit(2)
    if state is not None and state.is_dir():
        typer.echo(f"error: --state {state} is a folder, not a file", err=True)
        raise typer.Exit(2)
    if state is not None and not state.parent.is_dir():
        typer.echo(f"error: --state {state}: its folder {state.parent} does not exist",
                   err=True)
        raise typer.Exit(2)
    overrides: dict = {"bind": bind, "video_enabled": False if no_video else None}
    if video_bind is not None:
        overrides["video"] = {"bind": video_bind}
    if scenario is not None:
        overrides["robot"] = {"scenario": str(scenario)}
    if key_file is not None:
        overrides["network"] = {"key_file": str(key_file)}
    if beside_commander:
        for part in ("robot", "video"):
            overrides.setdefault(part, {})["raise_priority"] = False
    try:
        cfg = load_config(ExecutorConfig, "executor", path=config, overrides=overrides)
        key = cfg.network.load_key()
    except (ConfigError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None

    if beside_commander:
        yield_the_cpu()

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        if state is None:  # the state file's arguments only when one is asked for
            await run_executor(cfg, key, stop, insecure_no_key=insecure_no_key)
        else:
            await run_executor(cfg, key, stop, insecure_no_key=insecure_no_key,
                               state_path=state, state_reset=state_reset)

    try:
        asyncio.run(main())
    except (ValueError, OSError) as exc:  # bad scenario, port in use, ...
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None


#: The niceness ``--beside-commander`` adds to the executor (its threads and the encoder
#: process it starts inherit it).
BESIDE_COMMANDER_NICE = 10


def yield_the_cpu() -> None:
    """Lower this process (and what it starts) by :data:`BESIDE_COMMANDER_NICE` (logged;
    lowering one's own priority is always allowed)."""
    value = os.nice(BESIDE_COMMANDER_NICE)
    logging.getLogger(__name__).info(
        "beside the commander: nice %d, physics and encoder at ordinary priority", value)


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
    workers: WorkersOption = 1,
    scheduler: SchedulerOption = None,
    resume: ResumeOption = None,
) -> None:
    """Grasp success matrix (posture x object x level over placements up to 1 cm
    off), move accuracy and duration, the paper cup's crush levels, and the
    real-time factor while a camera renders at 30 fps.

    Progress goes to stderr; the JSON object is the last line of stdout. Each grasp
    trial is a unit of its own (--workers, --scheduler; the real-time factor is
    measured before they start); the finished ones are journalled beside --json PATH
    (PATH.jsonl, else ./bench-robot.jsonl), which --resume reads to skip them.
    """
    from telegrasp.executor.robot.bench import MATRIX_OBJECTS, OFFSETS_MM, run_bench, summarise
    from telegrasp.executor.robot.config import RobotConfig
    from telegrasp.shared.fanout import journal_beside
    from telegrasp.shared.fanout_options import run_units, usage_errors
    from telegrasp.shared.progress import progress as progress_bar

    setup_logging("warning")
    updates: dict[str, object] = {}
    if scenario is not None:
        updates["scenario"] = scenario
    if solver_iterations is not None:
        updates["solver_iterations"] = solver_iterations
    config = RobotConfig.model_validate(updates)
    n_off = 2 if quick else len(OFFSETS_MM)
    total = len(MATRIX_OBJECTS) * 4 * 3 * n_off + 2
    bar = progress_bar(total=total, desc="bench robot", unit="trial")

    def progress(msg: str) -> None:
        bar.set_postfix_str(msg)
        bar.update(1)

    try:
        with usage_errors():  # --resume names another sweep's journal
            result = run_bench(config, quick=quick, rtf_seconds=rtf_seconds,
                               progress=progress, workers=workers, scheduler=scheduler,
                               resume=resume,
                               journal=journal_beside(json_path, Path.cwd(), "bench-robot"),
                               run=run_units)
    finally:
        bar.close()
    typer.echo(summarise(result["grasp"]), err=True)
    if result["failed_units"]:
        typer.echo(f"{len(result['failed_units'])} grasp trial(s) failed and are not counted "
                   f"(failed_units in the JSON): {', '.join(result['failed_units'])}", err=True)
    m = result["move"]
    typer.echo(
        f"moves: max error {m['max_error_mm']:.3f} mm, max duration {m['max_duration_s']:.3f}"
        f" s; real-time factor {result['realtime_factor']:.2f} "
        f"({result['realtime']['camera']}); cup {result['cup']}",
        err=True,
    )
    emit_json(result, json_path)
