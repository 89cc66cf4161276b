"""The commander's commands: the trial loop, the signal path, the GUI, replay, the video.

``telegrasp commander`` (the trial loop), ``simulate-dataset``,
``simulate-eeg``, ``calibrate``, ``check-flicker``, ``gui-record``,
``gui-show``, ``gui-snapshots``, ``fsm-diagram``, ``replay``, ``video-view``
and ``bench decode``.  :func:`register` adds them to the root app
(:mod:`telegrasp.lab.cli`).  Each command declares its options and calls
into the part of the commander that does the work; heavy imports stay inside
the commands, so ``telegrasp --help`` starts quickly.
"""

from __future__ import annotations

import json
import logging
import signal
from pathlib import Path
from typing import Annotated, Any

import typer
from telegrasp.commander.gui.config import RECORD_GUI, recorder_settings
from telegrasp.shared.choices import LOG_LEVELS, choice
from telegrasp.shared.fanout_options import ResumeOption, SchedulerOption, WorkersOption
from telegrasp.shared.report import emit_json, write_json

#: The words of the choice options (tests/test_cli_help.py keeps them equal to the
#: registries they name, which are not imported here to keep the command line quick).
DECODERS = ("cca", "cca_weighted", "fbcca", "trca", "tdca", "dsf")
#: The decoders that learn from trials (a pretrained file can be made for them).
TRAINED_DECODERS = ("trca", "tdca", "dsf")
EEG_SOURCES = ("virtual", "lsl", "brainflow", "npz", "xdf")
DISPLAYS = ("auto", "window", "headless")
MODE_NAMES = ("substep", "select")
PRESET_NAMES = ("paper", "exo")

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


def _unit_failure(failed: dict[str, dict[str, Any]], journal: Path) -> str:
    """One line for a sweep none of whose units finished: the first one's error (a
    user's mistake, e.g. a file that is not of the layout, as the message alone)."""
    from telegrasp.shared.fanout import error_type

    key, first = next(iter(failed.items()))
    msg = (first["error"].partition(": ")[2]
           if error_type(first["error"]) in ("SourceError", "ValueError")
           else f"{key}: {first['error']} (its traceback is in {journal})")
    more = len(failed) - 1
    return msg + (f" (and {more} more failed: {', '.join(list(failed)[1:4])}"
                  f"{', ...' if more > 3 else ''})" if more else "")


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


def _add_commander(app: typer.Typer) -> None:
    """Add ``commander`` to ``app``.

    One long function: the command's twenty options and its body, which builds
    the configuration from them and runs the trial loop, read best as one.
    """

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
            None, "--decoder", help="The decoder (all but cca and fbcca need --calibration).",
            **choice(DECODERS)),
        gaze_s: float | None = typer.Option(
            None, "--gaze-s", min=0.25, max=10.0, help="Longest gaze window, s (paper: 4); "
            "dynamic stopping may decide earlier."),
        paper: bool = typer.Option(
            False, "--paper", help="Decode as Kim et al. 2023 did: standard CCA, a fixed 4 s "
            "gaze, every block decided alike (no dynamic stopping, no stricter margin for the "
            "release); instead of --decoder, --gaze-s and --calibration."),
        record: Path | None = typer.Option(  # noqa: B008
            None, "--record", help="Folder for the run's XDF recording, GUI video, frame log "
            "and summary: sub-ID_ses-N_task-grasp_run-K_eeg.xdf (…_gui.mkv, …_framelog.csv, "
            "…_summary.json) with --subject and --session, else session.xdf (gui.mkv, "
            "gui.framelog.csv, summary.json); K is the next free run there, nothing is "
            "overwritten (session-2.xdf, ...)."),
        subject: str | None = typer.Option(
            None, "--subject", help="With --record and --session: the subject label (BIDS: "
            "letters and digits, e.g. 01)."),
        session_label: str | None = typer.Option(
            None, "--session", help="With --record and --subject: the session label (BIDS: "
            "letters and digits, e.g. 1)."),
        json_out: str | None = typer.Option(
            None, "--json", help="Write the summary (success, completion_s, commands, "
            "wrong_decisions, trials, files, ...) as JSON to this file; - for stdout."),
        video: str | None = typer.Option(
            None, "--video", help="Video stream tcp://HOST:PORT (default: executor port + 1)."),
        no_video: bool = typer.Option(False, "--no-video", help="Run without the video."),
        eeg_source: str | None = typer.Option(
            None, "--eeg", help="EEG source.", **choice(EEG_SOURCES)),
        key_file: Path | None = typer.Option(  # noqa: B008
            None, "--key-file", help="File with the pre-shared HMAC key (or TELEGRASP_KEY)."),
        scenario: Path | None = typer.Option(  # noqa: B008
            None, "--scenario", help="With --operator: the scenario the executor runs."),
        operator_object: str | None = typer.Option(
            None, "--operator", help="Let the simulated operator take this object of "
            "--scenario to its box: it chooses the block of each trial, which the virtual EEG "
            "source's subject looks at; with another source it only publishes its choice as "
            "an `intent` marker (for a virtual subject outside this process)."),
        width: int | None = typer.Option(None, "--width", help="GUI canvas width, px."),
        height: int | None = typer.Option(None, "--height", help="GUI canvas height, px."),
        max_s: float | None = typer.Option(
            None, "--max-s", min=0.0, help="Stop after this long, s (exit 1 unless the task "
            "was completed by then)."),
        display: str = typer.Option(
            "auto", "--display", help="window (vsync-locked, for a person), headless (software "
            "vsync) or auto: a window when DISPLAY/WAYLAND_DISPLAY is set and pygame is there.",
            **choice(DISPLAYS)),
        fullscreen: bool = typer.Option(False, "--fullscreen", help="Window: cover the screen."),
        screen: int | None = typer.Option(
            None, "--screen", min=0, help="Window: which display (0-based)."),
        mode: str | None = typer.Option(
            None, "--mode", help="substep: the substeps of Kim et al. 2023 (translate, "
            "posture, descend, grip force, to box); select: object selection (Reichert et al. "
            "2015), one block per object candidate the executor reports, which then grasps "
            "and places on its own ([A,G,id], [A,P,box]). Default: [commander.loop] mode, "
            "substep.", **choice(MODE_NAMES)),
        log_level: str = typer.Option("info", "--log-level", help="How much to log.",
                                      **choice(LOG_LEVELS)),
        record_gui: str | None = typer.Option(
            None, "--record-gui", help="With --record, the GUI video: compact (x264, about 14 "
            "MB a minute at 640x360, the flicker as on screen), lossless (RGB, about 140 MB a "
            "minute) or off (only the frame log) [default: [commander.recorder], compact].",
            **choice(RECORD_GUI)),
    ) -> None:
        """Run the trial loop: gaze window, decision, command, robot motion, repeated.

        Joins the EEG source, decoder, substep FSM, augmented GUI (headless:
        software vsync; recorded with --record), video receiver and command
        client, and publishes the session's markers as the LSL stream
        telegrasp-markers (setting commander.markers.enabled). While the
        executor, the video or the EEG is lost, the GUI says so and nothing is
        sent.
        Precedence: defaults < TOML < TELEGRASP_COMMANDER__* environment < these
        flags. Ctrl-C stops.

        Exit status: 0 when the task was completed, 1 when it was not (or the
        executor never answered), 2 for a usage or configuration error. With
        --operator the simulated operator says whether its object went down in
        its box; without one (a person) the task counts as completed when a
        grasp and, after it, a release (or place) were both completed ok by the
        executor (neither mode has a final state: the machine goes back to its
        start for the next object).
        """
        import asyncio

        from telegrasp.commander.config import CommanderConfig
        from telegrasp.commander.decoding.stopping import gaze_steps
        from telegrasp.commander.loop import LoopConfig, run_commander
        from telegrasp.commander.modes import MODES
        from telegrasp.commander.summary import format_summary, summary
        from telegrasp.shared.config import ConfigError, load_config
        from telegrasp.shared.logs import setup_logging
        from telegrasp.shared.naming import RunLabels

        setup_logging(log_level)
        if mode is not None and mode not in MODES:
            _exit_error(f"--mode {mode!r} is not one of {', '.join(MODES)}")
        labels = None
        if (subject is None) != (session_label is None):
            _exit_error("--subject and --session go together")
        if subject is not None and session_label is not None:
            if record is None:
                _exit_error("--subject and --session name a recording: give --record too")
            try:
                labels = RunLabels(subject, session_label)
            except ValueError as exc:
                _exit_error(f"--subject/--session: {exc}")
        dec: dict[str, Any] = {"method": decoder,
                               "calibration": str(calibration) if calibration else None}
        if gaze_s is not None:
            dec["steps_s"] = gaze_steps(gaze_s)
        if paper:
            from telegrasp.commander.decoding.config import PAPER_DECODER

            if decoder is not None or gaze_s is not None or calibration is not None:
                _exit_error("--paper sets the decoder, the gaze and the calibration (none): "
                            "leave out --decoder, --gaze-s and --calibration")
            dec = dict(PAPER_DECODER)
        overrides: dict[str, Any] = {
            "executor": executor, "decoder": dec,
            "video": {"url": video}, "gui": {"width": width, "height": height},
            "eeg": {"source": eeg_source}, "loop": {"mode": mode},
            "recorder": recorder_settings(record_gui),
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
            from telegrasp.shared.scenario import SCENARIO_DIR

            sc = scenario or SCENARIO_DIR / "default.toml"
            try:
                task = task_from_scenario(sc, operator_object)
            except (KeyError, ValueError) as exc:
                _exit_error(str(exc))
                return
            # like a person at the controls, it tries the grasp again a few more times
            # than the benches' operator before it gives up
            operator = SelectOperator(task) if cfg.loop.mode == "select" else \
                SimulatedOperator(task, Compositor(cfg.gui).table, max_grasps=5)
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
                use_video=not no_video, labels=labels, **shown)

        try:
            result = asyncio.run(main())
        except (ValueError, OSError, RuntimeError) as exc:
            _exit_error(str(exc))
            return
        finally:
            if "display" in shown:
                shown["display"].close()
        report = summary(result, operator, cfg)
        if result.run is not None:
            report["files"]["summary"] = str(result.run.summary)
            result.run.summary.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
        if json_out is not None:
            try:
                write_json(report, json_out)
            except OSError as exc:
                _exit_error(f"cannot write {json_out}: {exc.strerror or exc}")
        typer.echo(format_summary(report), err=json_out == "-")
        if not report["success"]:
            typer.echo(f"error: task not completed: {report['outcome']}", err=True)
            raise typer.Exit(1)


# -- the signal path: virtual subjects, calibration, the decoding benchmark -----------------


def simulate_dataset(
    out: Annotated[Path, typer.Option("--out", help="Folder for subjectNN.npz files.")],
    preset: str = typer.Option("paper", "--preset", help="Virtual population preset.",
                               **choice(PRESET_NAMES)),
    subjects: int = typer.Option(6, "--subjects", min=1, help="Number of subjects."),
    seed: int = typer.Option(0, "--seed", help="Population seed."),
) -> None:
    """Write virtual-subject trials in the SSVEP-Exo npz layout (one file per subject)."""
    from telegrasp.commander.virtual.config import PRESETS
    from telegrasp.commander.virtual.dataset import write_dataset

    if preset not in PRESETS:
        raise typer.BadParameter(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    write_dataset(out, PRESETS[preset], subjects, seed)
    print(f"wrote {subjects} files to {out}")


def simulate_eeg(
    preset: str = typer.Option("paper", "--preset", help="Virtual population preset.",
                               **choice(PRESET_NAMES)),
    subject: int = typer.Option(0, "--subject", help="Subject index in the population."),
    seed: int = typer.Option(0, "--seed", help="Population seed."),
    name: str = typer.Option("telegrasp-virtual", "--name", help="LSL stream name."),
    target: int | None = typer.Option(
        None, "--target", help="Block the subject looks at (1-based; none = no block)."),
    duration: float = typer.Option(0.0, "--duration", help="Stop after this many s (0 = "
                                   "run until interrupted)."),
    unit: str = typer.Option("volts", "--unit", help="Unit of the published samples: volts, "
                             "millivolts, microvolts or nanovolts (each channel's <unit>)."),
    watch_screen: str | None = typer.Option(
        None, "--watch-screen", help="X11 display (e.g. :95) whose 'telegrasp' window the "
        "subject watches: the luminance comes from its pixels, not from here."),
    markers: str | None = typer.Option(
        None, "--markers", help="With --watch-screen: the marker stream that says where the "
        "subject looks and where the blocks are [default telegrasp-markers]."),
    capture_hz: float = typer.Option(
        0.0, "--capture-hz", help="With --watch-screen: screen captures per second (0 = twice "
        "the window's refresh rate)."),
) -> None:
    """Publish a virtual subject's EEG as a real LSL outlet.

    Without --watch-screen the stimulus is generated here and the subject looks
    at --target. With --watch-screen DISPLAY the subject is a rehearsal rig's
    stand-in for a person: it sees only the blocks' pixels on that X11 display
    (the window titled 'telegrasp', found again when it closes and reopens) and
    looks where the marker stream's cue and intent markers say. Free selection
    cannot be answered this way (the report is a key press): the subject then
    looks at blocks of its own choosing.
    """
    from telegrasp.commander.eeg.units import canonical_unit
    from telegrasp.commander.markers import STREAM_NAME
    from telegrasp.commander.virtual.config import PRESETS
    from telegrasp.commander.virtual.outlet import publish_lsl
    from telegrasp.commander.virtual.outlet import watch_screen as watch

    if preset not in PRESETS:
        raise typer.BadParameter(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    p = PRESETS[preset]
    if target is not None and not 1 <= target <= len(p.freqs):
        raise typer.BadParameter(f"--target must be 1..{len(p.freqs)}")
    try:
        unit = canonical_unit(unit)
    except ValueError as exc:
        raise typer.BadParameter(f"--unit: {exc}") from None
    if watch_screen is None:
        if markers is not None or capture_hz:
            raise typer.BadParameter("--markers and --capture-hz need --watch-screen")
        publish_lsl(p, subject, seed, name, target, duration, say=print, unit=unit)
        return
    if target is not None:
        raise typer.BadParameter("--target and --watch-screen exclude each other: the "
                                 "watching subject looks where the markers say")
    if capture_hz < 0:
        raise typer.BadParameter(f"--capture-hz must be >= 0, got {capture_hz}")
    markers = markers or STREAM_NAME
    if "'" in markers:
        raise typer.BadParameter(f"--markers {markers!r} must not contain a quote")
    import threading

    from telegrasp.commander.virtual.screen import ScreenError

    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        watch(p, subject, seed, name, watch_screen, markers, duration, say=print, unit=unit,
              capture_hz=capture_hz, stop=stop)
    except ScreenError as exc:
        _exit_error(str(exc))
    finally:
        signal.signal(signal.SIGTERM, previous)


def calibrate(
    out: Annotated[Path, typer.Option("--out", help="Per-user file to write.")] = Path(
        "calibration.npz"),
    source: str = typer.Option(
        "virtual", "--source", **choice(("virtual", "lsl", "brainflow")),
        help="virtual (simulated time without --display), lsl or "
        "brainflow (real time, shown on --display)."),
    display: str | None = typer.Option(
        None, "--display", help="window (for a person: the blocks flicker there), headless "
        "(software vsync) or auto [default for lsl and brainflow; none for virtual: "
        "simulated time].", **choice(DISPLAYS)),
    board_id: int | None = typer.Option(
        None, "--board-id", help="BrainFlow board id [default: [commander.eeg.brainflow]]."),
    preset: str = typer.Option("paper", "--preset", help="Virtual subject preset.",
                               **choice(PRESET_NAMES)),
    subject: int = typer.Option(0, "--subject", help="Virtual subject index."),
    seed: int = typer.Option(0, "--seed", help="Population and target-order seed."),
    trials: int = typer.Option(60, "--trials", help="Trials (multiple of the blocks)."),
    rest_trials: int = typer.Option(
        0, "--rest-trials", help="Extra trials looking at no block (for no control)."),
    selection: str = typer.Option(
        "cued", "--selection", **choice(("cued", "free")),
        help="cued: the cue shows the target; free: choose any "
        "block, then report which (the report is the label)."),
    lsl_name: str | None = typer.Option(
        None, "--lsl-name", help="LSL stream name [default: [commander.eeg.lsl]]."),
    config: Path | None = typer.Option(  # noqa: B008
        None, "--config", "-c", help="TOML file with a [commander] table (default "
        "configs/commander.toml): the GUI's canvas, refresh rate and blocks (their "
        "frequencies are the session's), the EEG source's settings and filters."),
    width: int | None = typer.Option(None, "--width", help="GUI canvas width, px."),
    height: int | None = typer.Option(None, "--height", help="GUI canvas height, px."),
    executor: str | None = typer.Option(
        None, "--executor", help="HOST:PORT of an executor: its video under the blocks "
        "(port + 1; needs --key-file). Default: a neutral background."),
    key_file: Path | None = typer.Option(  # noqa: B008
        None, "--key-file", help="File with the pre-shared HMAC key (or TELEGRASP_KEY)."),
    fullscreen: bool = typer.Option(False, "--fullscreen", help="Window: cover the screen."),
    screen: int | None = typer.Option(
        None, "--screen", min=0, help="Window: which display (0-based)."),
    no_markers: bool = typer.Option(
        False, "--no-markers", help="Do not publish the LSL marker stream."),
    marker_wait: float = typer.Option(
        0.0, "--marker-wait", min=0, help="Wait up to this long for a consumer of the LSL "
        "marker stream (a recorder, a rig following the cues) before starting, s."),
    plot_path: Annotated[Path | None, typer.Option(
        "--plot", help="PNG report (default: beside --out).")] = None,
    xdf: Annotated[Path | None, typer.Option(
        "--xdf", help="XDF recording of the session's EEG and markers (default: beside "
        "--out, numbered if one is there already).")] = None,
    no_xdf: bool = typer.Option(False, "--no-xdf", help="Do not record the session."),
    json_out: Annotated[Path | None, typer.Option(
        "--json", help="Write a JSON summary here (- for standard output, the report then "
        "goes to standard error): trials, files, cross-validated accuracy by window of "
        "each calibrated decoder.")] = None,
) -> None:
    """The paper's calibration session: 1 s rest, 2 s cue, 4 s gaze, 1 s feedback.

    With lsl or brainflow (or virtual with --display) the six blocks are shown
    as in the commander (its [commander.gui] settings): steady, the target
    ringed in yellow with "look at block N" during the cue, flickering during
    the gaze (the phase restarts at the onset frame, whose flip time is the
    onset), the block standard CCA chose ringed in green as feedback. The
    markers go to the XDF and to the LSL stream telegrasp-markers, with the
    flip times. Escape or closing the window ends the session.

    Writes the per-user file (--out), its PNG report and an XDF recording of
    the raw EEG and the markers, written as the session runs. With --selection
    free no target is cued: choose any block during the cue, look at it, and
    press its number when asked (in the window; in the terminal when
    headless; 0: I did not keep to one block, the trial is left out).
    """

    from telegrasp.commander import calibration as cal
    from telegrasp.commander.calibration_live import (
        CalibrationFailed,
        run_calibration,
        screen_options,
    )
    from telegrasp.commander.virtual.config import PRESETS

    if source not in ("virtual", "lsl", "brainflow"):
        raise typer.BadParameter("--source must be virtual, lsl or brainflow")
    if source == "virtual" and preset not in PRESETS:
        raise typer.BadParameter(f"--preset must be one of {', '.join(sorted(PRESETS))}, "
                                 f"got {preset!r}")
    if selection not in ("cued", "free"):
        raise typer.BadParameter(f"--selection must be cued or free, got {selection!r}")
    try:
        cfg = cal.CalibrationConfig(n_trials=trials, seed=seed, rest_trials=rest_trials,
                                    selection=selection)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    if display is None and source != "virtual":
        display = "auto"
    shown = None
    if display is None:
        given = [flag for flag, v in (("--executor", executor), ("--screen", screen),
                                      ("--width", width), ("--height", height))
                 if v is not None] + (["--fullscreen"] if fullscreen else [])
        if given:
            raise typer.BadParameter(f"{', '.join(given)} need --display: the virtual "
                                     "session without one runs in simulated time, unseen")
    else:
        try:
            shown = screen_options(display, config, width=width, height=height,
                                   executor=executor, key_file=key_file,
                                   fullscreen=fullscreen, screen=screen,
                                   markers=not no_markers, marker_wait_s=marker_wait)
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from None
    # the blocks the session will have: the preset's in simulated time, else the screen's
    from telegrasp.commander.fsm import N_BLOCKS

    n_blocks = len(PRESETS[preset].freqs) if shown is None and source == "virtual" else N_BLOCKS
    try:
        cal.schedule(cfg.n_trials, n_blocks, cfg.seed, cfg.rest_trials, cfg.selection)
    except ValueError as exc:
        raise typer.BadParameter(f"--trials: {exc}") from None
    xdf_path = None if no_xdf else _recording_path(xdf, out)
    try:
        run = run_calibration(cfg, source, out, plot_path, xdf_path, preset=preset,
                              subject=subject, seed=seed, lsl_name=lsl_name,
                              board_id=board_id, screen=shown,
                              cross_validation=json_out is not None)
    except CalibrationFailed as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    to_stdout = json_out is not None and str(json_out) == "-"
    for line in run.lines:
        typer.echo(line, err=to_stdout)
    if json_out is not None:
        try:
            write_json(run.summary, json_out)
        except OSError as exc:
            _exit_error(f"cannot write {json_out}: {exc.strerror or exc}")
        if not to_stdout:
            typer.echo(f"wrote the summary to {json_out}")


def _recording_path(xdf: Path | None, out: Path) -> Path:
    """The XDF path: ``xdf`` (refused when it exists), else beside ``out``, numbered."""
    if xdf is not None:
        if xdf.exists():
            raise typer.BadParameter(f"{xdf} exists: recordings are never overwritten; give "
                                     "another --xdf or --no-xdf")
        xdf.parent.mkdir(parents=True, exist_ok=True)
        return xdf
    out.parent.mkdir(parents=True, exist_ok=True)
    path, n = out.with_suffix(".xdf"), 1
    while path.exists():
        path, n = out.with_name(f"{out.stem}-{n}.xdf"), n + 1
    return path


def bench_decode(
    dataset: Annotated[Path | None, typer.Option(
        "--dataset", help="An npz of the SSVEP-Exo layout, or a folder of them.")] = None,
    json_out: Annotated[Path | None, typer.Option(
        "--json", help="Also write the JSON here.")] = None,
    simulated: int = typer.Option(
        0, "--simulated", help="Instead, run on N virtual subjects of the paper preset."),
    seed: int = typer.Option(0, "--seed", help="Population seed for --simulated."),
    decoders: str = typer.Option("cca,cca_weighted,fbcca,trca,tdca,dsf", "--decoders",
                                 help="Comma-separated decoder names."),
    windows: str = typer.Option("0.5,1,2,4", "--windows", help="Window lengths, seconds."),
    start: float | None = typer.Option(
        None, "--start", help="Window start after t=0, s (default: file's window_start, "
        "else 1 s after the cue)."),
    gaze_shift: float = typer.Option(
        1.0, "--gaze-shift", help="Seconds added to each window in the ITR (gaze shift)."),
    dynamic: str = typer.Option(
        "cca,fbcca,tdca", "--dynamic",
        help="Decoders also run with dynamic stopping (comma-separated; '' for none)."),
    target_accuracy: float = typer.Option(
        0.9, "--target-accuracy", help="Accuracy dynamic stopping aims for (0..1)."),
    png: Annotated[Path | None, typer.Option(
        "--png", help="Also save a PNG of accuracy and ITR against window length per "
        "decoder.")] = None,
    reference: bool = typer.Option(
        False, "--reference", help="Also compare TRCA with meegkit's and TDCA with metabci's "
        "(pip install 'telegrasp[reference]'), leave-one-block-out at each window; printed, "
        "and in the JSON as 'reference'."),
    train: Annotated[Path | None, typer.Option(
        "--train", help="Train the calibrated decoders on these people instead (an npz or "
        "a folder of them; a subject also in --dataset is left out of its own training) "
        "and test each --dataset subject with none of its labelled trials.")] = None,
    calibration_trials: int = typer.Option(
        0, "--calibration-trials", min=0, help="With --train: also train on the first K "
        "labelled trials per class of the tested subject (not scored)."),
    recentre: bool = typer.Option(
        True, "--recentre/--no-recentre", help="With --train: recentre each person's EEG "
        "(the tested one causally, as live)."),
    workers: WorkersOption = 1,
    scheduler: SchedulerOption = None,
    resume: ResumeOption = None,
) -> None:
    """Accuracy, ITR and time per decision of every decoder, per subject and mean.

    Each subject is a unit of its own (--workers, --scheduler); the finished ones
    are journalled beside --json PATH (PATH.jsonl, else ./bench-decode.jsonl), which
    --resume reads to skip them.  With --train the calibrated decoders are trained on
    other people (no dynamic stopping or "no control" then).
    """
    from telegrasp.commander.decoding.bench import (
        file_refs,
        load_subject,
        plot_report,
        run_bench,
        simulated_refs,
        summary_lines,
    )
    from telegrasp.shared.fanout import journal_beside
    from telegrasp.shared.fanout_options import run_units

    names = [d.strip() for d in decoders.split(",") if d.strip()]
    try:
        wins = [float(w) for w in windows.split(",")]
    except ValueError:
        raise typer.BadParameter(f"--windows {windows!r} is not a comma-separated list of "
                                 "seconds, e.g. 0.5,1,2,4") from None
    if simulated > 0:
        subjects = simulated_refs(simulated, seed)
        source = f"simulated paper preset, {simulated} subjects, seed {seed}"
    elif dataset is not None:
        from telegrasp.commander.eeg.base import SourceError

        try:
            subjects = file_refs(dataset)
        except SourceError as exc:
            _exit_error(str(exc))
        source = str(dataset)
    else:
        raise typer.BadParameter("give --dataset PATH or --simulated N")
    transfer = None
    if train is not None:
        from telegrasp.commander.decoding.bench import Transfer
        from telegrasp.commander.eeg.base import SourceError

        if reference:
            _exit_error("--reference compares within-subject decoders: leave out --train")
        try:
            transfer = Transfer(tuple(file_refs(train)), calibration_trials, recentre)
        except SourceError as exc:
            _exit_error(f"--train: {exc}")
    elif calibration_trials:
        _exit_error("--calibration-trials needs --train (the people to train on)")
    journal = journal_beside(json_out, Path.cwd(), "bench-decode")
    result = run_bench(subjects, source, names, wins, start, gaze_shift,
                       [d.strip() for d in dynamic.split(",") if d.strip()],
                       target_accuracy, workers=workers, scheduler=scheduler,
                       journal=journal, resume=resume, transfer=transfer, run=run_units)
    if not result["per_subject"]:  # every subject failed: say why, in one line
        _exit_error(_unit_failure(result["failed_units"], journal))
    for line in summary_lines(result, names):
        print(line)
    if reference:
        from telegrasp.commander.decoding.reference import compare, mean_comparison

        try:
            per_ref = [compare(load_subject(ref), wins) for name, ref in subjects
                       if name in result["per_subject"]]
        except ValueError as exc:
            _exit_error(str(exc))
        result["reference"] = mean_comparison(per_ref)
        for ref, why in result["reference"]["skipped"].items():
            print(f"{ref:13s} skipped: {why}")
        for ref, by_w in result["reference"].items():
            if ref == "skipped":
                continue
            row = "  ".join(f"{w}: {100 * v['reference']:5.1f}% vs {100 * v['ours_plain']:5.1f}%"
                            f" ({v['diff_plain_points']:+.1f})" for w, v in by_w.items())
            print(f"{ref:13s} reference vs ours without augmentation: {row}")
    if png is not None:
        try:
            plot_report(result, png)
        except OSError as exc:
            _exit_error(f"cannot write {png}: {exc}")
    emit_json(result, json_out)


def pretrain_cmd(
    dataset: Annotated[Path, typer.Option(
        "--dataset", help="Other people's recordings: a folder of npz files of the SSVEP-Exo "
        "layout (one person each; real, or from telegrasp simulate-dataset).")],
    out: Annotated[Path, typer.Option("--out", help="The pretrained file to write.")],
    decoder: str = typer.Option("dsf", "--decoder", help="The calibrated decoder it is for.",
                                **choice(TRAINED_DECODERS)),
    start: float | None = typer.Option(
        None, "--start", help="Window start after the files' t = 0, s (default: their "
        "window_start, else 1 s); the commander's decoder.latency_s must equal it."),
    length: float = typer.Option(4.0, "--length", min=0.5, help="Window length kept, s (at "
                                 "least the commander's longest step)."),
) -> None:
    """A decoder file from other people's data, for a user with no calibration.

    `telegrasp commander --calibration FILE --decoder D` fits D on these people's
    trials, each person recentred (their EEG mapped to an identity mean
    covariance), and recentres the user's own EEG as it comes, from their first
    gaze on; no labelled trial of the user is needed. The stopping margins come
    from leave-one-person-out scores. Prints the leave-one-person-out accuracy:
    what a new user can expect.
    """
    from telegrasp.commander import calibration as cal
    from telegrasp.commander.eeg.base import SourceError
    from telegrasp.commander.pretrain import pretrain, report

    try:
        result = pretrain(dataset, decoder, start_s=start, length_s=length,
                          progress=lambda m: typer.echo(m, err=True))
    except (SourceError, ValueError) as exc:  # a file's contents (e.g. a class with no trials)
        _exit_error(str(exc))
        return
    typer.echo(report(result))
    try:
        cal.save(result, out)
    except OSError as exc:
        _exit_error(f"cannot write {out}: {exc.strerror or exc}")
    typer.echo(f"wrote {out}")


# -- the GUI ------------------------------------------------------------------------------


def check_flicker_cmd(
    log_file: Path = typer.Argument(..., help="A frame log (*.framelog.csv)."),  # noqa: B008
    segment_s: float = typer.Option(1.0, help="Segment length for phase drift, s."),
    max_freq_error_hz: float = typer.Option(0.01, help="Pass limit on |frequency error|, Hz."),
    max_drift_deg: float = typer.Option(10.0, help="Pass limit on phase drift, degrees."),
    json_out: str | None = typer.Option(
        None, "--json", help="Write the report as JSON to this file; - for standard output "
        "(the text report then goes to standard error)."),
    video: Path | None = typer.Option(  # noqa: B008
        None, "--video", help="Fit from this GUI recording's pixels instead (the video "
        "written beside the log): does the recording show the flicker the screen showed?"),
) -> None:
    """Fit each block's flicker frequency and phase from a frame log alone.

    Reports the measured refresh rate, dropped frames, each block's fitted
    frequency and its error, phase error at onset and phase drift over the
    log. Exits with status 1 when a limit is exceeded, 2 when the log
    cannot be read.
    """
    from telegrasp.commander.gui.flicker import check_flicker, format_report
    from telegrasp.commander.gui.framelog import FrameLogError, read_framelog

    try:
        framelog = read_framelog(log_file)
        if video is not None:
            from telegrasp.commander.gui.videolog import framelog_from_video

            framelog = framelog_from_video(video, framelog)
        report = check_flicker(framelog, segment_s, max_freq_error_hz, max_drift_deg)
    except (FrameLogError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(format_report(report), err=json_out == "-")
    if json_out is not None:
        from telegrasp.shared.report import write_json

        try:
            write_json(report.to_dict(), json_out)
        except OSError as exc:
            _exit_error(f"cannot write {json_out}: {exc.strerror or exc}")
    if not report.ok:
        raise typer.Exit(1)


def gui_record(
    seconds: float = typer.Option(30.0, min=0.1, help="Length of the recording, s."),
    refresh: float = typer.Option(64.0, min=30, max=360, help="Display refresh rate, Hz."),
    out: Path = typer.Option(Path("gui.mkv"), help="Video file to write (Matroska)."),  # noqa: B008
    width: int = typer.Option(1920, help="Canvas width, px."),
    height: int = typer.Option(1080, help="Canvas height, px."),
    codec: str = typer.Option("libx264rgb", help="libx264rgb or ffv1 (lossless) or libx264 "
                              "(compact).", **choice(("libx264rgb", "ffv1", "libx264"))),
    trial_s: float = typer.Option(5.0, min=1.0, help="Length of one scripted trial, s."),
    executor: str = typer.Option(
        "127.0.0.1:47800", help="Executor command HOST:PORT (its video is on PORT+1)."
    ),
    video: str | None = typer.Option(None, help="Video stream tcp://HOST:PORT (overrides)."),
    live: bool = typer.Option(True, help="Try the executor's live stream first."),
    wait_s: float = typer.Option(2.0, help="How long to wait for a first live frame, s."),
) -> None:
    """Render the composited GUI headless to a lossless video, one frame per display frame.

    Cycles through every substep with a scripted operator (five-second
    trials by default). Over the executor's live stream when a frame
    arrives within --wait-s (then paced in real time by a software vsync),
    otherwise over a moving test pattern in simulated time. Writes the
    frame log beside the file and checks it.
    """
    from telegrasp.commander.gui.tools import LiveSource, record_gui

    lines = record_gui(out, seconds, refresh, width, height, codec, trial_s,
                       LiveSource(executor, video, live, wait_s),
                       say=lambda s: typer.echo(s, err=True))
    for line in lines:
        typer.echo(line)


def gui_show(
    seconds: float = typer.Option(60.0, min=0.1, help="How long to show, s."),
    refresh: float = typer.Option(64.0, min=30, max=360,
                                  help="The display's refresh rate, Hz (set it to match)."),
    width: int = typer.Option(1920, help="Canvas width, px."),
    height: int = typer.Option(1080, help="Canvas height, px."),
    fullscreen: bool = typer.Option(False, help="Cover the whole screen."),
    trial_s: float = typer.Option(5.0, min=1.0, help="Length of one scripted trial, s."),
    executor: str = typer.Option(
        "127.0.0.1:47800", help="Executor command HOST:PORT (its video is on PORT+1)."
    ),
    video: str | None = typer.Option(None, help="Video stream tcp://HOST:PORT (overrides)."),
    live: bool = typer.Option(True, help="Try the executor's live stream first."),
    log_file: Path | None = typer.Option(None, "--log", help="Write the frame log here."),  # noqa: B008
) -> None:
    """Show the scripted substep cycle in a vsync-locked window (needs the 'display' extra).

    Over the executor's live stream when reachable, else the test pattern.
    Escape or closing the window stops it. Reports dropped frames.
    """
    from telegrasp.commander.gui.presenters import PresenterUnavailable
    from telegrasp.commander.gui.tools import LiveSource, show_gui

    try:
        show_gui(seconds, refresh, width, height, fullscreen, trial_s,
                 LiveSource(executor, video, live, 1.0), log_file, echo=typer.echo)
    except PresenterUnavailable as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None


def gui_snapshots(
    out: Path = typer.Option(..., help="Folder for substep_<name>.png (the golden "  # noqa: B008
                             "images: tests/golden)."),
    width: int = typer.Option(480, help="Image width, px."),
    height: int = typer.Option(270, help="Image height, px."),
) -> None:
    """Write one still image per substep over the test pattern (the golden images).

    Golden images: --out tests/golden --width 480 --height 270. The README's
    figures over the robot's camera: python -m telegrasp.lab.screens.
    """
    from telegrasp.commander.gui.snapshots import write_snapshots

    for path in write_snapshots(out, width, height):
        typer.echo(str(path))


def fsm_diagram(
    out: Path | None = typer.Option(None, help="Write to this file instead of stdout."),  # noqa: B008
    fenced: bool = typer.Option(False, help="Wrap in a ```mermaid fence for Markdown."),
    table: bool = typer.Option(False, help="Print the block assignment table (Markdown)."),
) -> None:
    """Print the substep state diagram (Mermaid), generated from the FSM's tables.

    With --table, the block-to-command assignment of every substep instead.
    """
    from telegrasp.commander.fsm import assignment_table, mermaid_diagram

    if table:
        text = assignment_table()
    else:
        text = mermaid_diagram()
        if fenced:
            text = "```mermaid\n" + text + "```\n"
    if out is None:
        typer.echo(text, nl=False)
    else:
        out.write_text(text, encoding="utf-8")


# -- replay and the video -----------------------------------------------------------------


def replay_cmd(
    path: Path = typer.Argument(
        ..., help="Session recording (.xdf) written by the commander or demo."
    ),
    decoder: str = typer.Option(
        "cca", "--decoder", help="The decoder.", **choice(DECODERS)
    ),
    calibration: Path | None = typer.Option(
        None, "--calibration", help="Per-user file (needed by all but cca and fbcca)."
    ),
    gaze_s: float = typer.Option(
        4.0, "--gaze-s", min=0.5, max=10.0, help="Longest gaze window, s."
    ),
    dynamic: bool = typer.Option(
        False, "--dynamic/--fixed", help="Dynamic stopping (default: fixed window)."
    ),
    config: Path | None = typer.Option(
        None, "--config", "-c", help="Commander TOML (block frequencies, filters)."
    ),
    json_path: Path | None = typer.Option(
        None, "--json", help="Also write the result here."
    ),
    chunk_samples: int | None = typer.Option(
        None,
        "--chunk-samples",
        min=1,
        help="Feed the EEG through the live path in chunks of this many samples "
        "(default: eeg.replay.chunk_s of the config, 0.04 s, as the live sources deliver).",
    ),
) -> None:
    """Run a decoder over a recording's EEG, trial by trial; compare with the live decisions.

    Prints a line per trial (intended, recorded and replayed block) and the
    accuracies; the JSON object is the last line.
    """
    from telegrasp.commander.replay import ReplayError, replay_recording, summarise
    from telegrasp.shared.config import ConfigError

    try:
        trials = replay_recording(path, decoder, calibration, gaze_s, dynamic, config,
                                  chunk_samples)
    except (ConfigError, ReplayError, ValueError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    result = summarise(trials)
    for t in trials:
        typer.echo(
            f"trial {t.trial:3d} {t.substep:<11} intended {t.intended!s:>4}  "
            f"recorded {t.recorded!s:>4}  replayed {t.replayed!s:>4} ({t.replayed_outcome}, "
            f"{t.replayed_window_s:.2f} s)"
        )
    typer.echo(
        f"{decoder}: replayed accuracy {result['replayed_accuracy']}, recorded "
        f"{result['recorded_accuracy']}, agreement {result['agreement']}"
    )
    text = json.dumps({"decoder": decoder, "gaze_s": gaze_s, **result})
    if json_path is not None:
        json_path.write_text(text + "\n")
    typer.echo(text)


def video_view(
    address: Annotated[
        str, typer.Argument(help="The executor's video stream, HOST:PORT or tcp://HOST:PORT.")
    ],
    seconds: Annotated[
        float,
        typer.Option("--seconds", min=0.0, help="Stop after this long (0: until Ctrl-C)."),
    ] = 0.0,
    every: Annotated[
        float, typer.Option("--every", min=0.1, help="Print stats this often, s.")
    ] = 1.0,
    serve: Annotated[
        str | None,
        typer.Option(
            "--serve",
            help="Also re-serve the received stream, plain MPEG-TS with no hello, on this "
            "loopback HOST:PORT (e.g. 127.0.0.1:47811), for ffplay tcp://HOST:PORT.",
        ),
    ] = None,
    key_file: Annotated[
        Path | None,
        typer.Option(
            "--key-file",
            help="Pre-shared key file, when the executor has one (or TELEGRASP_KEY).",
        ),
    ] = None,
) -> None:
    """Receive an executor's video stream and print the receiver's stats as JSON lines.

    With a key (--key-file or TELEGRASP_KEY) it passes the video hello as a viewer.
    --serve hands the stream on to standard tools that cannot authenticate.
    """
    from telegrasp.commander.video.config import VideoReceiverConfig
    from telegrasp.commander.video.relay import TsRelay
    from telegrasp.commander.video.view import watch
    from telegrasp.protocol.config import NetworkConfig
    from telegrasp.shared.config import format_host_port, is_loopback, parse_host_port
    from telegrasp.shared.logs import setup_logging

    setup_logging("info")
    try:
        cfg = VideoReceiverConfig(url=address)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    try:
        key = NetworkConfig(key_file=key_file).load_key()
    except ValueError as exc:
        _exit_error(str(exc))
        return
    try:
        relay_at = None if serve is None else parse_host_port(serve)
    except ValueError as exc:
        _exit_error(f"--serve {serve}: {exc}")
        return
    relay = None
    if relay_at is not None:
        if not is_loopback(relay_at[0]):
            _exit_error(f"--serve {serve}: the re-served stream has no authentication, so it "
                        "is offered on a loopback address only (127.0.0.1 or ::1)")
        try:
            relay = TsRelay(*relay_at)
        except OSError as exc:
            _exit_error(f"--serve {serve}: {exc.strerror or exc}")
            return
        typer.echo(f"re-serving the stream as plain MPEG-TS on "
                   f"tcp://{format_host_port(*relay.address)}", err=True)
    watch(cfg, key, relay, seconds, every, emit=lambda stats: typer.echo(json.dumps(stats)))


def eeg_check(
    source: Annotated[str, typer.Option(
        "--source", help="lsl, brainflow, or virtual (the built-in virtual subject in real "
        "time, for trying it out).", **choice(("lsl", "brainflow", "virtual")))],
    lsl_name: Annotated[str | None, typer.Option(
        "--lsl-name", help="LSL stream name (default: eeg.lsl.name, any stream of type "
        "EEG).")] = None,
    board_id: Annotated[int | None, typer.Option(
        "--board-id", help="BrainFlow board id (default: eeg.brainflow.board_id, -1 = the "
        "synthetic board).")] = None,
    seconds: Annotated[float, typer.Option("--seconds", help="How long to record, s.")] = 10.0,
    line_hz: Annotated[float, typer.Option(
        "--line-hz", help="Mains frequency, Hz (50 or 60).")] = 50.0,
    json_path: Annotated[str | None, typer.Option(
        "--json", help="Write the result as JSON to this file ('-': stdout, the table then "
        "goes to stderr).")] = None,
    png: Annotated[Path | None, typer.Option(
        "--png", help="Write a figure: the last 5 s of traces and the spectra.")] = None,
    unit: Annotated[str | None, typer.Option(
        "--unit", help="LSL: unit of the channels whose unit the stream does not name "
        "(eeg.lsl.unit), e.g. microvolts.")] = None,
    config: Annotated[Path | None, typer.Option(
        "--config", "-c", help="Commander TOML, for its eeg settings (LSL, BrainFlow, "
        "quality thresholds).")] = None,
) -> None:
    """Check the EEG signal before a session.

    Records --seconds from the source, then prints per channel: the RMS of the signal
    with its mean removed (µV); the line noise, the peak amplitude of the mains component
    at --line-hz (µV; from a Welch spectrum with 2 s Hann segments: the power within
    ±1 Hz less the background 2 to 5 Hz either side); flat and saturated (the thresholds
    of the commander's eeg.quality settings). For the stream: the measured rate
    (samples per second as they arrived), the unit the source sent, the clock offset
    (median over chunks of perf_counter at receipt minus the newest sample's timestamp,
    s: the delivery delay, since timestamps are on that clock) and the gaps. Exit 0: no
    channel flat or saturated; 1: some are, or no samples came; 2: a usage error
    (unknown source, stream not found).
    """
    from telegrasp.commander.config import CommanderConfig
    from telegrasp.commander.eeg import check
    from telegrasp.commander.eeg.base import SourceError
    from telegrasp.commander.eeg.registry import open_source
    from telegrasp.shared.config import ConfigError, load_config

    if source not in ("lsl", "brainflow", "virtual"):
        _exit_error(f"--source {source!r} is not one of lsl, brainflow, virtual")
    if not seconds > 0 or not line_hz > 0:
        _exit_error("--seconds and --line-hz must be above 0")
    overrides = {"eeg": {"source": source, "lsl": {"name": lsl_name, "unit": unit},
                         "brainflow": {"board_id": board_id}}}
    try:
        cfg = load_config(CommanderConfig, "commander", path=config,
                          overrides=_prune(overrides)).eeg
    except ConfigError as exc:
        _exit_error("; ".join(line.strip() for line in str(exc).splitlines()))
        return
    try:
        src = open_source(cfg, realtime=True) if source == "virtual" else open_source(cfg)
        src.open()
    except SourceError as exc:
        _exit_error(str(exc))
        return
    try:
        if line_hz >= src.info.rate / 2:
            _exit_error(f"--line-hz {line_hz:g} must be below Nyquist ({src.info.rate / 2:g} "
                        "Hz)")
        capture = check.collect(src, seconds)
    except SourceError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    finally:
        src.close()
    try:
        result = check.summarise(capture, line_hz, cfg.quality, source=source)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    to_stdout = json_path == "-"
    typer.echo(check.format_table(result), err=to_stdout)
    try:
        if json_path is not None:
            write_json(result, json_path)
        if png is not None:
            typer.echo(f"wrote {check.plot(capture, result, png)}", err=to_stdout)
    except OSError as exc:
        _exit_error(f"cannot write: {exc}")
    raise typer.Exit(0 if result["ok"] else 1)


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add the commander's commands to ``app`` and ``bench decode`` to ``bench``."""
    app.command("video-view")(video_view)
    _add_commander(app)
    app.command("simulate-dataset")(simulate_dataset)
    app.command("simulate-eeg")(simulate_eeg)
    app.command("calibrate")(calibrate)
    app.command("pretrain")(pretrain_cmd)
    app.command("check-flicker")(check_flicker_cmd)
    app.command("gui-record")(gui_record)
    app.command("gui-show")(gui_show)
    app.command("gui-snapshots")(gui_snapshots)
    app.command("fsm-diagram")(fsm_diagram)
    app.command("replay")(replay_cmd)
    app.command("eeg-check")(eeg_check)
    bench.command("decode")(bench_decode)
