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
source.  ``on_rest`` / ``on_cue`` / ``on_onset`` / ... hooks let a display (or
the virtual subject's gaze) follow the protocol.  A hook that shows its phase
on a screen returns the flip time of the frame that showed it (the onset: the
frame on which the flicker phase restarts); the markers, the gaze window and
the next phase's schedule then use that time instead of the planned one.

Selection.  *Cued* (the paper's): the cue shows the target.  *Free* (Reichert
et al. 2015 found it made their system most reliable): the cue asks the
operator to choose any block; after the gaze the operator reports which one
they chose (``on_report``), and that report is the trial's label.  Both write
the same per-user file; it says which mode made it.

Recording.  With a :class:`CalibrationRecording` the session's raw EEG and its
markers (cue, onset, gaze end, report, feedback with the label and standard
CCA's choice) go to one XDF file as they happen (:mod:`telegrasp.shared.recorder`: a
killed process loses at most the last second).  The onset and decision
markers have the commander's form, so ``telegrasp replay`` decides the
calibration trials again from the recording.
"""

from __future__ import annotations

import json
import numbers
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from telegrasp.commander.blocks import to_block
from telegrasp.commander.decoding.bench import itr_bpm
from telegrasp.commander.decoding.cca import CCADecoder, WeightedCCADecoder, correlation_weights
from telegrasp.commander.decoding.registry import make_decoder
from telegrasp.commander.eeg.base import Chunk, EEGSource, SourceError, SourceInfo
from telegrasp.commander.signal.config import FilterConfig, QualityConfig
from telegrasp.commander.signal.online import BadWindow, SignalBuffer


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
    selection: Literal["cued", "free"] = Field(
        "cued", description="cued: the cue shows the target; free: the operator chooses any "
        "block and reports it after the gaze (the report is the label)."
    )


#: ``target`` given to the hooks of a free-selection trial before its report: any block.
FREE = -2

#: A session hook: ``(target or trial, t)`` -> the time its phase really began on the
#: source's clock (a display's flip time), or None for the planned ``t``.
Hook = Callable[[int, float], float | None]


class CalibrationError(ValueError):
    """A session whose labels cannot calibrate (a block never chosen, a bad report)."""


def schedule(n_trials: int, n_blocks: int, seed: int, rest_trials: int = 0,
             selection: str = "cued") -> np.ndarray:
    """Balanced, shuffled targets, with ``rest_trials`` "no block" trials (-1) mixed in.

    In free selection the block trials are :data:`FREE` (the operator chooses);
    the rest trials stay cued.  Raises when ``n_trials`` is not a multiple of
    ``n_blocks`` (cued selection only: free choices cannot be balanced by the
    schedule anyway).
    """
    if selection == "free":
        order = np.concatenate([np.full(n_trials, FREE), np.full(rest_trials, -1)])
        np.random.default_rng(seed).shuffle(order)
        return order
    if selection != "cued":
        raise ValueError(f"selection must be 'cued' or 'free', got {selection!r}")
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
    selection : "cued" (labels are the cued targets) or "free" (the operator's reports)
    discarded : free-selection trials the operator reported no block for (not in ``X``)
    pretrained_from : the people a pretrained file was made from (``telegrasp pretrain``);
        empty for a calibration of the user
    groups, rest_groups : (n_trials,), (n_rest,) index into ``pretrained_from`` of each
        trial's person (empty for a calibration of the user)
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
    selection: str = "cued"
    discarded: int = 0
    pretrained_from: tuple[str, ...] = ()
    groups: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    rest_groups: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def pretrained(self) -> bool:
        """True for a file made from other people's data (no calibration of the user)."""
        return bool(self.pretrained_from)

    def report(self) -> str:
        """Short human-readable report."""
        if self.selection == "free":
            chosen = np.bincount(self.y, minlength=len(self.freqs))
            how = ("free (the operator chose each block and reported it; labels are the "
                   f"reports): chosen {' '.join(str(int(c)) for c in chosen)} times")
            if self.discarded:
                how += f", {self.discarded} trials reported as no block (left out)"
        else:
            how = "cued (the cue showed each target)"
        lines = [f"selection: {how}", "block  freq(Hz)  detected  after weighting  weight"]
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


class CalibrationRecording:
    """The calibration session's EEG and markers, written to one XDF file as they happen.

    Two streams: the raw EEG (as the source delivered it, scaled to volts, on
    its clock; its description keeps the unit the amplifier sent and the
    source's own stream header: :func:`~telegrasp.shared.recorder.eeg_stream_info`)
    and ``telegrasp-markers`` (strings on the same clock, blocks numbered from 1):

    ``calibration selection=… trials=… rest_trials=… blocks=… freqs=… …``
        once, at the start (the protocol of this recording)
    ``cue trial=N target=B`` (``none``: look at no block; ``free``: choose any)
    ``onset trial=N substep=calibration intended=B`` (``None`` until a free report)
    ``gaze_end trial=N``
    ``report trial=N block=B`` (free selection; ``none``: left out)
    ``feedback trial=N target=B chosen=C`` (the label and standard CCA's choice)
    ``decision trial=N outcome=selected block=C intended=B gaze_s=…``
        (the same, in the commander's form, for ``telegrasp replay``)
    ``end trials=N`` when the session completed

    Parameters
    ----------
    path : Path
        The ``.xdf`` file; an existing one is refused (recordings are never overwritten).
    flush_s : float
        Longest time data waits in memory before it is written, s.
    """

    def __init__(self, path: Path, flush_s: float = 1.0) -> None:
        import uuid

        from telegrasp.shared.recorder import SessionRecorder

        self.path = Path(path)
        self._rec = SessionRecorder(self.path, f"calibration-{uuid.uuid4().hex[:12]}",
                                    flush_s=flush_s)
        self._eeg: int | None = None
        self._markers: int | None = None

    @property
    def started(self) -> bool:
        """True once the streams are declared (:meth:`start`)."""
        return self._eeg is not None

    def start(self, info: SourceInfo, freqs: np.ndarray, config: CalibrationConfig,
              t: float) -> None:
        """Declare the streams and write the protocol marker at ``t`` (EEG clock)."""
        from telegrasp.shared.recorder import StreamInfo, eeg_stream_info

        if self._eeg is not None:
            raise ValueError(f"recording {self.path} has already started")
        self._eeg = self._rec.add_stream(eeg_stream_info(info))
        self._markers = self._rec.add_stream(StreamInfo(
            "telegrasp-markers", "Markers", 1, 0.0, "string", ("event",),
            source_id="telegrasp-calibration", types=("Markers",)))
        self.marker(
            f"calibration selection={config.selection} trials={config.n_trials} "
            f"rest_trials={config.rest_trials} blocks={len(freqs)} "
            f"freqs={','.join(f'{f:g}' for f in freqs)} rest_s={config.rest_s:g} "
            f"cue_s={config.cue_s:g} gaze_s={config.gaze_s:g} feedback_s={config.feedback_s:g} "
            f"latency_s={config.latency_s:g} seed={config.seed}", t)

    def chunk(self, chunk: Chunk) -> None:
        """Queue a chunk's samples."""
        if self._eeg is None:
            raise ValueError(f"recording {self.path}: start() first")
        if chunk.n_samples:
            self._rec.push(self._eeg, chunk.data.T, chunk.timestamps)

    def marker(self, text: str, t: float) -> None:
        """Queue one marker at ``t`` (EEG clock)."""
        if self._markers is None:
            raise ValueError(f"recording {self.path}: start() first")
        self._rec.marker(self._markers, text, t)

    def close(self) -> None:
        """Write what is pending and the stream footers (idempotent)."""
        self._rec.close()

    def __enter__(self) -> CalibrationRecording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _block(k: int) -> str:
    """A block index (0-based, -1 none, FREE) as the markers write it."""
    return "none" if k == -1 else "free" if k == FREE else str(k + 1)


def protocol_marker(freqs: np.ndarray, config: CalibrationConfig) -> str:
    """The session's first marker: ``calibration selection=… trials=… …`` (its protocol)."""
    return (f"calibration selection={config.selection} trials={config.n_trials} "
            f"rest_trials={config.rest_trials} blocks={len(freqs)} "
            f"freqs={','.join(f'{f:g}' for f in freqs)} rest_s={config.rest_s:g} "
            f"cue_s={config.cue_s:g} gaze_s={config.gaze_s:g} feedback_s={config.feedback_s:g} "
            f"latency_s={config.latency_s:g} seed={config.seed}")


def _happened(shown: object, planned: float) -> float:
    """When a phase began: the hook's flip time (a real number), else the planned time
    (a hook that returns anything else, e.g. None, keeps the plan)."""
    if isinstance(shown, numbers.Real) and not isinstance(shown, bool):
        return float(shown)
    return planned


def run_session(source: EEGSource, freqs: np.ndarray, config: CalibrationConfig,
                filters: FilterConfig | None = None, quality: QualityConfig | None = None,
                on_cue: Hook | None = None,
                on_onset: Hook | None = None,
                on_gaze_end: Hook | None = None,
                on_feedback: Callable[[int, int, float], float | None] | None = None,
                on_report: Callable[[int, float], int | None] | None = None,
                progress: Callable[[int, int], None] | None = None,
                recording: CalibrationRecording | None = None,
                max_stall_s: float = 5.0,
                on_rest: Hook | None = None,
                on_marker: Callable[[str, float], None] | None = None,
                watch: Callable[[], None] | None = None) -> CalibrationResult:
    """Run the session on an open ``source``.

    Every hook but ``on_report`` may return the time its phase really began on
    the source's clock (a display returns the flip time of the frame that shows
    it), or None for the planned ``t``; what follows is scheduled from that time,
    and its marker carries it.  The cue, onset and gaze-end hooks are called
    about 0.1 s (of the source's samples) before their planned time, so a display
    can wait for the frame nearest to it; the rest and feedback hooks when their
    phase is due (the feedback once the gaze window has arrived).

    Parameters
    ----------
    on_rest(trial, t) : trial ``trial`` (0-based) begins: the rest, from ``t``
    on_cue(target, t) : the target is shown at ``t`` (EEG clock)
    on_onset(target, t) : gaze onset: flicker phase restarts at ``t``
    on_gaze_end(target, t) : gaze ends at ``t``
    on_report(trial, t) : free selection only (required there): after the gaze of
        ``trial`` (0-based) ended at ``t``, the block the operator chose (0-based),
        or None when they did not keep their eyes on one block (the trial is left out)
    on_feedback(target, chosen, t) : standard CCA's choice, shown from ``t``
    (``target`` is -1 for a rest trial: look at no block; :data:`FREE` in the cue,
    onset and gaze-end hooks of a free-selection trial; the reported block in feedback)
    progress(done, total) : after each trial
    recording : where the EEG and the markers go as they happen (see
        :class:`CalibrationRecording`); the caller closes it
    max_stall_s : a source that delivers nothing for this long aborts the session
    on_marker(text, t) : every marker as it is written (the protocol marker at the
        first sample included), e.g. to publish it on the LSL marker stream
    watch() : called between reads of the source; raises to end the session (a
        closed window)

    Raises
    ------
    SourceError
        When the source stalls, or a trial's window stays unusable (gap, bad signal):
        the message names the trial and the reason.
    CalibrationError
        A report that is not a block, or (free selection) a block never chosen.
    """
    freqs = np.asarray(freqs, np.float64)
    K = len(freqs)
    free = config.selection == "free"
    if free and on_report is None:
        raise ValueError("free selection needs on_report: the operator's report is the label")
    info = source.info
    buf = SignalBuffer(info, filters or FilterConfig(), quality or QualityConfig(),
                       keep_s=config.rest_s + config.cue_s + config.gaze_s + 20)
    targets = schedule(config.n_trials, K, config.seed, config.rest_trials, config.selection)
    trial_s = config.rest_s + config.cue_s + config.gaze_s + config.feedback_s

    def advance_to(t: float) -> None:
        stall = 0
        while buf.latest < t or buf.latest == -np.inf:
            if watch is not None:
                watch()
            chunk = source.read(timeout=0.5)
            if chunk is None:
                stall += 1
                if stall * 0.5 > max_stall_s:
                    raise SourceError(f"source {info.name!r} delivered nothing for "
                                      f"{max_stall_s} s during calibration")
                continue
            stall = 0
            if buf.latest == -np.inf and on_marker is not None and chunk.n_samples:
                on_marker(protocol_marker(freqs, config), float(chunk.timestamps[0]))
            if recording is not None:
                if not recording.started:
                    recording.start(info, freqs, config, float(chunk.timestamps[0]))
                recording.chunk(chunk)
            buf.feed(chunk)

    def mark(text: str, t: float) -> None:
        if recording is not None:
            recording.marker(text, t)
        if on_marker is not None:
            on_marker(text, t)

    advance_to(-1e300)  # the first chunk
    advance_to(buf.latest + 1.0)  # let the filters settle
    windows, onsets, labels, rest_windows = [], [], [], []
    discarded = 0
    cca = CCADecoder(freqs, buf.rate, config.n_harmonics)
    for i, target in enumerate(targets):
        target = int(target)
        n = i + 1
        t0 = buf.latest
        if on_rest:
            t0 = _happened(on_rest(i, t0), t0)
        t_cue = t0 + config.rest_s
        advance_to(t_cue - 0.1)
        if on_cue:
            t_cue = _happened(on_cue(target, t_cue), t_cue)
        mark(f"cue trial={n} target={_block(target)}", t_cue)
        t_on = t_cue + config.cue_s
        advance_to(t_on - 0.1)
        if on_onset:
            t_on = _happened(on_onset(target, t_on), t_on)
        mark(f"onset trial={n} substep=calibration "
             f"intended={to_block(target) if target >= 0 else None}", t_on)
        t_end = t_on + config.gaze_s
        advance_to(t_end - 0.1)
        if on_gaze_end:
            t_end = _happened(on_gaze_end(target, t_end), t_end)
        mark(f"gaze_end trial={n}", t_end)
        # the response lags the stimulus: the window is the gaze shifted by the latency
        advance_to(t_on + config.gaze_s + config.latency_s + 0.1)
        win = buf.window(t_on + config.latency_s, config.gaze_s)
        if isinstance(win, BadWindow):
            raise SourceError(f"trial {n}: no usable gaze window ({win.reason})")
        label = target
        t_fb = t_end
        if target == FREE:
            assert on_report is not None
            got = on_report(i, t_end)
            if got is not None and not (isinstance(got, (int, np.integer)) and 0 <= got < K):
                raise CalibrationError(f"trial {n}: the report {got!r} is not a block "
                                       f"0..{K - 1} (or None for no block)")
            advance_to(buf.latest + 0.5 / buf.rate)  # a person's answer takes time
            t_fb = max(t_end, buf.latest)
            mark(f"report trial={n} block={'none' if got is None else to_block(int(got))}", t_fb)
            if got is None:
                discarded += 1
                advance_to(t0 + trial_s)
                if progress:
                    progress(n, len(targets))
                continue
            label = int(got)
        chosen = int(cca.predict(win))
        if label < 0:
            rest_windows.append(win)
        else:
            windows.append(win)
            onsets.append(t_on)
            labels.append(label)
        if on_feedback:
            t_fb = _happened(on_feedback(label, chosen, t_fb), t_fb)
        mark(f"feedback trial={n} target={_block(label)} chosen={to_block(chosen)}", t_fb)
        mark(f"decision trial={n} outcome=selected block={to_block(chosen)} "
             f"intended={to_block(label) if label >= 0 else None} gaze_s={config.gaze_s:.3f}", t_fb)
        advance_to(max(t0 + trial_s, t_fb + config.feedback_s))
        if progress:
            progress(n, len(targets))
    mark(f"end trials={len(targets)}", buf.latest)
    y = np.array(labels, np.int64)
    missing = [k + 1 for k in range(K) if not np.any(y == k)]
    if missing:
        raise CalibrationError(
            f"block(s) {', '.join(map(str, missing))} never labelled in {len(y)} trials: "
            "every block must be the target at least once"
            + (" (in free selection choose each block about equally often)" if free else ""))
    X = np.stack(windows).astype(np.float32)
    a = analyse(X.astype(np.float64), y, freqs, buf.rate, config.windows_s,
                config.n_harmonics)
    X_rest = (np.stack(rest_windows).astype(np.float32) if rest_windows
              else np.zeros((0, X.shape[1], X.shape[2]), np.float32))
    return CalibrationResult(X, y, freqs, tuple(info.ch_names), buf.rate, a["weights"],
                             a["counts_before"], a["counts_after"], a["accuracy"],
                             np.array(onsets), config.latency_s, X_rest, config.selection,
                             discarded)


class CalibrationMismatch(ValueError):
    """A calibration file made for another montage, frequency set or rate."""


class VirtualGaze:
    """The virtual subject's part in a calibration session: its eyes and its reports.

    Its eyes reach the cued block 0.5 s after the cue (and no block in a rest
    trial) and leave at the end of the gaze.  In free selection it chooses the
    block itself (each block equally often over the session, as far as the
    trial count allows, in an order of its own) and reports it truthfully.

    Parameters
    ----------
    subject : has ``look_at(block or None, t)`` (a ``VirtualSubject``)
    n_blocks, n_trials : the session's blocks and (block) trials
    seed, index : the subject's population seed and index (its own order of choices)
    """

    #: From the cue to the eyes on the block, s.
    REACTION_S = 0.5

    def __init__(self, subject: Any, n_blocks: int, n_trials: int, seed: int,
                 index: int) -> None:
        self.subject = subject
        self._choices = list(np.random.default_rng([seed, index, 17]).permutation(
            np.resize(np.arange(n_blocks), n_trials)))
        self._chosen: int | None = None

    def cue(self, target: int, t: float) -> None:
        """The cue was shown at ``t``: look at the target (a free choice for :data:`FREE`)."""
        if target == FREE:
            target = int(self._choices.pop(0))
            self._chosen = target
        self.subject.look_at(target if target >= 0 else None, t + self.REACTION_S)

    def gaze_end(self, target: int, t: float) -> None:
        """The gaze ended at ``t``: look away."""
        self.subject.look_at(None, t)

    def report(self, trial: int, t: float) -> int | None:
        """The block chosen in this free trial."""
        return self._chosen


def run_virtual_session(preset: str, population: Any, seed: int, subject: int,
                        config: CalibrationConfig,
                        progress: Callable[[int, int], None] | None = None,
                        recording: CalibrationRecording | None = None,
                        ) -> tuple[CalibrationResult, np.ndarray]:
    """The calibration session with a virtual subject, in simulated time.

    The stimulus is phase-locked to each gaze onset, as the GUI presents it;
    the subject's eyes reach the block during the cue (0.5 s after it) and
    leave at the end of the gaze.  In free selection the subject chooses the
    block itself (each block equally often over the session, as far as the
    trial count allows, in an order of its own) and reports it truthfully.

    Parameters
    ----------
    preset : name of a virtual-subject preset (``paper``, ``exo``)
    population : PopulationConfig of the virtual subjects
    seed, subject : which subject of the population
    recording : where the EEG and markers go (see :func:`run_session`)

    Returns
    -------
    the session's result and the preset's block frequencies (n_blocks,), Hz
    """
    from telegrasp.commander.eeg.base import Marker
    from telegrasp.commander.eeg.virtual import VirtualSource
    from telegrasp.commander.virtual.config import PRESETS
    from telegrasp.commander.virtual.stimulus import StimulusGenerator
    from telegrasp.commander.virtual.subject import make_subject

    p = PRESETS[preset]
    vs = make_subject(p, population, seed, subject)
    stim = StimulusGenerator(p.freqs, p.refresh_hz, phase_locked=True, seed=seed)
    src = VirtualSource(vs, stim, chunk_s=0.1)
    gaze = VirtualGaze(vs, len(p.freqs), config.n_trials, seed, subject)

    def onset(target: int, t: float) -> None:
        stim.onset(t, target)

    def end(target: int, t: float) -> None:
        gaze.gaze_end(target, t)
        src.mark(Marker(t, "gaze_end", target))

    freqs = np.array(p.freqs)
    with src:
        result = run_session(src, freqs, config, on_cue=gaze.cue, on_onset=onset,
                             on_gaze_end=end, on_report=gaze.report, progress=progress,
                             recording=recording)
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
        selection=np.array(result.selection), discarded=np.array(result.discarded),
        pretrained_from=np.array(result.pretrained_from, dtype=str),
        groups=np.asarray(result.groups, np.int16),
        rest_groups=np.asarray(result.rest_groups, np.int16),
    )
    return path


def load(path: Path, ch_names: tuple[str, ...] | None = None, freqs: Any = None,
         rate: float | None = None) -> CalibrationResult:
    """Read a per-user file, refusing one made for another set-up.

    Raises
    ------
    CalibrationMismatch
        Naming what differs (channels, frequencies, rate), or why the file cannot be
        read (missing, unreadable, not a calibration file).
    """
    try:
        d = np.load(Path(path), allow_pickle=False)
    except FileNotFoundError:
        raise CalibrationMismatch(f"calibration file {path} does not exist") from None
    except OSError as exc:
        raise CalibrationMismatch(f"cannot read calibration file {path}: "
                                  f"{exc.strerror or exc}") from None
    except ValueError:  # not an .npz (numpy takes other bytes for a pickle)
        raise CalibrationMismatch(f"{path} is not a telegrasp calibration file (not an .npz "
                                  "written by telegrasp calibrate)") from None
    if not hasattr(d, "files") or "format" not in d.files or \
            str(d["format"]) != "telegrasp-calibration-1":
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
                             float(d["latency_s"]), d["X_rest"],
                             str(d["selection"]) if "selection" in d.files else "cued",
                             int(d["discarded"]) if "discarded" in d.files else 0,
                             tuple(str(p) for p in d["pretrained_from"])
                             if "pretrained_from" in d.files else (),
                             *(d[k].astype(np.int64) if k in d.files else np.zeros(0, np.int64)
                               for k in ("groups", "rest_groups")))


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
    fig.suptitle(f"Calibration ({result.selection} selection): {len(result.y)} trials{rest}, "
                 f"{len(result.ch_names)} channels, {result.rate:g} Hz")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


__all__ = ["CalibrationConfig", "CalibrationResult", "CalibrationMismatch", "CalibrationError",
           "CalibrationRecording", "FREE", "Hook", "VirtualGaze", "protocol_marker",
           "run_session", "run_virtual_session", "schedule", "analyse", "save", "load", "plot",
           "itr_bpm"]
