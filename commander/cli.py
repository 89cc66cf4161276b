"""CLI of the commander: ``telegrasp commander`` (the trial loop) and ``telegrasp demo``."""

from __future__ import annotations

import json
import logging
import signal
import sys
from pathlib import Path
from typing import Any

import typer

log = logging.getLogger(__name__)


def _prune(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` without None values and empty sections (flags not given)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            v = _prune(v)
            if v:
                out[k] = v
        elif v is not None:
            out[k] = v
    return out


def _exit_error(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


def _display_option(gui: Any, requested: str, fullscreen: bool,
                    screen: int | None) -> dict[str, Any]:
    """``run_commander``'s display argument for ``--display`` (logged: which and why).

    Headless is run_commander's own software vsync (no argument); a window is
    handed over as ``display=`` (its window opens on the display thread).
    """
    from telegrasp.commander.gui.presenters import choose_display, make_display_presenter

    kind, why = choose_display(requested)
    log.info("display: %s (%s)", kind, why)
    if kind == "headless":
        if fullscreen or screen is not None:
            raise ValueError("--fullscreen and --screen need the window display")
        return {}
    return {"display": make_display_presenter(gui, kind, fullscreen=fullscreen, screen=screen)}


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``commander`` and ``demo`` to ``app``."""

    @app.command("commander")
    def commander(
        executor: str | None = typer.Option(
            None, "--executor", help="The executor's UDP HOST:PORT (video from the same host, "
            "port + 1, unless --video) [default 127.0.0.1:47800]."),
        config: Path | None = typer.Option(  # noqa: B008
            None, "--config", "-c", help="TOML file with a [commander] table "
            "(default configs/commander.toml)."),
        calibration: Path | None = typer.Option(  # noqa: B008
            None, "--calibration", help="Per-user file from `telegrasp calibrate`."),
        decoder: str | None = typer.Option(
            None, "--decoder", help="cca, cca_weighted, fbcca, trca, tdca or dsf "
            "(all but cca and fbcca need --calibration)."),
        gaze_s: float | None = typer.Option(
            None, "--gaze-s", min=0.25, max=10.0, help="Longest gaze window, s (paper: 4); "
            "dynamic stopping may decide earlier."),
        record: Path | None = typer.Option(  # noqa: B008
            None, "--record", help="Folder for session.xdf, gui.mkv and gui.framelog.csv."),
        video: str | None = typer.Option(
            None, "--video", help="Video stream tcp://HOST:PORT (default: executor port + 1)."),
        no_video: bool = typer.Option(False, "--no-video", help="Run without the video."),
        eeg_source: str | None = typer.Option(
            None, "--eeg", help="EEG source: virtual, lsl, brainflow, npz or xdf."),
        key_file: Path | None = typer.Option(  # noqa: B008
            None, "--key-file", help="File with the pre-shared HMAC key (or TELEGRASP_KEY)."),
        scenario: Path | None = typer.Option(  # noqa: B008
            None, "--scenario", help="With --operator: the scenario the executor runs."),
        operator_object: str | None = typer.Option(
            None, "--operator", help="With the virtual EEG source: let the simulated "
            "operator take this object of --scenario to its box."),
        width: int | None = typer.Option(None, "--width", help="GUI canvas width, px."),
        height: int | None = typer.Option(None, "--height", help="GUI canvas height, px."),
        max_s: float | None = typer.Option(None, "--max-s", help="Stop after this long, s."),
        display: str = typer.Option(
            "auto", "--display", help="window (vsync-locked, for a person), headless (software "
            "vsync) or auto: a window when DISPLAY/WAYLAND_DISPLAY is set and pygame is there."),
        fullscreen: bool = typer.Option(False, "--fullscreen", help="Window: cover the screen."),
        screen: int | None = typer.Option(
            None, "--screen", min=0, help="Window: which display (0-based)."),
        mode: str = typer.Option(
            "substep", "--mode", help="substep: the substeps of Kim et al. 2023 (translate, "
            "posture, descend, grip force, to box); select: object selection (Reichert et al. "
            "2015), one block per object candidate the executor reports, which then grasps "
            "and places on its own ([A,G,id], [A,P,box])."),
        log_level: str = typer.Option("info", "--log-level", help="debug, info, warning, error."),
    ) -> None:
        """Run the trial loop: gaze window, decision, command, robot motion, repeated.

        Joins the EEG source, decoder, substep FSM, augmented GUI (headless:
        software vsync; recorded with --record), video receiver and command
        client. While the executor, the video or the EEG is lost, the GUI says
        so and nothing is sent. Precedence: defaults < TOML < TELEGRASP_COMMANDER__*
        environment < these flags. Ctrl-C stops.
        """
        import asyncio

        from telegrasp.commander.config import CommanderConfig
        from telegrasp.commander.loop import MODES, LoopConfig, run_commander
        from telegrasp.lab.demo import gaze_steps
        from telegrasp.shared.config import ConfigError, load_config
        from telegrasp.shared.logs import setup_logging

        setup_logging(log_level)
        if mode not in MODES:
            _exit_error(f"--mode {mode!r} is not one of {', '.join(MODES)}")
        dec: dict[str, Any] = {"method": decoder,
                               "calibration": str(calibration) if calibration else None}
        if gaze_s is not None:
            dec["steps_s"] = gaze_steps(gaze_s)
        overrides: dict[str, Any] = {
            "executor": executor, "decoder": dec,
            "video": {"url": video}, "gui": {"width": width, "height": height},
            "eeg": {"source": eeg_source},
        }
        if key_file is not None:
            overrides["network"] = {"key_file": str(key_file)}
        try:
            cfg = load_config(CommanderConfig, "commander", path=config,
                              overrides=_prune(overrides))
            key = cfg.network.load_key()
        except (ConfigError, ValueError) as exc:
            _exit_error(str(exc))
            return
        operator = None
        if operator_object is not None:
            from telegrasp.commander.gui.compositor import Compositor
            from telegrasp.commander.operator import (
                SelectOperator,
                SimulatedOperator,
                task_from_scenario,
            )

            if cfg.eeg.source != "virtual":
                _exit_error("--operator needs the virtual EEG source (--eeg virtual)")
            from telegrasp.shared.scenario import SCENARIO_DIR

            sc = scenario or SCENARIO_DIR / "default.toml"
            try:
                task = task_from_scenario(sc, operator_object)
            except (KeyError, ValueError) as exc:
                _exit_error(str(exc))
                return
            operator = SelectOperator(task) if mode == "select" else \
                SimulatedOperator(task, Compositor(cfg.gui).table)
        shown: dict[str, Any] = {}
        try:
            shown = _display_option(cfg.gui, display, fullscreen, screen)
        except (ValueError, RuntimeError) as exc:
            _exit_error(str(exc))
            return

        async def main() -> Any:
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
            return await run_commander(
                cfg, key, loop_config=LoopConfig(gaze_s=cfg.decoder.steps_s[-1]),
                operator=operator, record_dir=record, stop=stop, max_s=max_s,
                use_video=not no_video, mode=mode, **shown)

        try:
            result = asyncio.run(main())
        except (ValueError, OSError, RuntimeError) as exc:
            _exit_error(str(exc))
            return
        finally:
            if "display" in shown:
                shown["display"].close()
        typer.echo(f"{len(result.trials)} trials, {len(result.commands)} commands, "
                   f"{result.wrong_decisions} wrong decisions")
        for k, v in result.files.items():
            typer.echo(f"wrote {k}: {v}")

    @app.command("demo")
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
            "tdca", "--decoder", help="cca, cca_weighted, fbcca, trca, tdca or dsf; the "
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
        mode: str = typer.Option(
            "substep", "--mode", help="substep: the substeps of Kim et al. 2023 (translate, "
            "posture, descend, grip force, to box); select: object selection (Reichert et al. "
            "2015), one block per object candidate the executor reports, which then grasps "
            "and places on its own ([A,G,id], [A,P,box])."),
        log_level: str = typer.Option("warning", "--log-level", help="debug, info, warning."),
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
        from telegrasp.shared.logs import setup_logging

        setup_logging(log_level)
        try:
            opts = DemoOptions(out=out, gaze_s=gaze_s, decoder=decoder, calibration=calibration,
                               object_name=object_name, scenario=scenario, subject=subject,
                               seed=seed, width=width, height=height, max_s=max_s,
                               target_accuracy=target_accuracy, mode=mode)
            summary = run_demo(opts, progress=lambda s: typer.echo(s, err=True))
        except (KeyError, ValueError, OSError, RuntimeError) as exc:
            _exit_error(str(exc))
            return
        typer.echo(format_summary(summary))
        if json_path is not None:
            json_path.parent.mkdir(parents=True, exist_ok=True)
            json_path.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
        typer.echo(json.dumps(summary))
        if not summary["success"]:
            sys.exit(1)
