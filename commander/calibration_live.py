"""Running a calibration session for ``telegrasp calibrate``.

Two ways:

* **simulated time** (``--source virtual`` without ``--display``): the virtual
  subject and a stimulus generator, no GUI, as fast as the CPU allows
  (:func:`telegrasp.commander.calibration.run_virtual_session`);
* **on screen, in real time** (``--source lsl|brainflow``, or ``virtual`` with
  ``--display``): the six blocks through the commander's GUI
  (:class:`~telegrasp.commander.calibration_screen.CalibrationScreen`), over the
  executor's video when asked, in a window for a person or on the headless
  software vsync.  The cue, onset, gaze-end and feedback markers carry the
  flip times of the frames that showed them, and are published on the LSL
  marker stream (:mod:`telegrasp.commander.markers`) as they happen, with the
  screen layout in its description.  The virtual subject watches the
  presented frames (the probe presenter) as in the commander's virtual path.

The session itself is :func:`telegrasp.commander.calibration.run_session`;
this module opens the source, the display and the outlet, wires the hooks,
and writes the files and the summary.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from telegrasp.commander import calibration as cal

log = logging.getLogger(__name__)


def ask_block(n_blocks: int, trial: int) -> int | None:
    """Ask the operator which block they chose (terminal); None for none.

    Raises
    ------
    EOFError
        When standard input ends before an answer.
    """
    while True:
        sys.stderr.write(f"trial {trial + 1}: which block did you look at? "
                         f"(1-{n_blocks}, 0 = none) ")
        sys.stderr.flush()
        line = sys.stdin.readline()
        if not line:
            raise EOFError("no report on standard input: the session was stopped")
        text = line.strip()
        if text.isdigit() and 0 <= int(text) <= n_blocks:
            return None if int(text) == 0 else int(text) - 1
        sys.stderr.write(f"  {text!r} is not a block number 0-{n_blocks}\n")


class CalibrationFailed(RuntimeError):
    """The session stopped before its end; the message says why (and where the
    recording keeps what there was)."""


@dataclass(frozen=True)
class ScreenOptions:
    """How a real-time session is shown.

    Attributes
    ----------
    commander : CommanderConfig
        Its ``gui`` (canvas, refresh rate, blocks: their frequencies are the
        session's), ``executor``, ``video`` and ``network``.
    display : str
        ``window`` (a person's) or ``headless`` (the software vsync).
    video : bool
        Show the executor's video under the blocks (else a neutral background).
    key : bytes or None
        The pre-shared key the video stream's hello needs.
    fullscreen, screen : window only: cover the screen; which display (0-based).
    markers : bool
        Publish the LSL marker stream.
    marker_wait_s : float
        Wait up to this long for a consumer of the marker stream (a recorder, a
        rehearsal rig that follows the cues) before the session starts, s.
    """

    commander: Any
    display: str = "headless"
    video: bool = False
    key: bytes | None = None
    fullscreen: bool = False
    screen: int | None = None
    markers: bool = True
    marker_wait_s: float = 0.0


#: After the last marker, how long the outlet stays open for its consumers to get it, s.
MARKER_LINGER_S = 0.3


def _close_outlet(outlet: Any) -> None:
    """Close the marker outlet once its consumers had time to receive the last markers."""
    if outlet.have_consumers():
        time.sleep(MARKER_LINGER_S)
    outlet.close()


def _await_consumer(outlet: Any, wait_s: float, clock: Callable[[], float]) -> None:
    """Wait up to ``wait_s`` for a consumer of the marker stream (logged either way)."""
    deadline = clock() + wait_s
    while not outlet.have_consumers() and clock() < deadline:
        time.sleep(0.02)
    if outlet.have_consumers():
        log.info("the marker stream has a consumer")
    else:
        log.warning("no consumer of the marker stream after %.1f s: starting anyway", wait_s)


def screen_options(display: str, config: Path | None = None, *, width: int | None = None,
                   height: int | None = None, executor: str | None = None,
                   key_file: Path | None = None, fullscreen: bool = False,
                   screen: int | None = None, markers: bool = True,
                   marker_wait_s: float = 0.0) -> ScreenOptions:
    """:class:`ScreenOptions` from ``calibrate``'s flags.

    ``display`` is ``window``, ``headless`` or ``auto`` (a window where one can
    open: :func:`~telegrasp.commander.gui.presenters.choose_display`); the
    commander configuration is read from ``config`` (default
    ``configs/commander.toml``) with the flags over it.

    Raises
    ------
    ValueError
        A display that cannot open, a bad configuration value, a missing key.
    """
    from telegrasp.commander.config import CommanderConfig
    from telegrasp.commander.gui.presenters import choose_display
    from telegrasp.shared.config import load_config

    kind, why = choose_display(display)
    log.info("display: %s (%s)", kind, why)
    if kind == "headless" and (fullscreen or screen is not None):
        raise ValueError("--fullscreen and --screen need the window display")
    gui = {k: v for k, v in (("width", width), ("height", height)) if v is not None}
    overrides: dict[str, Any] = {"gui": gui} if gui else {}
    if executor is not None:
        overrides["executor"] = executor
    if key_file is not None:
        overrides["network"] = {"key_file": str(key_file)}
    cfg = load_config(CommanderConfig, "commander", path=config, overrides=overrides)
    key = cfg.network.load_key() if executor is not None else None
    return ScreenOptions(cfg, kind, video=executor is not None, key=key,
                         fullscreen=fullscreen, screen=screen, markers=markers,
                         marker_wait_s=marker_wait_s)


@dataclass
class CalibrationRun:
    """What :func:`run_calibration` did: the lines to print and the JSON summary."""

    lines: list[str]
    summary: dict[str, Any] = field(default_factory=dict)


def run_calibration(cfg: cal.CalibrationConfig, source: str, out: Path, plot_path: Path | None,
                    xdf_path: Path | None, *, preset: str, subject: int, seed: int,
                    lsl_name: str | None = None, board_id: int | None = None,
                    screen: ScreenOptions | None = None, population: Any = None,
                    cross_validation: bool = False) -> CalibrationRun:
    """Run the session, record it to ``xdf_path``, save the per-user file and its report.

    Parameters
    ----------
    source : str
        ``virtual`` (``preset``, ``subject``, ``seed`` and ``population`` choose the
        subject), ``lsl`` (``lsl_name``) or ``brainflow`` (``board_id``).
    out, plot_path : Path
        The per-user file and its PNG report (None: beside ``out``).
    xdf_path : Path, optional
        Where to record the session (None: not recorded).
    screen : ScreenOptions, optional
        Show the session (real time); required for ``lsl`` and ``brainflow``.
        Without it the virtual subject runs in simulated time.
    cross_validation : bool
        Add the cross-validated accuracy of every calibrated decoder to the summary.

    Raises
    ------
    CalibrationFailed
        When the session could not be run to its end.
    ValueError
        For a live source without ``screen``.
    """
    from telegrasp.commander.virtual.config import PopulationConfig
    from telegrasp.shared.progress import progress

    if source != "virtual" and screen is None:
        raise ValueError(f"a {source} session must be shown on a display (ScreenOptions)")
    population = population or PopulationConfig()
    n = cfg.n_trials + cfg.rest_trials
    bar = progress(total=n, desc="calibration")

    def prog(done: int, total: int) -> None:
        bar.update(done - bar.n)

    lines: list[str] = []
    shown: dict[str, Any] = {}
    recording = cal.CalibrationRecording(xdf_path) if xdf_path is not None else None
    try:
        if screen is None:
            t_start = time.perf_counter()
            res, _ = cal.run_virtual_session(preset, population, seed, subject, cfg,
                                             progress=prog, recording=recording)
            lines.append(f"simulated {n} trials in {time.perf_counter() - t_start:.1f} s")
        else:
            src, vs, offset = open_source(source, screen, preset=preset, subject=subject,
                                          seed=seed, population=population,
                                          lsl_name=lsl_name, board_id=board_id)
            try:
                res, shown = run_on_screen(cfg, src, screen, subject=vs, seed=seed,
                                           index=subject, eeg_offset_s=offset,
                                           progress=prog, recording=recording)
            finally:
                src.close()
            lines.append(shown.pop("line"))
    except (cal.CalibrationError, RuntimeError, EOFError, OSError) as exc:
        # SourceError, DisplayClosed and PresenterUnavailable are RuntimeErrors
        kept = f"; the recording {xdf_path} keeps the session" if recording else ""
        raise CalibrationFailed(f"{exc}{kept}") from None
    finally:
        bar.close()
        if recording is not None:
            recording.close()
    cal.save(res, out)
    png = cal.plot(res, plot_path or out.with_suffix(".png"))
    lines += [res.report(), f"saved {out} and {png}" + (
        f"; recorded the session to {xdf_path}" if xdf_path is not None else "")]
    summary = _summary(res, cfg, source, out, png, xdf_path, shown)
    if cross_validation:
        from telegrasp.commander.calibration_cv import cross_validate

        cv = cross_validate(res.X.astype(np.float64), res.y, res.freqs, res.rate,
                            cfg.windows_s, X_rest=res.X_rest.astype(np.float64))
        summary["cross_validation"] = {"scheme": cv["scheme"], "folds": cv["folds"]}
        summary["decoders"] = cv["decoders"]
        if cv["skipped"]:
            summary["skipped"] = cv["skipped"]
    return CalibrationRun(lines, summary)


def _summary(res: cal.CalibrationResult, cfg: cal.CalibrationConfig, source: str, out: Path,
             png: Path, xdf_path: Path | None, shown: dict[str, Any]) -> dict[str, Any]:
    """The JSON summary's session part: trials, files, display."""
    return {
        "source": source,
        "selection": res.selection,
        "trials": {"count": cfg.n_trials + cfg.rest_trials, "labelled": int(len(res.y)),
                   "rest": int(len(res.X_rest)), "discarded": int(res.discarded)},
        "files": {"calibration": str(out), "xdf": None if xdf_path is None else str(xdf_path),
                  "png": str(png)},
        "display": shown or None,
    }


def open_source(source: str, screen: ScreenOptions, *, preset: str, subject: int, seed: int,
                population: Any, lsl_name: str | None = None, board_id: int | None = None,
                clock: Callable[[], float] = time.perf_counter) -> tuple[Any, Any, float]:
    """The session's EEG source, opened.

    ``virtual``: the virtual subject in real time on ``clock``, watching the
    presented frames; ``lsl`` and ``brainflow``: the commander's ``[commander.eeg]``
    settings with ``lsl_name`` / ``board_id`` over them.

    Returns
    -------
    (source, virtual subject or None, EEG clock minus flip clock in s)

    Raises
    ------
    SourceError
        A stream not found, a board that does not answer.
    """
    if source == "virtual":
        from telegrasp.commander.eeg.virtual import VirtualSource
        from telegrasp.commander.virtual.config import PRESETS
        from telegrasp.commander.virtual.subject import make_subject

        if preset not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
        vs = make_subject(PRESETS[preset], population, seed, subject, t0=clock())
        src: Any = VirtualSource(vs, None, chunk_s=0.04, realtime=True, clock=clock)
        return src, vs, 0.0
    from telegrasp.commander.eeg.registry import open_source as open_eeg

    base = screen.commander.eeg
    settings = base.model_dump()
    settings["source"] = source
    if lsl_name is not None:
        settings["lsl"]["name"] = lsl_name
    if board_id is not None:
        settings["brainflow"]["board_id"] = board_id
    src = open_eeg(type(base).model_validate(settings))
    src.open()
    # BrainFlow stamps samples with the wall clock; LSL maps its stamps to local_clock,
    # which is the flip clock (time.perf_counter: CLOCK_MONOTONIC)
    offset = time.time() - time.perf_counter() if source == "brainflow" else 0.0
    return src, None, offset


def _display(screen: ScreenOptions, clock: Callable[[], float]) -> Any:
    """The pacing presenter: a pixel-for-pixel window (so the marker stream's layout is
    the window's), or the software vsync."""
    from telegrasp.commander.gui.presenters import SoftwareVsyncPresenter, create_presenter

    gui = screen.commander.gui
    if screen.display == "window":
        return create_presenter("window", gui, fullscreen=screen.fullscreen, clock=clock,
                                screen=screen.screen, open_now=False, scaled=False)
    if screen.display != "headless":
        raise ValueError(f"display must be window or headless, got {screen.display!r}")
    if screen.fullscreen or screen.screen is not None:
        raise ValueError("--fullscreen and --screen need the window display")
    return SoftwareVsyncPresenter(gui.refresh_hz, clock=clock)


def run_on_screen(cfg: cal.CalibrationConfig, source: Any, screen: ScreenOptions, *,
                  subject: Any = None, seed: int = 0, index: int = 0, eeg_offset_s: float = 0.0,
                  progress: Callable[[int, int], None] | None = None,
                  recording: cal.CalibrationRecording | None = None,
                  extra: Sequence[Any] = (),
                  clock: Callable[[], float] = time.perf_counter
                  ) -> tuple[cal.CalibrationResult, dict[str, Any]]:
    """The session in real time on an open ``source``, with the GUI.

    Parameters
    ----------
    subject : VirtualSubject, optional
        The virtual subject behind ``source``: it watches the presented frames and
        follows the cues (``seed``, ``index``: its own order of free choices).
    eeg_offset_s : float
        The source's clock minus the flip clock, s.
    extra : presenters after the display and the probe (a recorder)

    The free-selection report comes from the virtual subject, the window's keys,
    or (headless) the terminal.

    Returns
    -------
    the result, and what was shown (display, frames, markers published)
    """
    from telegrasp.commander.calibration_screen import CalibrationScreen
    from telegrasp.commander.markers import STREAM_NAME, open_marker_outlet, screen_layout

    gui = screen.commander.gui
    freqs = np.array([b.freq_hz for b in gui.blocks.block])
    closers: list[Callable[[], Any]] = []
    outlet = None
    try:
        display = _display(screen, clock)
        closers.append(display.close)
        others = list(extra)
        if subject is not None:
            from telegrasp.commander.gui.probe import ProbePresenter

            others.insert(0, ProbePresenter(gui, subject))
        video, status = None, None
        if screen.video:
            from telegrasp.commander.gui.sources import ReceiverSource
            from telegrasp.commander.video.receiver import VideoReceiver

            c = screen.commander
            receiver = VideoReceiver(c.video, c.video.resolve(c.executor), key=screen.key)
            receiver.start()
            closers.append(receiver.close)
            video = ReceiverSource(receiver)
            status = video.status
        outlet = open_marker_outlet(screen_layout(gui), "calibrate", enabled=screen.markers)
        if outlet is not None:
            closers.append(lambda: _close_outlet(outlet))
            if screen.marker_wait_s > 0:
                _await_consumer(outlet, screen.marker_wait_s, clock)
        publish = None if outlet is None else \
            (lambda text, t: outlet.push(text, t - eeg_offset_s))
        shown = CalibrationScreen(gui, display, cfg.n_trials + cfg.rest_trials, others=others,
                                  video=video, status=status, eeg_offset_s=eeg_offset_s,
                                  clock=clock)
        shown.start()
        closers.append(shown.close)
        res = cal.run_session(source, freqs, cfg, screen.commander.eeg.filters,
                              screen.commander.eeg.quality, progress=progress,
                              recording=recording, watch=shown.check, on_marker=publish,
                              **_hooks(shown, subject, cfg, seed, index))
        try:
            shown.finish()
        except RuntimeError as exc:  # closed right at the end: the session is complete
            log.info("the last screen was not shown: %s", exc)
    finally:
        for close in reversed(closers):
            try:
                close()
            except Exception:  # close everything even if one part fails
                log.exception("closing %s failed", close)
    published = outlet.pushed if outlet is not None else 0
    info: dict[str, Any] = {
        "kind": screen.display, "canvas": [gui.width, gui.height], "refresh_hz": gui.refresh_hz,
        "video": screen.video, "frames": shown.frames, "dropped_frames": shown.dropped_frames,
        "late_onsets": shown.late_onsets, "markers_published": published}
    info["line"] = (f"shown on the {screen.display} display ({gui.width}x{gui.height} at "
                    f"{gui.refresh_hz:g} Hz): {shown.frames} frames, {shown.dropped_frames} "
                    "dropped; " + (f"{published} markers published on the LSL stream "
                                   f"{STREAM_NAME}" if outlet is not None else
                                   "no LSL marker stream"))
    return res, info


def _hooks(shown: Any, subject: Any, cfg: cal.CalibrationConfig, seed: int,
           index: int) -> dict[str, Any]:
    """run_session's hooks: the screen's, and the virtual subject's eyes and reports."""
    gaze = None if subject is None else cal.VirtualGaze(
        subject, len(shown.gui.blocks.block), cfg.n_trials, seed, index)

    def cue(target: int, t: float) -> float:
        t_shown = shown.cue(target, t)
        if gaze is not None:
            gaze.cue(target, t_shown)
        return t_shown

    def gaze_end(target: int, t: float) -> float:
        t_shown = shown.gaze_end(target, t)
        if gaze is not None:
            gaze.gaze_end(target, t_shown)
        return t_shown

    def report(trial: int, t: float) -> int | None:
        if gaze is not None:
            return gaze.report(trial, t)
        if shown.has_keyboard:
            return shown.ask(trial, t)
        shown.show_report()
        return ask_block(len(shown.gui.blocks.block), trial)

    return {"on_rest": shown.rest, "on_cue": cue, "on_onset": shown.onset,
            "on_gaze_end": gaze_end, "on_feedback": shown.feedback, "on_report": report}
