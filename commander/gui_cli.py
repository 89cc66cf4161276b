"""CLI of the GUI part: check-flicker, gui-record, gui-snapshots, fsm-diagram, bench gui."""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import typer
from telegrasp.shared.report import emit_json

log = logging.getLogger(__name__)


def _framelog_path(out: Path) -> Path:
    """The frame log written beside a recording: ``demo.mkv`` -> ``demo.framelog.csv``."""
    return out.with_suffix(".framelog.csv")


def _with_status(scene_at: Any, source: Any) -> Any:
    """``scene_at`` with the video source's status line ("video stale") added."""
    from dataclasses import replace

    status = getattr(source, "status", None)
    if status is None:
        return scene_at
    return lambda t: replace(scene_at(t), status=status())


def _open_live_source(executor: str, video: str | None, wait_s: float) -> Any:
    """A receiver of the executor's stream if a frame arrives within ``wait_s``, else None."""
    try:
        from telegrasp.commander.video.config import VideoReceiverConfig
        from telegrasp.commander.video.receiver import VideoReceiver
    except ImportError as exc:  # the video part is not installed
        log.warning("no video receiver (%s); using the test pattern", exc)
        return None
    from telegrasp.protocol.config import NetworkConfig
    from telegrasp.protocol.video_auth import Role

    try:
        key = NetworkConfig().load_key()  # a keyed executor's video needs its key (TELEGRASP_KEY)
    except ValueError as exc:
        log.warning("no live video (%s); using the test pattern", exc)
        return None
    cfg = VideoReceiverConfig(url=video)
    receiver = VideoReceiver(cfg, address=cfg.resolve(executor), key=key, role=Role.VIEWER)
    receiver.start()
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        if receiver.latest() is not None:
            return receiver
        time.sleep(0.05)
    receiver.close()
    return None


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add the GUI commands to ``app`` and ``bench``."""

    @app.command("check-flicker")
    def check_flicker_cmd(
        log_file: Path = typer.Argument(..., help="A frame log (*.framelog.csv)."),  # noqa: B008
        segment_s: float = typer.Option(1.0, help="Segment length for phase drift, s."),
        max_freq_error_hz: float = typer.Option(0.01, help="Pass limit on |frequency error|, Hz."),
        max_drift_deg: float = typer.Option(10.0, help="Pass limit on phase drift, degrees."),
        as_json: bool = typer.Option(False, "--json", help="Print the report as one JSON object."),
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
            report = check_flicker(framelog, segment_s, max_freq_error_hz, max_drift_deg)
        except (FrameLogError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None
        typer.echo(json.dumps(report.to_dict()) if as_json else format_report(report))
        if not report.ok:
            raise typer.Exit(1)

    @app.command("gui-record")
    def gui_record(
        seconds: float = typer.Option(30.0, min=0.1, help="Length of the recording, s."),
        refresh: float = typer.Option(64.0, min=30, max=360, help="Display refresh rate, Hz."),
        out: Path = typer.Option(Path("gui.mkv"), help="Video file to write (Matroska)."),  # noqa: B008
        width: int = typer.Option(1920, help="Canvas width, px."),
        height: int = typer.Option(1080, help="Canvas height, px."),
        codec: str = typer.Option("libx264rgb", help="Lossless codec: libx264rgb or ffv1."),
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
        from telegrasp.commander.gui.compositor import Compositor
        from telegrasp.commander.gui.config import GuiConfig, RecorderConfig, load_block_layout
        from telegrasp.commander.gui.flicker import check_flicker, format_report
        from telegrasp.commander.gui.framelog import FrameLogWriter, read_framelog
        from telegrasp.commander.gui.presenters import Presenter, SoftwareVsyncPresenter
        from telegrasp.commander.gui.recorder import RecorderPresenter
        from telegrasp.commander.gui.runner import DemoScript, GuiRunner, framelog_meta
        from telegrasp.commander.gui.sources import ReceiverSource, TestPattern
        from tqdm import tqdm

        cfg = GuiConfig(width=width, height=height, refresh_hz=refresh, blocks=load_block_layout())
        rc = RecorderConfig(codec=codec)  # type: ignore[arg-type]
        comp = Compositor(cfg)
        comp.prepare()
        receiver = _open_live_source(executor, video, wait_s) if live else None
        presenters: list[Presenter] = []
        if receiver is not None:
            typer.echo(f"recording over the live stream of {receiver.address}", err=True)
            t0 = time.perf_counter() + 0.1
            presenters.append(SoftwareVsyncPresenter(refresh))
            source: Any = ReceiverSource(receiver)
        else:
            typer.echo("no live stream: recording over the test pattern (simulated time)",
                       err=True)
            t0 = 0.0
        recorder = RecorderPresenter(cfg, out, rc)
        presenters.append(recorder)
        script = DemoScript(trial_s=trial_s, t_start=t0, table=comp.table)
        logw = FrameLogWriter(_framelog_path(out), framelog_meta(comp, "recorder"))
        runner = GuiRunner(comp, presenters, logw, t0=t0)
        if receiver is None:
            source = TestPattern(lambda: runner.next_flip)
        n = int(round(seconds * refresh))
        try:
            with tqdm(total=n, unit="frame", file=sys.stderr, desc="gui-record") as bar:
                runner.run(_with_status(script.scene, source), source, n, bar.update)
        finally:
            recorder.close()
            logw.close()
            if receiver is not None:
                receiver.close()
        report = check_flicker(read_framelog(_framelog_path(out)))
        typer.echo(f"wrote {out} ({recorder.frames} frames) and {_framelog_path(out)}")
        typer.echo(format_report(report))

    @app.command("gui-show")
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
        from telegrasp.commander.gui.compositor import Compositor
        from telegrasp.commander.gui.config import GuiConfig, load_block_layout
        from telegrasp.commander.gui.flicker import check_flicker, format_report
        from telegrasp.commander.gui.framelog import FrameLogWriter, read_framelog
        from telegrasp.commander.gui.presenters import PresenterUnavailable, create_presenter
        from telegrasp.commander.gui.runner import DemoScript, GuiRunner, framelog_meta
        from telegrasp.commander.gui.sources import ReceiverSource, TestPattern

        cfg = GuiConfig(width=width, height=height, refresh_hz=refresh, blocks=load_block_layout())
        try:
            window = create_presenter("window", cfg, fullscreen=fullscreen)
        except PresenterUnavailable as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None
        comp = Compositor(cfg)
        comp.prepare()
        receiver = _open_live_source(executor, video, 1.0) if live else None
        t0 = time.perf_counter() + 0.2
        logw = FrameLogWriter(log_file, framelog_meta(comp, "window")) if log_file else None
        runner = GuiRunner(comp, [window], logw, t0=t0)
        source: Any = ReceiverSource(receiver) if receiver is not None else \
            TestPattern(lambda: runner.next_flip)
        try:
            script = DemoScript(trial_s=trial_s, t_start=t0, table=comp.table)
            runner.run(_with_status(script.scene, source), source, int(round(seconds * refresh)))
        finally:
            window.close()
            if logw is not None:
                logw.close()
            if receiver is not None:
                receiver.close()
        typer.echo(f"presented {runner.presented} frames, dropped {window.dropped_frames}")
        if log_file is not None:
            typer.echo(format_report(check_flicker(read_framelog(log_file))))

    @app.command("gui-snapshots")
    def gui_snapshots(
        out: Path = typer.Option(Path("docs/img"), help="Folder for substep_<name>.png."),  # noqa: B008
        width: int = typer.Option(960, help="Image width, px."),
        height: int = typer.Option(540, help="Image height, px."),
    ) -> None:
        """Write one still image per substep (README figures, test golden images).

        Golden images: --out tests/golden --width 480 --height 270.
        """
        from telegrasp.commander.gui.snapshots import write_snapshots

        for path in write_snapshots(out, width, height):
            typer.echo(str(path))

    @app.command("fsm-diagram")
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

    @bench.command("gui")
    def bench_gui(
        json_path: Path | None = typer.Option(None, "--json", help="Also write the JSON here."),  # noqa: B008
        frames: int = typer.Option(640, min=64, help="Frames timed per canvas size."),
        seconds: float = typer.Option(10.0, min=1.0, help="Real-time deadline run length, s."),
        refresh: float = typer.Option(64.0, help="Display refresh rate, Hz."),
    ) -> None:
        """Compositing time per frame at 1920x1080 and 1280x720, and missed deadlines.

        The deadline run paces the GUI at --refresh on a software vsync for
        --seconds at each size while an HEVC decoder thread and the virtual
        subject run.
        """
        import os
        import platform

        from telegrasp.lab.guibench import composite_times, deadline_run
        from tqdm import tqdm

        result: dict[str, Any] = {"composite_ms": {}, "deadline": {}}
        sizes = [(1920, 1080), (1280, 720)]
        for w, h in sizes:
            typer.echo(f"compositing {frames} frames at {w}x{h} ...", err=True)
            result["composite_ms"][f"{w}x{h}"] = composite_times(w, h, frames, refresh)
        for w, h in sizes:
            n = int(round(seconds * refresh))
            with tqdm(total=n, unit="frame", file=sys.stderr, desc=f"deadlines {w}x{h}") as bar:
                result["deadline"][f"{w}x{h}"] = deadline_run(w, h, seconds, refresh,
                                                              progress=bar.update)
        result["missed_deadline_share"] = result["deadline"]["1920x1080"]["missed_deadline_share"]
        result["refresh_hz"] = refresh
        result["frame_budget_ms"] = round(1000.0 / refresh, 3)
        result["cpus"] = os.cpu_count()
        result["machine"] = platform.machine()
        result["load"] = (result["deadline"]["1920x1080"]["video_load"]
                          + " + telegrasp.commander.virtual subject (probe, 250 Hz EEG)")
        emit_json(result, json_path)
