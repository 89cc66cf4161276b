"""The calibration session of Kim et al. 2023 §3.1, and the per-user file it writes.

Each trial: 1 s rest, 2 s cue (the target is shown), 4 s gaze (the flicker
phase restarts at the gaze onset, logged as a marker on the EEG clock), 1 s
feedback (the block standard CCA chose).  Targets are balanced and shuffled
(60 trials = 10 per block for six blocks).  From the gaze windows the session
computes the per-block detection counts n_k of standard CCA, the Eq. 5
weights, the counts after weighting, and accuracy by window length; it saves
all of it with the gaze windows themselves (the training data of the
calibrated decoders).

The session loop is driven by the source's own clock: the time is the newest
sample's timestamp, so the same code runs in simulated time against the
virtual subject (as fast as the CPU allows) and in real time against any
source.  ``on_cue`` / ``on_onset`` hooks let a display (or the virtual
subject's gaze) follow the protocol.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from commander.decoding.bench import itr_bpm
from commander.decoding.cca import CCADecoder, WeightedCCADecoder, correlation_weights
from commander.decoding.registry import make_decoder
from commander.eeg.base import EEGSource, SourceError
from commander.signal.config import FilterConfig, QualityConfig
from commander.signal.online import BadWindow, SignalBuffer


class CalibrationConfig(BaseModel):
    """The calibration protocol."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    n_trials: int = Field(60, ge=2, description="Trials (a multiple of the number of blocks).")
    rest_s: float = Field(1.0, ge=0, description="Rest before the cue, seconds.")
    cue_s: float = Field(2.0, ge=0, description="Cue (target shown), seconds.")
    gaze_s: float = Field(4.0, gt=0, description="Gaze on the flickering target, seconds.")
    feedback_s: float = Field(1.0, ge=0, description="Feedback (chosen block shown), seconds.")
    windows_s: tuple[float, ...] = Field((0.5, 1.0, 2.0, 4.0),
                                         description="Window lengths for the report, seconds.")
    seed: int = Field(0, ge=0, description="Seed of the target order.")
    n_harmonics: int = Field(5, ge=1, description="N_h of standard CCA (count).")
    rest_trials: int = Field(
        0, ge=0, description="Extra trials in which the cue asks to look at no block (count); "
        "they teach the decoder the \"no control\" outcome."
    )
    latency_s: float = Field(
        0.14, ge=0, le=0.5, description="Windows start this long after the gaze onset (visual "
        "latency), seconds; the live decoder must use the same."
    )


def schedule(n_trials: int, n_blocks: int, seed: int, rest_trials: int = 0) -> np.ndarray:
    """Balanced, shuffled targets, with ``rest_trials`` "no block" trials (-1) mixed in.

    Raises when ``n_trials`` is not a multiple of ``n_blocks``.
    """
    if n_trials % n_blocks:
        raise ValueError(f"n_trials={n_trials} is not a multiple of the {n_blocks} blocks, so "
                         "the targets cannot be balanced")
    order = np.concatenate([np.repeat(np.arange(n_blocks), n_trials // n_blocks),
                            np.full(rest_trials, -1)])
    np.random.default_rng(seed).shuffle(order)
    return order


@dataclass
class CalibrationResult:
    """What a calibration session produced (and what the per-user file holds).

    Attributes
    ----------
    X : (n_trials, C, N) filtered gaze windows from onset + latency, float32
    y : (n_trials,) targets
    freqs : (K,) Hz
    ch_names : channel labels
    rate : Hz of ``X``
    weights : (K,) Eq. 5 weights
    counts_before, counts_after : (K,) detections by CCA without / with the weights
    accuracy : {decoder: {window "1.0": accuracy}}
    onsets : (n_trials,) gaze onset times on the EEG clock
    """

    X: np.ndarray
    y: np.ndarray
    freqs: np.ndarray
    ch_names: tuple[str, ...]
    rate: float
    weights: np.ndarray
    counts_before: np.ndarray
    counts_after: np.ndarray
    accuracy: dict[str, dict[str, float]] = field(default_factory=dict)
    onsets: np.ndarray = field(default_factory=lambda: np.zeros(0))
    latency_s: float = 0.14
    X_rest: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0), np.float32))

    def report(self) -> str:
        """Short human-readable report."""
        lines = ["block  freq(Hz)  detected  after weighting  weight"]
        for k, f in enumerate(self.freqs):
            lines.append(f"{k + 1:5d}  {f:8.2f}  {int(self.counts_before[k]):8d}  "
                         f"{int(self.counts_after[k]):15d}  {self.weights[k]:6.3f}")
        if len(self.X_rest):
            lines.append(f"rest trials (no block): {len(self.X_rest)}")
        lines.append("accuracy by window (s): " + "  ".join(self.accuracy.get("cca", {})))
        for name, by_w in self.accuracy.items():
            lines.append(f"  {name:13s} " + "  ".join(f"{v:.2f}" for v in by_w.values()))
        return "\n".join(lines)


def analyse(X: np.ndarray, y: np.ndarray, freqs: np.ndarray, rate: float,
            windows: tuple[float, ...], n_harmonics: int = 5) -> dict[str, Any]:
    """Counts, Eq. 5 weights and accuracy by window from gaze windows ``X (n, C, N)``.

    Weighted CCA is scored on the trials it was calibrated on, as in the paper;
    DSF is scored by 5-fold cross-validation (it learns much more from the data), on
    the trials of the folds whose training part holds every class (NaN when none does).
    """
    K = len(freqs)
    cca = CCADecoder(freqs, rate, n_harmonics)
    pred = cca.predict(X)
    before = np.bincount(pred, minlength=K)
    w = correlation_weights(before, np.bincount(y, minlength=K))  # n_t,k per block
    wcca = WeightedCCADecoder(freqs, rate, n_harmonics, weights=w)
    after = np.bincount(wcca.predict(X), minlength=K)
    acc: dict[str, dict[str, float]] = {"cca": {}, "cca_weighted": {}, "dsf": {}}
    folds = np.arange(len(y)) % 5
    for win in windows:
        n = int(round(win * rate))
        key = f"{win:.1f}"
        acc["cca"][key] = float(np.mean(cca.predict(X[:, :, :n]) == y))
        acc["cca_weighted"][key] = float(np.mean(wcca.predict(X[:, :, :n]) == y))
        p = np.full(len(y), -1, np.int64)  # -1: its fold could not be trained, not scored
        for f in range(5):
            tr, te = folds != f, folds == f
            if len(np.unique(y[tr])) < K:
                continue
            p[te] = make_decoder("dsf", freqs, rate).fit(X[tr, :, :n], y[tr]).predict(
                X[te, :, :n])
        scored = p >= 0
        acc["dsf"][key] = float(np.mean(p[scored] == y[scored])) if scored.any() else np.nan
    return {"counts_before": before, "weights": w, "counts_after": after, "accuracy": acc}


def run_session(source: EEGSource, freqs: np.ndarray, config: CalibrationConfig,
                filters: FilterConfig | None = None, quality: QualityConfig | None = None,
                on_cue: Callable[[int, float], None] | None = None,
                on_onset: Callable[[int, float], None] | None = None,
                on_gaze_end: Callable[[int, float], None] | None = None,
                on_feedback: Callable[[int, int, float], None] | None = None,
                progress: Callable[[int, int], None] | None = None,
                max_stall_s: float = 5.0) -> CalibrationResult:
    """Run the session on an open ``source``.

    Parameters
    ----------
    on_cue(target, t) : the target is shown at ``t`` (EEG clock)
    on_onset(target, t) : gaze onset: flicker phase restarts at ``t``
    on_gaze_end(target, t) : gaze ends at ``t``
    on_feedback(target, chosen, t) : standard CCA's choice, shown from ``t``
    (``target`` is -1 for a rest trial: look at no block)
    progress(done, total) : after each trial
    max_stall_s : a source that delivers nothing for this long aborts the session

    Raises
    ------
    SourceError
        When the source stalls, or a trial's window stays unusable (gap, bad signal):
        the message names the trial and the reason.
    """
    freqs = np.asarray(freqs, np.float64)
    info = source.info
    buf = SignalBuffer(info, filters or FilterConfig(), quality or QualityConfig(),
                       keep_s=config.rest_s + config.cue_s + config.gaze_s + 20)
    targets = schedule(config.n_trials, len(freqs), config.seed, config.rest_trials)
    trial_s = config.rest_s + config.cue_s + config.gaze_s + config.feedback_s

    def advance_to(t: float) -> None:
        stall = 0
        while buf.latest < t or buf.latest == -np.inf:
            chunk = source.read(timeout=0.5)
            if chunk is None:
                stall += 1
                if stall * 0.5 > max_stall_s:
                    raise SourceError(f"source {info.name!r} delivered nothing for "
                                      f"{max_stall_s} s during calibration")
                continue
            stall = 0
            buf.feed(chunk)

    advance_to(-1e300)  # the first chunk
    advance_to(buf.latest + 1.0)  # let the filters settle
    windows, onsets, rest_windows = [], [], []
    cca = CCADecoder(freqs, buf.rate, config.n_harmonics)
    for i, target in enumerate(targets):
        t0 = buf.latest
        t_cue = t0 + config.rest_s
        t_on = t_cue + config.cue_s
        t_end = t_on + config.gaze_s
        advance_to(t_cue - 0.1)
        if on_cue:
            on_cue(int(target), t_cue)
        advance_to(t_on - 0.1)
        if on_onset:
            on_onset(int(target), t_on)
        if on_gaze_end:
            advance_to(t_end - 0.1)
            on_gaze_end(int(target), t_end)
        # the response lags the stimulus: the window is the gaze shifted by the latency
        advance_to(t_end + config.latency_s + 0.1)
        win = buf.window(t_on + config.latency_s, config.gaze_s)
        if isinstance(win, BadWindow):
            raise SourceError(f"trial {i + 1}: no usable gaze window ({win.reason})")
        if target < 0:
            rest_windows.append(win)
        else:
            windows.append(win)
            onsets.append(t_on)
        if on_feedback:
            on_feedback(int(target), int(cca.predict(win)), t_end)
        advance_to(t0 + trial_s)
        if progress:
            progress(i + 1, len(targets))
    X = np.stack(windows).astype(np.float32)
    y = targets[targets >= 0]
    a = analyse(X.astype(np.float64), y, freqs, buf.rate, config.windows_s,
                config.n_harmonics)
    X_rest = (np.stack(rest_windows).astype(np.float32) if rest_windows
              else np.zeros((0, X.shape[1], X.shape[2]), np.float32))
    return CalibrationResult(X, y, freqs, tuple(info.ch_names), buf.rate, a["weights"],
                             a["counts_before"], a["counts_after"], a["accuracy"],
                             np.array(onsets), config.latency_s, X_rest)


class CalibrationMismatch(ValueError):
    """A calibration file made for another montage, frequency set or rate."""


def run_virtual_session(preset: str, population: Any, seed: int, subject: int,
                        config: CalibrationConfig,
                        progress: Callable[[int, int], None] | None = None
                        ) -> tuple[CalibrationResult, np.ndarray]:
    """The calibration session with a virtual subject, in simulated time.

    The stimulus is phase-locked to each gaze onset, as the GUI presents it;
    the subject's eyes reach the cued block during the cue (0.5 s after it)
    and leave at the end of the gaze.

    Parameters
    ----------
    preset : name of a virtual-subject preset (``paper``, ``exo``)
    population : PopulationConfig of the virtual subjects
    seed, subject : which subject of the population

    Returns
    -------
    the session's result and the preset's block frequencies (n_blocks,), Hz
    """
    from commander.eeg.base import Marker
    from commander.eeg.virtual import VirtualSource
    from commander.virtual.config import PRESETS
    from commander.virtual.stimulus import StimulusGenerator
    from commander.virtual.subject import make_subject

    p = PRESETS[preset]
    vs = make_subject(p, population, seed, subject)
    stim = StimulusGenerator(p.freqs, p.refresh_hz, phase_locked=True, seed=seed)
    src = VirtualSource(vs, stim, chunk_s=0.1)

    def cue(target: int, t: float) -> None:
        vs.look_at(target if target >= 0 else None, t + 0.5)  # -1: look at no block

    def onset(target: int, t: float) -> None:
        stim.onset(t, target)

    def end(target: int, t: float) -> None:
        vs.look_at(None, t)
        src.mark(Marker(t, "gaze_end", target))

    freqs = np.array(p.freqs)
    with src:
        result = run_session(src, freqs, config, on_cue=cue, on_onset=onset, on_gaze_end=end,
                             progress=progress)
    return result, freqs


def save(result: CalibrationResult, path: Path) -> Path:
    """Write the per-user file (one npz; the report numbers also as JSON inside it)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        path, X=result.X, y=result.y.astype(np.int8), freqs=result.freqs,
        ch_names=np.array(result.ch_names), rate=np.array(result.rate),
        weights=result.weights, counts_before=result.counts_before,
        counts_after=result.counts_after, onsets=result.onsets,
        latency_s=np.array(result.latency_s), X_rest=result.X_rest,
        accuracy=np.array(json.dumps(result.accuracy)), format=np.array("telegrasp-calibration-1"),
    )
    return path


def load(path: Path, ch_names: tuple[str, ...] | None = None, freqs: Any = None,
         rate: float | None = None) -> CalibrationResult:
    """Read a per-user file, refusing one made for another set-up.

    Raises
    ------
    CalibrationMismatch
        Naming what differs (channels, frequencies, rate).
    """
    d = np.load(Path(path), allow_pickle=False)
    if "format" not in d.files or str(d["format"]) != "telegrasp-calibration-1":
        raise CalibrationMismatch(f"{path} is not a telegrasp calibration file")
    names = tuple(str(c) for c in d["ch_names"])
    f = np.asarray(d["freqs"], np.float64)
    r = float(d["rate"])
    problems = []
    if ch_names is not None and tuple(ch_names) != names:
        problems.append(f"it was made with channels {list(names)}, the source has "
                        f"{list(ch_names)}")
    if freqs is not None and (len(freqs) != len(f) or not np.allclose(freqs, f)):
        problems.append(f"it was made for frequencies {f.tolist()} Hz, the blocks flicker at "
                        f"{list(np.asarray(freqs, float))} Hz")
    if rate is not None and abs(rate - r) > 1e-6:
        problems.append(f"it was made at {r} Hz, the decoder runs at {rate} Hz")
    if problems:
        raise CalibrationMismatch(f"refusing calibration file {path}: " + "; ".join(problems))
    return CalibrationResult(d["X"], d["y"].astype(np.int64), f, names, r, d["weights"],
                             d["counts_before"], d["counts_after"],
                             json.loads(str(d["accuracy"])), d["onsets"],
                             float(d["latency_s"]), d["X_rest"])


def plot(result: CalibrationResult, path: Path) -> Path:
    """Save the report as a PNG: detection counts per block, accuracy and ITR by window."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    K = len(result.freqs)
    x = np.arange(K)
    ax1.bar(x - 0.2, result.counts_before, 0.4, label="standard CCA")
    ax1.bar(x + 0.2, result.counts_after, 0.4, label="with Eq. 5 weights")
    ax1.axhline(len(result.y) / K, color="k", ls="--", lw=1, label="times targeted")
    ax1.set_xticks(x, [f"{k + 1}\n{f:g} Hz" for k, f in enumerate(result.freqs)])
    ax1.set_ylabel("detections (4 s windows)")
    ax1.set_title("Per-block detections")
    ax1.legend(fontsize=8)
    for name, by_w in result.accuracy.items():
        ws = [float(w) for w in by_w]
        ax2.plot(ws, [100 * v for v in by_w.values()], "o-", label=name)
    ax2.axhline(100 / K, color="grey", ls=":", lw=1, label="chance")
    ax2.set_xlabel("window length (s)")
    ax2.set_ylabel("accuracy (%)")
    ax2.set_ylim(0, 102)
    ax2.set_title("Accuracy by window length")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    rest = f" (+{len(result.X_rest)} rest)" if len(result.X_rest) else ""
    fig.suptitle(f"Calibration: {len(result.y)} trials{rest}, {len(result.ch_names)} channels, "
                 f"{result.rate:g} Hz")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


__all__ = ["CalibrationConfig", "CalibrationResult", "CalibrationMismatch", "run_session",
           "schedule", "analyse", "save", "load", "plot", "itr_bpm"]
