"""The ``telegrasp`` command: one typer app, the parts' subcommands and the lab's own.

Each part registers its subcommands from a ``register(app, bench)`` function in
its own CLI module: :mod:`telegrasp.protocol.cli` (``send``),
:mod:`telegrasp.executor.cli` (``executor``, ``bench robot``, ``bench planner``)
and :mod:`telegrasp.commander.cli` (``commander``, ``calibrate``, the GUI tools,
``replay``, ``video-view``, ``bench decode``, ...).  The lab adds what needs
both sides or the whole install: ``demo``, ``sys-info`` and the benchmarks
``bench protocol``, ``bench video``, ``bench gui``, ``bench task``,
``bench select`` and ``bench soak``.

Every command logs through :func:`telegrasp.shared.logs.setup_logging`: the
app sets it up at ``warning`` before the command runs, and a command with a
``--log-level`` or ``--verbose`` flag sets its own level.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from telegrasp.commander import cli as commander_cli
from telegrasp.commander.cli import DECODERS, MODE_NAMES
from telegrasp.commander.gui.config import RECORD_GUI
from telegrasp.executor import cli as executor_cli
from telegrasp.protocol import cli as protocol_cli
from telegrasp.shared.choices import LOG_LEVELS, choice
from telegrasp.shared.fanout_options import ResumeOption, SchedulerOption, WorkersOption
from telegrasp.shared.logs import setup_logging
from telegrasp.shared.report import emit_json

# pygame greets on standard output when imported; a command's output is its own
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

app = typer.Typer(
    name="telegrasp",
    help="Hands-free tele-grasping: SSVEP commander and PyBullet executor.",
    no_args_is_help=True,
    add_completion=True,
    pretty_exceptions_enable=False,
    # plain help text: rich markup would eat "[commander.gui]" and "[default: ...]"
    rich_markup_mode=None,
)
bench = typer.Typer(
    help="Benchmarks. Each prints human-readable progress, then JSON as its last line.",
    no_args_is_help=True,
    rich_markup_mode=None,
)


def _exit_error(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


# -- the whole install ----------------------------------------------------------------------


def sys_info(
    json_out: str | None = typer.Option(
        None, "--json", help="Write the versions as JSON to this file; - for standard output "
        "(then nothing else is printed)."),
) -> None:
    """Print versions of telegrasp, Python, numpy, pybullet, av/FFmpeg and the optional
    adapters."""
    from telegrasp.shared.report import write_json
    from telegrasp.shared.sysinfo import collect, text_lines

    info = collect()
    if json_out != "-":
        for line in text_lines(info):
            typer.echo(line)
    if json_out is not None:
        try:
            write_json(info, json_out)
        except OSError as exc:
            _exit_error(f"cannot write {json_out}: {exc.strerror or exc}")


def demo(
    json_path: Path | None = typer.Option(  # noqa: B008
        None, "--json", help="Also write the summary (with the paths written) here."),
    out: Path = typer.Option(  # noqa: B008
        Path("demo-out"), "--out", help="Folder for the GUI video, frame log, XDF session, "
        "calibration and executor log."),
    gaze_s: float = typer.Option(
        2.0, "--gaze-s", min=0.5, max=10.0, help="Longest gaze window, s (the paper used "
        "4 s with standard CCA); dynamic stopping decides earlier when it can."),
    decoder: str = typer.Option(
        "tdca", "--decoder", **choice(DECODERS), help="The decoder; the "
        "calibrated ones use --calibration or a simulated calibration run first."),
    calibration: Path | None = typer.Option(  # noqa: B008
        None, "--calibration", help="Per-user file (default: calibrate the virtual "
        "subject in simulated time first)."),
    object_name: str = typer.Option(
        "standing_cylinder", "--object", help="Which object of the scenario to take to "
        "its box."),
    scenario: Path | None = typer.Option(  # noqa: B008
        None, "--scenario", help="Scenario TOML (default configs/scenarios/default.toml)."),
    subject: int = typer.Option(0, "--subject", min=0, help="Virtual subject index."),
    seed: int = typer.Option(0, "--seed", min=0, help="Virtual population seed."),
    width: int = typer.Option(640, "--width", help="GUI canvas width, px."),
    height: int = typer.Option(360, "--height", help="GUI canvas height, px."),
    max_s: float = typer.Option(300.0, "--max-s", help="Give up after this long, s."),
    target_accuracy: float = typer.Option(
        0.95, "--target-accuracy", min=0.5, max=1.0, help="Accuracy that early (dynamic "
        "stopping) decisions must have had in calibration."),
    paper: bool = typer.Option(
        False, "--paper", help="Decode as Kim et al. 2023 did: standard CCA, a fixed 4 s "
        "gaze, every block decided alike (no calibration, no dynamic stopping, no stricter "
        "margin for the release); --decoder, --gaze-s, --calibration and --target-accuracy "
        "are then not used."),
    mode: str = typer.Option(
        "substep", "--mode", help="substep: the substeps of Kim et al. 2023 (translate, "
        "posture, descend, grip force, to box); select: object selection (Reichert et al. "
        "2015), one block per object candidate the executor reports, which then grasps "
        "and places on its own ([A,G,id], [A,P,box]).", **choice(MODE_NAMES)),
    log_level: str = typer.Option("warning", "--log-level", help="How much to log.",
                                  **choice(LOG_LEVELS)),
    record_gui: str = typer.Option(
        "compact", "--record-gui", help="The GUI video: compact (x264, about 14 MB a minute "
        "at 640x360, the flicker as on screen), lossless (RGB, about 140 MB a minute) or off "
        "(only the frame log).", **choice(RECORD_GUI)),
    wan: str | None = typer.Option(
        None, "--wan", metavar="RTT_MS,LOSS", help="Run the executor and the commander in "
        "two network namespaces joined by an impaired link (RTT ms, jitter min(10, RTT/5) "
        "ms, LOSS per direction, 10 Mbit/s; as bench wan), the commander headless; needs "
        "root (else on loopback, said in the summary's wan.topology)."),
) -> None:
    """The whole task on this machine: executor subprocess, commander, virtual subject.

    Starts `telegrasp executor` on free loopback ports (a second process, as
    on a second host, HMAC key shared), runs the commander here with a
    virtual subject whose gaze a simulated operator directs, and carries one
    object to its box: translate, posture, descend, grip force, grasp,
    ascent, to the box, release. Prints a summary (success, completion
    time, commands, wrong decisions); exit status 1 when the task failed.
    """
    from telegrasp.lab.demo import DemoOptions, format_summary, run_demo

    setup_logging(log_level)
    if wan is not None:
        from telegrasp.lab.wan.bench import WanError
        from telegrasp.lab.wan.demo import parse_wan, run_wan_demo

        try:
            rtt, loss = parse_wan(wan)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--wan") from None
        try:
            summary = run_wan_demo(rtt, loss, out, object_name=object_name, subject=subject,
                                   seed=seed, decoder=decoder, gaze_s=gaze_s, max_s=max_s,
                                   calibration=calibration, paper=paper,
                                   progress=lambda s: typer.echo(s, err=True))
        except (WanError, ValueError, OSError) as exc:
            _exit_error(f"{str(exc).splitlines()[0]} (the processes' logs: {out})")
            return
        typer.echo(f"across {summary['wan']['topology']}: "
                   f"{'done' if summary['success'] else 'FAILED'} "
                   f"({summary['outcome']}) in {summary['completion_s']} s, "
                   f"{summary['trials']} trials, {summary['wrong_decisions']} wrong", err=True)
        _demo_result(summary, json_path)
        return
    try:
        opts = DemoOptions(out=out, gaze_s=gaze_s, decoder=decoder, calibration=calibration,
                           object_name=object_name, scenario=scenario, subject=subject,
                           seed=seed, width=width, height=height, max_s=max_s,
                           target_accuracy=target_accuracy, mode=mode,
                           record_gui=record_gui, paper=paper)
        summary = run_demo(opts, progress=lambda s: typer.echo(s, err=True))
    except (KeyError, ValueError, OSError, RuntimeError) as exc:
        _exit_error(str(exc))
        return
    typer.echo(format_summary(summary))
    _demo_result(summary, json_path)


def _demo_result(summary: dict[str, Any], json_path: Path | None) -> None:
    """The demo's summary: into ``--json``, as the last line, exit 1 unless done."""
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    typer.echo(json.dumps(summary))
    if not summary["success"]:
        sys.exit(1)


# -- benchmarks across both sides -----------------------------------------------------------


def bench_protocol(
    json_path: Path | None = typer.Option(None, "--json", help="Also write the JSON here."),
    commands: int = typer.Option(
        2000, "--commands", "-n", min=10, help="Round trips per mode."
    ),
    executor: str | None = typer.Option(
        None, "--executor", help="Measure against a live executor HOST:PORT ([S] only) instead."
    ),
    key_file: Path | None = typer.Option(None, "--key-file", help="Key of the live executor."),
) -> None:
    """Round trip command -> acknowledgement (p50/p99/max, plain and HMAC) and parse rate."""
    from telegrasp.lab import protocolbench as pb
    from telegrasp.shared.config import parse_host_port
    from telegrasp.shared.progress import progress

    key = None
    target = None
    if executor is not None:
        target = parse_host_port(executor)
        key = protocol_cli.load_network(None, key_file)[1]
    total = commands * (1 if target else 2)
    try:
        with progress(total=total, desc="round trips", unit="cmd", leave=False) as bar:
            result = pb.run(commands, target, key, progress=bar.update)
    except pb.NoExecutor as exc:
        _exit_error(str(exc))
        return
    typer.echo(
        f"command -> ack over loopback: p50 {result['rtt_ms']['p50']} ms, "
        f"p99 {result['rtt_ms']['p99']} ms; parse {result['parse_per_s']}/s"
    )
    emit_json(result, json_path)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"{text!r} is not WIDTHxHEIGHT, e.g. 320x240") from None
    if w < 16 or h < 16:
        raise typer.BadParameter(f"{text!r}: at least 16x16")
    return w, h


def bench_video(
    json_path: Annotated[
        Path | None, typer.Option("--json", help="Also write the JSON result to this file.")
    ] = None,
    frames: Annotated[
        int,
        typer.Option(
            "--frames", min=30, help="Frames of steady streaming to measure (30 fps)."
        ),
    ] = 300,
    scene: Annotated[
        str | None,
        typer.Option(
            "--scene",
            help="'robot' (telegrasp.executor.robot's scene; default when importable) or 'dev' "
            "(telegrasp.executor.video.devscene).",
        ),
    ] = None,
    render: Annotated[
        str,
        typer.Option(
            "--render", help="Render size WIDTHxHEIGHT, scaled to the 640x480 stream."
        ),
    ] = "320x240",
    joins: Annotated[int, typer.Option("--joins", min=1, help="Mid-stream joins to time.")] = 5,
    hog: Annotated[
        int,
        typer.Option("--hog", min=0, help="CPU-bound processes to run beside the bench (load)."),
    ] = 0,
    command_every: Annotated[
        float,
        typer.Option(
            "--command-every",
            min=0.0,
            help="Have the robot translate 20 mm every this many seconds (0: never; "
            "robot scene only).",
        ),
    ] = 0.0,
    render_on_physics: Annotated[
        bool,
        typer.Option(
            "--render-on-physics",
            help="Render on the physics thread, as before the render process (to compare).",
        ),
    ] = False,
    raise_priority: Annotated[
        bool,
        typer.Option(
            "--raise-priority/--no-raise-priority",
            help="The executor's encoder process runs at nice -10 (video.raise_priority, "
            "on in the executor too).",
        ),
    ] = True,
    raise_physics_priority: Annotated[
        bool,
        typer.Option(
            "--raise-physics-priority",
            help="The physics thread asks for real-time priority, as the display thread "
            "does.",
        ),
    ] = False,
    verbose: Annotated[
        bool, typer.Option("--verbose", help="Log the two processes' video events (stderr).")
    ] = False,
) -> None:
    """Executor (scene, camera, HEVC encoder, TCP server) and commander receiver as two
    processes on loopback: latency and where it goes (stages_ms), render/encode/decode
    time, physics real-time factor, join, restart recovery, frames lost, corrupt frames
    shown, CPU share; optionally beside CPU hogs while the robot moves."""
    from telegrasp.lab.videobench import run_bench
    from telegrasp.shared.progress import progress

    if scene not in (None, "robot", "dev"):
        raise typer.BadParameter(f"--scene {scene!r}: use 'robot' or 'dev'")
    bar = progress(total=None, bar_format="{desc}", leave=False)

    def report(msg: str) -> None:
        bar.set_description_str(f"bench video: {msg}")

    try:
        result = run_bench(
            frames=frames,
            scene=scene,
            render=_size(render),
            joins=joins,
            progress=report,
            log_level=logging.INFO if verbose else logging.WARNING,
            hogs=hog,
            command_every_s=command_every,
            render_in_child=not render_on_physics,
            raise_priority=raise_priority,
            raise_physics_priority=raise_physics_priority,
        )
    finally:
        bar.close()
    lat = result["latency_ms"] or {}
    typer.echo(
        f"latency p50/p95/p99 {lat.get('p50')}/{lat.get('p95')}/{lat.get('p99')} ms, "
        f"join {result['join_ms']} ms, recovery {result['recovery_ms']} ms, "
        f"lost {result['frames_lost']}, corrupt shown {result['corrupt_frames_shown']}, "
        f"physics real-time factor {result['physics']['realtime_factor']} "
        f"(unpaced {result['physics'].get('unpaced_realtime_factor')})"
    )
    emit_json(result, json_path)


def bench_gui(
    json_path: Path | None = typer.Option(None, "--json", help="Also write the JSON here."),  # noqa: B008
    frames: int = typer.Option(640, min=64, help="Frames timed per canvas size."),
    seconds: float = typer.Option(10.0, min=1.0, help="Real-time deadline run length, s."),
    refresh: float = typer.Option(64.0, help="Display refresh rate, Hz."),
    hog: int = typer.Option(0, "--hog", min=0, help="CPU-bound processes running beside "
                            "the deadline runs."),
    raise_priority: bool = typer.Option(
        True, "--raise-priority/--no-raise-priority", help="Run the deadline loop at the "
        "display thread's priority, as the commander does ([commander.gui] "
        "raise_priority)."),
) -> None:
    """Compositing time per frame at 1920x1080 and 1280x720, and missed deadlines.

    The deadline run paces the GUI at --refresh on a software vsync for
    --seconds at each size while an HEVC decoder thread and the virtual
    subject run (and --hog CPU hogs).
    """
    import os
    import platform

    from telegrasp.lab.guibench import composite_times, deadline_run
    from telegrasp.lab.soak import Hogs
    from telegrasp.shared.progress import progress

    result: dict[str, Any] = {"composite_ms": {}, "deadline": {}}
    sizes = [(1920, 1080), (1280, 720)]
    for w, h in sizes:
        typer.echo(f"compositing {frames} frames at {w}x{h} ...", err=True)
        result["composite_ms"][f"{w}x{h}"] = composite_times(w, h, frames, refresh)
    with Hogs(hog):
        for w, h in sizes:
            n = int(round(seconds * refresh))
            with progress(total=n, unit="frame", desc=f"deadlines {w}x{h}") as bar:
                result["deadline"][f"{w}x{h}"] = deadline_run(
                    w, h, seconds, refresh, progress=bar.update, raise_priority=raise_priority)
    result["hogs"] = hog
    result["raise_priority"] = raise_priority
    result["missed_deadline_share"] = result["deadline"]["1920x1080"]["missed_deadline_share"]
    result["refresh_hz"] = refresh
    result["frame_budget_ms"] = round(1000.0 / refresh, 3)
    result["cpus"] = os.cpu_count()
    result["machine"] = platform.machine()
    result["load"] = (result["deadline"]["1920x1080"]["video_load"]
                      + " + telegrasp.commander.virtual subject (probe, 250 Hz EEG)")
    emit_json(result, json_path)


def bench_soak(
    json_path: Annotated[Path | None, typer.Option(
        "--json", help="Also write the report here.")] = None,
    minutes: Annotated[float, typer.Option(
        "--minutes", min=0.0, help="Start runs until this long has passed (a run that has "
        "begun is finished; at least one run).")] = 10.0,
    hog: Annotated[int, typer.Option(
        "--hog", min=0, help="CPU-bound processes (Python spinning on arithmetic) running "
        "all along; 0: none.")] = 1,
    out: Annotated[Path, typer.Option(
        "--out", help="Folder for the runs' recordings, calibration and executor log (each "
        "run overwrites the last's).")] = Path("soak-out"),
    runs: Annotated[int | None, typer.Option(
        "--runs", min=1, help="At most this many runs (default: as many as --minutes "
        "allow).")] = None,
    gaze_s: Annotated[float, typer.Option(
        "--gaze-s", min=0.5, max=10.0, help="Longest gaze window, s (as the demo's).")] = 2.0,
    decoder: Annotated[str, typer.Option(
        "--decoder", help="As the demo's --decoder.", **choice(DECODERS))] = "tdca",
    target_accuracy: Annotated[float, typer.Option(
        "--target-accuracy", min=0.5, max=1.0, help="As the demo's.")] = 0.95,
    max_s: Annotated[float, typer.Option(
        "--max-s", min=5.0, help="Give a run up after this long, s.")] = 300.0,
    calibration: Annotated[Path | None, typer.Option(
        "--calibration", help="Per-user file for every run (default: the first run "
        "calibrates the virtual subject in simulated time).")] = None,
    log_level: Annotated[str, typer.Option(
        "--log-level", help="The commander's, in this process.", **choice(LOG_LEVELS))] =
        "warning",
    width: Annotated[int, typer.Option("--width", min=160, help="GUI canvas width, px (as "
                                       "the demo's).")] = 640,
    height: Annotated[int, typer.Option("--height", min=90, help="GUI canvas height, px.")]
    = 360,
) -> None:
    """The live demo back to back for --minutes beside --hog CPU hogs, measured.

    Each run is `telegrasp demo` with its settings (executor process, commander,
    UDP, video, virtual subject, TDCA with dynamic stopping, GUI recorder).
    Reports heartbeat gaps, the GUI's missed flips, decision and video
    latency, the executor's physics real-time factor, tasks done, and the
    growth of memory and open files, over all runs and per run (`runs`), with
    the machine's CPUs and load (`machine`).
    """
    from telegrasp.lab.demo import DemoOptions
    from telegrasp.lab.soak import SoakOptions, format_report, run_soak

    setup_logging(log_level)
    try:
        opts = SoakOptions(minutes=minutes, hogs=hog, max_runs=runs, demo=DemoOptions(
            out=out, gaze_s=gaze_s, decoder=decoder, calibration=calibration,
            target_accuracy=target_accuracy, max_s=max_s, width=width, height=height))
        report = run_soak(opts, progress=lambda s: typer.echo(s, err=True))
    except (ValueError, OSError) as exc:
        _exit_error(str(exc))
        return
    typer.echo(format_report(report), err=True)
    emit_json(report, json_path)


# -- the experiments, in simulated time -----------------------------------------------------


def _table(report: dict[str, Any]) -> str:
    """``bench task``'s report beside the paper's Table 3 (success rate, completion time)."""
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


def _fanned(run: Any, out: Path, json_path: Path | None, name: str, workers: int,
            scheduler: str | None, resume: Path | None, **kw: Any) -> dict[str, Any]:
    """``run(out, ...)`` with its units fanned out; the journal beside ``--json`` (else in
    ``out``); a journal or scheduler that cannot serve is one line, exit 2."""
    from telegrasp.shared.fanout import journal_beside
    from telegrasp.shared.fanout_options import usage_errors

    journal = journal_beside(json_path, out, name)
    where = (f"on the Dask cluster at {scheduler}" if scheduler else
             f"in {workers} local worker processes" if workers > 1 else "in this process")
    typer.echo(f"units run {where}; finished ones are journalled in {journal}", err=True)
    with usage_errors():
        report: dict[str, Any] = run(out, progress=lambda s: typer.echo(s, err=True),
                                     workers=workers, scheduler=scheduler, journal=journal,
                                     resume=resume, **kw)
    if report.get("failed_units"):
        typer.echo(f"{len(report['failed_units'])} unit(s) failed with an error, left out "
                   f"of the figures: {', '.join(report['failed_units'])} (tracebacks in the "
                   f"report's failed_units)", err=True)
    return report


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
    best_final_accuracy: Annotated[float | None, typer.Option(
        "--best-final-accuracy", min=0.2, max=1.0, help="The best setting's "
        "decoder.final_accuracy: a decision at the longest window must reach the margin "
        "learned at this accuracy, or nothing is sent (default: decide anyway).")] = None,
    seed: Annotated[int, typer.Option(
        "--seed", min=0, help="Seed of the placements and of the virtual subjects.")] = 0,
    verbose: Annotated[bool, typer.Option(
        "--verbose", "-v", help="Log the loop's and the robot's progress.")] = False,
    workers: WorkersOption = 1,
    scheduler: SchedulerOption = None,
    resume: ResumeOption = None,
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

    setup_logging("info" if verbose else "warning")
    chosen = tuple(t.strip() for t in tasks.split(",") if t.strip())
    bad = [t for t in chosen if t not in TASKS]
    if bad or not chosen:
        raise typer.BadParameter(f"unknown task(s) {bad}; choose from {list(TASKS)}",
                                 param_hint="--tasks")
    known = {s.name: s for s in default_settings(best_gaze_s, best_final_accuracy)}
    names = [s.strip() for s in settings.split(",") if s.strip()]
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise typer.BadParameter(f"unknown setting(s) {bad}; choose from {list(known)}",
                                 param_hint="--settings")
    report = _fanned(run, out, json_path, "task-runs", workers, scheduler, resume,
                     runs=runs, tasks=chosen, settings=tuple(known[n] for n in names),
                     subjects=subjects, seed=seed)
    typer.echo(_table(report), err=True)
    if "goal" in report:
        g = report["goal"]
        typer.echo(f"goal: whole task under {g['whole_under_s']} s with a higher success "
                   f"rate than the paper's settings -> time "
                   f"{'met' if g['time_met'] else 'NOT met'} ({g['best_whole_s']} s), "
                   f"success {'higher' if g['success_higher'] else 'NOT higher'}", err=True)
    emit_json(report, json_path)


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
    workers: WorkersOption = 1,
    scheduler: SchedulerOption = None,
    resume: ResumeOption = None,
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

    setup_logging("info" if verbose else "warning")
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
    report = _fanned(run, out, json_path, "select-runs", workers, scheduler, resume,
                     runs=runs, objects=names, setting=known[setting], seed=seed,
                     substep=substep)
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


def bench_sweep(
    config: Annotated[Path, typer.Argument(
        help="The sweep's TOML file: its [sweep] table and [sweep.grid] axes (an example: "
        "configs/sweep.toml).")],
    json_path: Annotated[Path | None, typer.Option(
        "--json", help="Also write the report here.")] = None,
    out: Annotated[Path, typer.Option(
        "--out", help="Folder for the calibrations, the plot and the journal.")] =
        Path("bench-sweep"),
    workers: WorkersOption = 1,
    scheduler: SchedulerOption = None,
    resume: ResumeOption = None,
    verbose: Annotated[bool, typer.Option(
        "--verbose", "-v", help="Log the loop's and the robot's progress.")] = False,
) -> None:
    """The task benchmark over a grid of settings: one table, one plot, 95 % intervals.

    Every combination of the grid's decoders, longest gaze windows, target
    accuracies and subject counts runs the sweep's tasks with the same seeded
    placements (simulated time, as ``bench task``).  Prints progress, the
    table (success rate with its Wilson interval, mean completion time of the
    successful runs with its t interval), then the report as JSON (``rows``).
    """
    from telegrasp.lab.sweep import load_sweep, run_sweep, table
    from telegrasp.shared.config import ConfigError

    setup_logging("info" if verbose else "warning")
    try:
        cfg = load_sweep(config)
    except ConfigError as exc:
        raise typer.BadParameter(" ".join(str(exc).split()), param_hint="CONFIG") from None
    report = _fanned(lambda o, **kw: run_sweep(cfg, o, **kw), out, json_path, "sweep-runs",
                     workers, scheduler, resume)
    typer.echo(table(report["rows"]), err=True)
    emit_json(report, json_path)


def bench_wan(
    json_path: Annotated[Path | None, typer.Option(
        "--json", help="Also write the report here.")] = None,
    rtt_ms: Annotated[float, typer.Option(
        "--rtt-ms", min=0.0, max=2000.0, help="Round trip of the link, ms.")] = 50.0,
    jitter_ms: Annotated[float, typer.Option(
        "--jitter-ms", min=0.0, max=500.0, help="Round-trip jitter (SD), ms.")] = 10.0,
    loss: Annotated[float, typer.Option(
        "--loss", min=0.0, max=0.5, help="Packets lost per direction, 0-0.5.")] = 0.02,
    burst: Annotated[bool, typer.Option(
        "--burst/--no-burst", help="Losses in bursts (Gilbert model, 4 packets on "
        "average) instead of independent.")] = False,
    rate_mbit: Annotated[float, typer.Option(
        "--rate-mbit", min=0.0, help="Bandwidth cap per direction, Mbit/s (0: none).")] =
        10.0,
    duplicate: Annotated[float, typer.Option(
        "--duplicate", min=0.0, max=0.5, help="Packets delivered twice, 0-0.5.")] = 0.0,
    reorder: Annotated[float, typer.Option(
        "--reorder", min=0.0, max=0.5, help="Packets held back 10 ms (overtaken by later "
        "ones), 0-0.5.")] = 0.0,
    seconds: Annotated[float, typer.Option(
        "--seconds", min=5.0, max=3600.0, help="How long to measure, s.")] = 30.0,
    command_every: Annotated[float, typer.Option(
        "--command-every", min=0.2, help="A command every this many seconds.")] = 2.0,
    copies: Annotated[int, typer.Option(
        "--copies", min=1, max=4, help="Datagrams per transmission of a command "
        "(network.command_copies; 2 across a lossy link).")] = 1,
    cut_after: Annotated[float | None, typer.Option(
        "--cut-after", min=1.0, help="Kill the link after this many seconds and report "
        "how soon the commander declared the executor lost.")] = None,
    seed: Annotated[int, typer.Option("--seed", min=0, help="The link's seed.")] = 0,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Folder for the processes' logs (default: a temporary one).")] = None,
) -> None:
    """The executor and the commander on two hosts across an impaired link.

    Two network namespaces joined through a third that runs a user-space
    relay (delay, jitter, loss, bursts, a bandwidth cap; this kernel has no
    netem); without namespaces (not root) the same on loopback, said in
    ``topology``.  Measures commands (sent, executed once, in order, ack
    p50/p99) and the video (capture -> decoded p50/p95/p99, longest freeze).
    """
    from telegrasp.lab.wan.bench import WanError, run_wan

    try:
        report = run_wan(rtt_ms, jitter_ms, loss, burst, rate_mbit or None, seconds, seed,
                         command_every, cut_after, out,
                         progress=lambda s: typer.echo(s, err=True), duplicate=duplicate,
                         reorder=reorder, copies=copies)
    except WanError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    c, v = report["commands"], report["video_latency_ms"] or {}
    typer.echo(f"commands: {c['sent']} sent, {c['acked']} acked, {c['refused']} refused "
               f"(the robot still moving, say), {c['lost']} lost, executed once "
               f"{c['executed_once']}, in order {c['in_order']}, ack {c['ack_ms']} ms; "
               f"video {v} ms, longest freeze {report['freeze_ms_max']} ms", err=True)
    emit_json(report, json_path)


# -- the app ----------------------------------------------------------------------------------


config_app = typer.Typer(help="The configuration in force.", no_args_is_help=True,
                         rich_markup_mode=None)


def config_show(
    process: str = typer.Option(
        "commander", "--process", help="commander, executor or network: whose settings."),
    config: Path | None = typer.Option(  # noqa: B008
        None, "--config", "-c", help="The TOML file to read instead of configs/PROCESS.toml."),
    json_out: str | None = typer.Option(
        None, "--json", help="Write the settings as JSON to this file; - for standard "
        "output (then nothing else is printed)."),
) -> None:
    """Every setting of PROCESS as it would start now, and where its value comes from.

    The layers, lowest first: the built-in default, the TOML file
    (configs/PROCESS.toml or --config), the environment
    (TELEGRASP_PROCESS__SECTION__KEY) and, when a command starts, its flags. A
    setting that may be unset takes "none" in TOML and the environment.
    """
    from telegrasp.shared.config import ConfigError, show_config
    from telegrasp.shared.report import write_json

    models = _config_models()
    if process not in models:
        _exit_error(f"--process {process!r} is not one of {', '.join(models)}")
    try:
        rows = show_config(models[process], process, path=config)
    except ConfigError as exc:
        _exit_error("; ".join(line.strip() for line in str(exc).splitlines()))
        return
    if json_out != "-":
        width = max(len(key) for key, _, _ in rows)
        for key, value, source in rows:
            shown = "none" if value is None else json.dumps(value, default=str)
            typer.echo(f"{key:<{width}}  {shown:<24}  # {source}")
    if json_out is not None:
        try:
            write_json([{"setting": k, "value": v, "source": src} for k, v, src in rows],
                       json_out)
        except (OSError, TypeError) as exc:
            _exit_error(f"cannot write {json_out}: {exc}")


def _config_models() -> dict[str, Any]:
    from telegrasp.commander.config import CommanderConfig
    from telegrasp.executor.config import ExecutorConfig
    from telegrasp.protocol.config import NetworkConfig

    return {"commander": CommanderConfig, "executor": ExecutorConfig, "network": NetworkConfig}


def _print_version(value: bool) -> None:
    if value:
        from telegrasp.shared.sysinfo import version

        typer.echo(f"telegrasp {version()}")
        raise typer.Exit(0)


def _log_warnings(
    show_version: bool = typer.Option(
        False, "--version", is_eager=True, callback=_print_version,
        help="Print telegrasp's version and exit."),
) -> None:
    """Set every command's logging up (warnings and errors) before it runs."""
    setup_logging("warning")


def _register() -> None:
    """Every command, in the order ``telegrasp --help`` and ``telegrasp bench --help`` list."""
    app.callback()(_log_warnings)
    app.command("sys-info")(sys_info)
    bench.command("protocol")(bench_protocol)
    protocol_cli.register(app, bench)  # send
    executor_cli.register(app, bench)  # executor, bench planner, bench robot
    bench.command("video")(bench_video)
    commander_cli.register(app, bench)  # video-view, commander, ..., replay, bench decode
    app.command("demo")(demo)
    bench.command("gui")(bench_gui)
    bench.command("select")(bench_select)
    bench.command("task")(bench_task)
    bench.command("sweep")(bench_sweep)
    bench.command("soak")(bench_soak)
    bench.command("wan")(bench_wan)
    config_app.command("show")(config_show)
    app.add_typer(config_app, name="config")
    app.add_typer(bench, name="bench")


_register()


def main() -> None:
    """Console-script entry point.

    A file or folder the system refuses (missing, unwritable, a full disk) ends any
    command with one line naming it, exit status 2: it is the user's to fix, not a
    traceback to read.
    """
    try:
        app()
    except OSError as exc:
        where = f" {exc.filename}" if getattr(exc, "filename", None) else ""
        typer.echo(f"error:{where}: {exc.strerror or exc}" if where else f"error: {exc}",
                   err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
