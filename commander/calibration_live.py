"""Running a calibration session for ``telegrasp calibrate``: on the virtual subject
(simulated time) or on a live source (LSL, BrainFlow) in real time, with the
cues and the operator's reports in the terminal.

The session itself is :func:`telegrasp.commander.calibration.run_session`;
this module chooses and opens the source and talks to the operator.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
from telegrasp.commander import calibration as cal
from telegrasp.commander.blocks import to_block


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


def run_calibration(cfg: cal.CalibrationConfig, source: str, out: Path, plot_path: Path | None,
                    xdf_path: Path | None, *, preset: str, subject: int, seed: int, freqs: str,
                    lsl_name: str | None, board_id: int) -> list[str]:
    """Run the session, record it to ``xdf_path``, save the per-user file and its report.

    Parameters
    ----------
    source : str
        ``virtual`` (``preset``, ``subject`` and ``seed`` choose the subject; in
        simulated time), ``lsl`` (``lsl_name``) or ``brainflow`` (``board_id``);
        a live source's blocks flicker at ``freqs`` (comma-separated, Hz).
    out, plot_path : Path
        The per-user file and its PNG report (None: beside ``out``).
    xdf_path : Path, optional
        Where to record the session (None: not recorded).

    Returns
    -------
    list of str
        The lines to print: the session's report and what was written.

    Raises
    ------
    CalibrationFailed
        When the session could not be run to its end.
    """
    from tqdm import tqdm

    n = cfg.n_trials + cfg.rest_trials
    bar = tqdm(total=n, desc="calibration", file=sys.stderr)

    def prog(done: int, total: int) -> None:
        bar.update(done - bar.n)

    lines = []
    recording = cal.CalibrationRecording(xdf_path) if xdf_path is not None else None
    try:
        if source == "virtual":
            from telegrasp.commander.virtual.config import PopulationConfig

            t_start = time.perf_counter()
            res, _ = cal.run_virtual_session(preset, PopulationConfig(), seed, subject, cfg,
                                             progress=prog, recording=recording)
            lines.append(f"simulated {n} trials in {time.perf_counter() - t_start:.1f} s")
        else:
            res, _ = run_live(cfg, source, freqs, lsl_name, board_id, prog, recording)
    except (cal.CalibrationError, RuntimeError, EOFError) as exc:  # SourceError: Runtime
        kept = f"; the recording {xdf_path} keeps the session" if recording else ""
        raise CalibrationFailed(f"{exc}{kept}") from None
    finally:
        bar.close()
        if recording is not None:
            recording.close()
    cal.save(res, out)
    png = cal.plot(res, plot_path or out.with_suffix(".png"))
    return [*lines, res.report(),
            f"saved {out} and {png}" + (f"; recorded the session to {xdf_path}"
                                        if xdf_path is not None else "")]


def run_live(cfg: cal.CalibrationConfig, source: str, freqs: str, lsl_name: str | None,
             board_id: int, progress: Callable[[int, int], None],
             recording: Any) -> tuple[cal.CalibrationResult, np.ndarray]:
    """The session on a real source, in real time, with prompts in the terminal.

    Parameters
    ----------
    source : str
        ``lsl`` or ``brainflow``.
    freqs : str
        The block frequencies the GUI flickers at, comma-separated, Hz.
    """
    from telegrasp.commander.eeg.config import EEGConfig
    from telegrasp.commander.eeg.registry import open_source
    from tqdm import tqdm

    fr = np.array([float(f) for f in freqs.split(",")])
    cfg_src = EEGConfig(source=source, lsl={"name": lsl_name},
                        brainflow={"board_id": board_id})
    src = open_source(cfg_src)

    def cue(target: int, t: float) -> None:
        if target == cal.FREE:
            what = "any block you choose (remember which)"
        else:
            what = f"block {to_block(target)} ({fr[target]:g} Hz)" if target >= 0 else "no block"
        tqdm.write(f"look at {what}", file=sys.stderr)

    def onset(target: int, t: float) -> None:
        tqdm.write(f"gaze onset at {t:.3f} s on the EEG clock", file=sys.stderr)

    def report(trial: int, t: float) -> int | None:
        return ask_block(len(fr), trial)

    with src:
        res = cal.run_session(src, fr, cfg, on_cue=cue, on_onset=onset, on_report=report,
                              progress=progress, recording=recording)
    return res, fr
