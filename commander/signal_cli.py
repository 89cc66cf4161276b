"""CLI of the signal path: calibrate, simulate-eeg, simulate-dataset, bench decode."""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path
from typing import Annotated, Any, Callable

import numpy as np
import typer
from telegrasp.shared.report import emit_json

log = logging.getLogger(__name__)


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add this part's subcommands to the ``telegrasp`` app."""

    @bench.command("decode")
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
    ) -> None:
        """Accuracy, ITR and time per decision of every decoder, per subject and mean."""
        from telegrasp.commander.decoding.bench import (
            evaluate,
            load_subjects,
            mean_over_subjects,
            spread_over_subjects,
        )
        from telegrasp.commander.virtual.config import PAPER, PopulationConfig
        from telegrasp.commander.virtual.dataset import simulate_subject
        from tqdm import tqdm

        names = [d.strip() for d in decoders.split(",") if d.strip()]
        wins = [float(w) for w in windows.split(",")]
        if simulated > 0:
            subjects = [(f"sim-paper-{i:02d}", simulate_subject(PAPER, PopulationConfig(), seed, i))
                        for i in tqdm(range(simulated), desc="simulating", file=sys.stderr)]
            source = f"simulated paper preset, {simulated} subjects, seed {seed}"
        elif dataset is not None:
            subjects = load_subjects(dataset)
            source = str(dataset)
        else:
            raise typer.BadParameter("give --dataset PATH or --simulated N")
        per = {}
        for name, data in tqdm(subjects, desc="subjects", file=sys.stderr):
            per[name] = evaluate(data, names, wins, start, gaze_shift,
                                 target_accuracy=target_accuracy,
                                 dynamic=[d.strip() for d in dynamic.split(",") if d.strip()])
            line = "  ".join(f"{d}@{w}s={per[name]['decoders'][d][f'{w:.1f}']['accuracy']:.2f}"
                             for d in names[:3] for w in wins[-1:])
            tqdm.write(f"{name}: {line}", file=sys.stderr)
        mean = mean_over_subjects(per)
        result = {
            "dataset": source,
            "windows_s": wins,
            "start_s": start if start is not None else "file window_start, else 1.0",
            "itr_gaze_shift_s": gaze_shift,
            "cv": "leave-one-block-out over the file's session index (calibrated decoders)",
            "decoders": mean["decoders"],
            "dynamic": mean["dynamic"],
            "no_control": mean["no_control"],
            "spread": spread_over_subjects(per),
            "per_subject": {k: v["decoders"] for k, v in per.items()},
            "per_subject_dynamic": {k: v["dynamic"] for k, v in per.items()},
        }
        for d in names:
            row = "  ".join(f"{w}: {100 * mean['decoders'][d][w]['accuracy']:5.1f}%"
                            for w in mean["decoders"][d])
            print(f"{d:13s} {row}")
        for d, v in mean["dynamic"].items():
            if "accuracy" in v:
                print(f"{d:13s} dynamic stopping: {100 * v['accuracy']:5.1f}% in "
                      f"{v['mean_window_s']:.2f} s on average, {v['itr_bpm']:.1f} bits/min")
        emit_json(result, json_out)

    @app.command("simulate-dataset")
    def simulate_dataset(
        out: Annotated[Path, typer.Option("--out", help="Folder for subjectNN.npz files.")],
        preset: str = typer.Option("paper", "--preset", help="paper or exo."),
        subjects: int = typer.Option(6, "--subjects", min=1, help="Number of subjects."),
        seed: int = typer.Option(0, "--seed", help="Population seed."),
    ) -> None:
        """Write virtual-subject trials in the SSVEP-Exo npz layout (one file per subject)."""
        from telegrasp.commander.virtual.config import PRESETS, PopulationConfig
        from telegrasp.commander.virtual.dataset import simulate_subject
        from tqdm import tqdm

        if preset not in PRESETS:
            raise typer.BadParameter(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
        out.mkdir(parents=True, exist_ok=True)
        for i in tqdm(range(subjects), desc="subjects", file=sys.stderr):
            d = simulate_subject(PRESETS[preset], PopulationConfig(), seed, i)
            np.savez_compressed(out / f"subject{i + 1:02d}.npz", **d)  # type: ignore[arg-type]
        print(f"wrote {subjects} files to {out}")

    @app.command("simulate-eeg")
    def simulate_eeg(
        preset: str = typer.Option("paper", "--preset", help="paper or exo."),
        subject: int = typer.Option(0, "--subject", help="Subject index in the population."),
        seed: int = typer.Option(0, "--seed", help="Population seed."),
        name: str = typer.Option("telegrasp-virtual", "--name", help="LSL stream name."),
        target: int | None = typer.Option(
            None, "--target", help="Block the subject looks at (1-based; none = no block)."),
        duration: float = typer.Option(0.0, "--duration", help="Stop after this many s (0 = "
                                       "run until interrupted)."),
    ) -> None:
        """Publish a virtual subject's EEG as a real LSL outlet (stimulus generated here)."""
        from telegrasp.commander.eeg.lsl import LSLOutlet, local_clock
        from telegrasp.commander.eeg.virtual import VirtualSource
        from telegrasp.commander.virtual.config import PRESETS, PopulationConfig
        from telegrasp.commander.virtual.stimulus import StimulusGenerator
        from telegrasp.commander.virtual.subject import make_subject

        if preset not in PRESETS:
            raise typer.BadParameter(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
        p = PRESETS[preset]
        t0 = local_clock()
        vs = make_subject(p, PopulationConfig(), seed, subject, t0=t0)
        stim = StimulusGenerator(p.freqs, p.refresh_hz, phase_locked=p.phase_locked, seed=seed)
        if target is not None:
            if not 1 <= target <= len(p.freqs):
                raise typer.BadParameter(f"--target must be 1..{len(p.freqs)}")
            vs.look_at(target - 1, t0)
        src = VirtualSource(vs, stim, chunk_s=0.02, realtime=True, clock=local_clock, name=name)
        outlet = LSLOutlet(src.info, source_id=f"{name}-{seed}-{subject}")
        print(f"publishing LSL stream {name!r}: {len(p.ch_names)} channels at {p.rate} Hz "
              f"({', '.join(p.ch_names)}); Ctrl-C to stop")
        try:
            while duration <= 0 or local_clock() - t0 < duration:
                chunk = src.read(timeout=0.1)
                if chunk is not None:
                    outlet.push(chunk)
        except KeyboardInterrupt:
            pass
        finally:
            outlet.close()

    @app.command("calibrate")
    def calibrate(
        out: Annotated[Path, typer.Option("--out", help="Per-user file to write.")] = Path(
            "calibration.npz"),
        source: str = typer.Option(
            "virtual", "--source", help="virtual (simulated time), lsl or brainflow (real "
            "time; the flicker must be shown by the GUI)."),
        board_id: int = typer.Option(-1, "--board-id", help="BrainFlow board id."),
        preset: str = typer.Option("paper", "--preset", help="Virtual subject preset."),
        subject: int = typer.Option(0, "--subject", help="Virtual subject index."),
        seed: int = typer.Option(0, "--seed", help="Population and target-order seed."),
        trials: int = typer.Option(60, "--trials", help="Trials (multiple of the blocks)."),
        rest_trials: int = typer.Option(
            0, "--rest-trials", help="Extra trials looking at no block (for no control)."),
        selection: str = typer.Option(
            "cued", "--selection", help="cued: the cue shows the target; free: choose any "
            "block, then report which (the report is the label)."),
        lsl_name: str | None = typer.Option(None, "--lsl-name", help="LSL stream name."),
        freqs: str = typer.Option("5,6,7,8,9,11", "--freqs",
                                  help="Block frequencies (Hz) for a real source."),
        plot_path: Annotated[Path | None, typer.Option(
            "--plot", help="PNG report (default: beside --out).")] = None,
        xdf: Annotated[Path | None, typer.Option(
            "--xdf", help="XDF recording of the session's EEG and markers (default: beside "
            "--out, numbered if one is there already).")] = None,
        no_xdf: bool = typer.Option(False, "--no-xdf", help="Do not record the session."),
    ) -> None:
        """The paper's calibration session: 1 s rest, 2 s cue, 4 s gaze, 1 s feedback.

        Writes the per-user file (--out), its PNG report and an XDF recording of
        the raw EEG and the markers (cue, onset, gaze end, report, feedback),
        written as the session runs. With --selection free no target is cued:
        choose any block during the cue, look at it, and type its number when
        asked (0: I did not keep to one block; the trial is left out).
        """
        from telegrasp.commander import calibration as cal
        from tqdm import tqdm

        if source not in ("virtual", "lsl", "brainflow"):
            raise typer.BadParameter("--source must be virtual, lsl or brainflow")
        if selection not in ("cued", "free"):
            raise typer.BadParameter(f"--selection must be cued or free, got {selection!r}")
        try:
            cfg = cal.CalibrationConfig(n_trials=trials, seed=seed, rest_trials=rest_trials,
                                        selection=selection)
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from None
        xdf_path = None if no_xdf else _recording_path(xdf, out)
        bar = tqdm(total=trials + rest_trials, desc="calibration", file=sys.stderr)

        def prog(done: int, total: int) -> None:
            bar.update(done - bar.n)

        recording = cal.CalibrationRecording(xdf_path) if xdf_path is not None else None
        try:
            if source == "virtual":
                from telegrasp.commander.virtual.config import PopulationConfig

                t_start = time.perf_counter()
                res, fr = cal.run_virtual_session(preset, PopulationConfig(), seed, subject, cfg,
                                                  progress=prog, recording=recording)
                bar.close()
                took = time.perf_counter() - t_start
                print(f"simulated {trials + rest_trials} trials in {took:.1f} s")
            else:
                res, fr = _calibrate_real(cal, cfg, source, freqs, lsl_name, board_id, prog,
                                          recording)
                bar.close()
        except (cal.CalibrationError, RuntimeError, EOFError) as exc:  # SourceError: Runtime
            bar.close()
            kept = f"; the recording {xdf_path} keeps the session" if recording else ""
            typer.echo(f"error: {exc}{kept}", err=True)
            raise typer.Exit(1) from None
        finally:
            if recording is not None:
                recording.close()
        cal.save(res, out)
        png = cal.plot(res, plot_path or out.with_suffix(".png"))
        print(res.report())
        print(f"saved {out} and {png}" + (f"; recorded the session to {xdf_path}"
                                          if xdf_path is not None else ""))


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


def _ask_block(n_blocks: int, trial: int) -> int | None:
    """Ask the operator which block they chose (terminal); None for none."""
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


def _calibrate_real(cal: Any, cfg: Any, source: str, freqs: str, lsl_name: str | None,
                    board_id: int, prog: Callable[[int, int], None],
                    recording: Any) -> tuple[Any, np.ndarray]:
    """The session on a real source, in real time, with prompts in the terminal."""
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
            what = f"block {target + 1} ({fr[target]:g} Hz)" if target >= 0 else "no block"
        tqdm.write(f"look at {what}", file=sys.stderr)

    def onset(target: int, t: float) -> None:
        tqdm.write(f"gaze onset at {t:.3f} s on the EEG clock", file=sys.stderr)

    def report(trial: int, t: float) -> int | None:
        return _ask_block(len(fr), trial)

    with src:
        res = cal.run_session(src, fr, cfg, on_cue=cue, on_onset=onset, on_report=report,
                              progress=prog, recording=recording)
    return res, fr
