"""The decoding benchmark behind ``telegrasp bench decode``.

For each subject file (SSVEP-Exo npz layout): the epochs are run through the
same causal preprocessing as the live path, windows of each length are cut
starting ``start_s`` after t = 0, every decoder scores them, and
calibrated decoders are evaluated with leave-one-block-out cross-validation
(the file's ``session`` index is the block): fitted on the training blocks'
longest windows, as a calibration session records them, and asked about every
window length of the held-out block.  Rest trials (label 0) are not
scored as targets; calibrated decoders that can use them (DSF) get the
training blocks' rest trials as "no block" examples, and the "no control"
evaluation uses them.

ITR is Wolpaw's bits per selection times selections per minute, with each
selection taking the window plus ``gaze_shift_s`` (the time from the cue to a
usable window: the eyes move and the response builds up).

Each subject is one unit of :mod:`telegrasp.shared.fanout` (:func:`bench_subject`,
keyed by the subject's name): it loads its subject itself (an npz file, or a
virtual subject simulated from the population seed and its index), so the
subjects can be spread over local workers or a Dask cluster and a sweep can
be resumed from its journal.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from telegrasp.commander.decoding.registry import make_decoder
from telegrasp.commander.decoding.stopping import DynamicStopper, StoppingRule, learn_margins
from telegrasp.commander.eeg.base import SourceError
from telegrasp.commander.eeg.replay import load_npz_epochs
from telegrasp.commander.signal.config import FilterConfig
from telegrasp.commander.signal.filters import filter_epochs
from telegrasp.shared.fanout import Done, Unit, failures, fan_out

DEFAULT_DECODERS = ("cca", "cca_weighted", "fbcca", "trca", "tdca", "dsf")
DEFAULT_WINDOWS = (0.5, 1.0, 2.0, 4.0)
DYNAMIC_DECODERS = ("cca", "fbcca", "tdca")
UNCALIBRATED_STEPS = tuple(np.round(np.arange(0.5, 8.0 + 1e-9, 0.25), 3))
CALIBRATED_STEPS = (0.5, 1.0, 2.0, 4.0)  # each step is a refit per inner fold


def itr_bpm(accuracy: float, n_classes: int, seconds_per_selection: float) -> float:
    """Wolpaw information transfer rate in bits/min (0 at or below chance)."""
    p, n = float(accuracy), int(n_classes)
    if p <= 1.0 / n:
        return 0.0
    bits = np.log2(n) + p * np.log2(p)
    if p < 1.0:
        bits += (1 - p) * np.log2((1 - p) / (n - 1))
    return float(bits * 60.0 / seconds_per_selection)


def dataset_files(path: Path) -> list[Path]:
    """The npz files at ``path`` (a file, or every ``*.npz`` in a folder, sorted)."""
    path = Path(path)
    if path.is_file():
        return [path]
    files = sorted(path.glob("*.npz"))
    if not files:
        raise SourceError(f"no .npz files at {path}")
    return files


def _decision_ms(dec: Any, X: np.ndarray, reps: int = 20) -> float:
    """Median time of one decision on one window, milliseconds."""
    times = []
    for i in range(min(reps, len(X))):
        t0 = time.perf_counter()
        dec.decision_function(X[i])
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def evaluate(data: dict[str, Any], decoders: Iterable[str] = DEFAULT_DECODERS,
             windows: Iterable[float] = DEFAULT_WINDOWS, start_s: float | None = None,
             gaze_shift_s: float = 1.0, filters: FilterConfig | None = None,
             target_accuracy: float = 0.9, dynamic: Iterable[str] = DYNAMIC_DECODERS,
             progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Benchmark one subject.

    One function (about 140 lines) on purpose: every decoder and window is
    scored on the same cross-validation folds, filtered signals and rest
    trials, prepared once at the top and shared by the loops below.

    Parameters
    ----------
    data : the npz contents (``X, y, freqs, session, sfreq, tmin``, optional ``window_start``)
    decoders : registry names
    windows : window lengths, seconds
    start_s : window start after t = 0 (default: the file's ``window_start``, else 1 s)
    gaze_shift_s : added to each window for the ITR
    filters : preprocessing (default: the paper's)
    target_accuracy : what dynamic stopping aims for when it stops early (0..1)
    dynamic : decoders to also run with dynamic stopping (calibrated ones use nested
        leave-one-block-out to learn thresholds, and need at least 3 blocks)

    Returns
    -------
    dict with ``decoders`` ``{name: {"1.0": {accuracy, itr_bpm, decision_ms}}}``,
    ``dynamic`` ``{name: {accuracy, mean_window_s, itr_bpm}}`` and ``no_control``.
    """
    filters = filters or FilterConfig()
    if start_s is None:
        start_s = float(data["window_start"]) if "window_start" in data else 1.0
    X, rate = filter_epochs(np.asarray(data["X"], np.float64), filters, float(data["sfreq"]))
    y_all = np.asarray(data["y"]).astype(np.int64) - 1  # -1 = rest
    freqs = np.asarray(data["freqs"], np.float64)[1:]
    sess = np.asarray(data["session"]) if "session" in data else np.zeros(len(y_all), int)
    tmin = float(data["tmin"])
    target = y_all >= 0
    y = y_all[target]
    blocks = np.unique(sess[target])
    s0 = int(round((start_s - tmin) * rate))
    out: dict[str, Any] = {"decoders": {}, "dynamic": {}, "no_control": {}, "skipped": {}}
    n_cls = len(freqs)
    n_max = int(round(max(windows) * rate))
    if s0 + n_max > X.shape[2]:
        raise ValueError(f"window {max(windows)} s from {start_s} s does not fit epochs of "
                         f"{X.shape[2] / rate + tmin:.2f} s")
    Xlong = X[:, :, s0:s0 + n_max]
    for name in decoders:
        res: dict[str, Any] = {}
        dec = make_decoder(name, freqs, rate)
        models: dict[int, Any] = {}
        if dec.calibrated and len(blocks) < 2:
            out["skipped"][name] = (f"needs at least 2 blocks (sessions) for leave-one-block-"
                                    f"out validation; this recording has {len(blocks)}")
            if progress:
                progress(f"{name}: skipped, {out['skipped'][name]}")
            continue
        if dec.calibrated:
            # fitted on the training blocks' longest windows (as a calibration session
            # records them), then asked about every window length
            for b in blocks:
                tr, rest = target & (sess != b), (~target) & (sess != b)
                d = make_decoder(name, freqs, rate)
                if getattr(d, "uses_rest", False):
                    d.fit(Xlong[tr], y_all[tr], Xlong[rest])
                else:
                    d.fit(Xlong[tr], y_all[tr])
                models[int(b)] = d
        for w in windows:
            n = int(round(w * rate))
            Xw = Xlong[:, :, :n]
            if dec.calibrated:
                pred = np.empty(target.sum(), np.int64)
                for b, d in models.items():
                    te = target & (sess == b)
                    pred[sess[target] == b] = d.predict(Xw[te])
                dec = models[int(blocks[-1])]
            else:
                pred = dec.predict(Xw[target])
            acc = float(np.mean(pred == y))
            res[f"{w:.1f}"] = {"accuracy": acc, "itr_bpm": itr_bpm(acc, n_cls, w + gaze_shift_s),
                               "decision_ms": _decision_ms(dec, Xw[target])}
            if progress:
                progress(f"{name} {w:.1f} s: {acc:.3f}")
        out["decoders"][name] = res
    # dynamic stopping: thresholds learned on the training blocks only (for calibrated
    # decoders from held-out scores of an inner leave-one-block-out), applied to the held-out
    # block
    Xmax = Xlong[target]
    bt = sess[target]
    for name in dynamic:
        if name not in out["decoders"]:
            continue
        probe = make_decoder(name, freqs, rate)
        if probe.calibrated and len(blocks) < 3:
            out["dynamic"][name] = {"skipped": "needs at least 3 blocks for nested validation"}
            continue
        if len(blocks) < 2:
            out["dynamic"][name] = {"skipped": "needs at least 2 blocks: the margins are "
                                               "learned on the other blocks"}
            continue
        steps = CALIBRATED_STEPS if probe.calibrated else UNCALIBRATED_STEPS
        steps = tuple(x for x in steps if x <= max(windows) + 1e-9)
        choice = np.empty(len(y), np.int64)
        when = np.empty(len(y))
        for b in blocks:
            tr, te = bt != b, bt == b
            if probe.calibrated:
                held = [np.empty((tr.sum(), n_cls)) for _ in steps]
                idx_tr = np.nonzero(tr)[0]
                for b2 in np.unique(bt[tr]):
                    inner_tr = idx_tr[bt[idx_tr] != b2]
                    inner_te = np.nonzero(bt[idx_tr] == b2)[0]
                    d2 = make_decoder(name, freqs, rate).fit(Xmax[inner_tr], y[inner_tr])
                    for k, st in enumerate(steps):
                        n = int(round(st * rate))
                        held[k][inner_te] = d2.decision_function(Xmax[idx_tr[inner_te], :, :n])
                dec = make_decoder(name, freqs, rate).fit(Xmax[tr], y[tr])
                scores_tr = held
            else:
                dec = probe
                scores_tr = [dec.decision_function(Xmax[tr][:, :, :int(round(st * rate))])
                             for st in steps]
            rule = StoppingRule(steps, learn_margins(scores_tr, y[tr], target_accuracy))
            c, t = DynamicStopper(dec, rule).simulate(Xmax[te])
            choice[te], when[te] = c, t
        acc = float(np.mean(choice == y))
        mean_w = float(np.mean(when))
        out["dynamic"][name] = {"accuracy": acc, "mean_window_s": mean_w,
                                "itr_bpm": itr_bpm(acc, n_cls, mean_w + gaze_shift_s),
                                "target_accuracy": target_accuracy}
        if progress:
            progress(f"{name} dynamic: {acc:.3f} in {mean_w:.2f} s")
    # no control: rest trials should be refused; threshold on CCA's top score from training blocks
    if len(np.unique(sess)) < 2:
        out["no_control"]["cca"] = {"skipped": "needs at least 2 blocks: the threshold is "
                                               "learned on the other blocks"}
    elif (~target).any() and "cca" in decoders:
        dec = make_decoder("cca", freqs, rate)
        res = {}
        for w in windows:
            n = int(round(w * rate))
            s = dec.decision_function(X[:, :, s0:s0 + n])
            top = s.max(axis=1)
            refused_rest, accepted_target = [], []
            for b in np.unique(sess):
                tr, te = sess != b, sess == b
                rest_tr = top[tr & ~target]
                if rest_tr.size == 0:
                    continue
                thr = float(np.quantile(rest_tr, 0.9))
                refused_rest.append(np.mean(top[te & ~target] < thr) if (te & ~target).any()
                                    else np.nan)
                accepted_target.append(np.mean(top[te & target] >= thr))
            res[f"{w:.1f}"] = {"rest_refused": float(np.nanmean(refused_rest)),
                               "target_accepted": float(np.nanmean(accepted_target))}
        out["no_control"]["cca"] = res
    return out


def mean_over_subjects(per_subject: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Means over subjects of every number in the ``decoders``/``dynamic``/``no_control`` trees."""
    subjects = list(per_subject.values())

    def avg(trees: list[Any]) -> Any:
        if isinstance(trees[0], dict):
            return {k: avg([t[k] for t in trees if k in t]) for k in trees[0]}
        if isinstance(trees[0], str):
            return trees[0]
        return float(np.nanmean([float(t) for t in trees]))

    return {key: avg([s[key] for s in subjects]) for key in ("decoders", "dynamic", "no_control")}


def spread_over_subjects(per_subject: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Standard deviation, min and max over subjects of each decoder's accuracy."""
    out: dict[str, Any] = {}
    for s in per_subject.values():
        for name, by_w in s["decoders"].items():
            for w, v in by_w.items():
                out.setdefault(name, {}).setdefault(w, []).append(v["accuracy"])
    return {n: {w: {"sd": float(np.std(a)), "min": float(np.min(a)), "max": float(np.max(a))}
                for w, a in d.items()} for n, d in out.items()}


def load_subjects(path: Path) -> list[tuple[str, dict[str, Any]]]:
    """``(file name, contents)`` for each npz at ``path``."""
    return [(f.name, load_npz_epochs(f)) for f in dataset_files(path)]


def simulated_subjects(n: int, seed: int) -> list[tuple[str, dict[str, Any]]]:
    """``n`` virtual subjects of the paper preset, as ``(name, contents)`` like files."""
    from telegrasp.shared.progress import progress

    return [(name, load_subject(ref))
            for name, ref in progress(simulated_refs(n, seed), desc="simulating")]


#: How a unit finds its subject: ``{"file": PATH}`` (an npz of the SSVEP-Exo layout) or
#: ``{"simulated": INDEX, "seed": SEED}`` (a virtual subject of the paper preset).
SubjectRef = dict[str, Any]


def file_refs(path: Path) -> list[tuple[str, SubjectRef]]:
    """``(file name, reference)`` for each npz at ``path`` (absolute paths, so a worker
    elsewhere on a shared file system finds them too).

    Raises
    ------
    SourceError
        When there is no npz at ``path``.
    """
    return [(f.name, {"file": str(f.resolve())}) for f in dataset_files(path)]


def simulated_refs(n: int, seed: int) -> list[tuple[str, SubjectRef]]:
    """``(name, reference)`` of ``n`` virtual subjects of the paper preset."""
    return [(f"sim-paper-{i:02d}", {"simulated": i, "seed": int(seed)}) for i in range(n)]


def load_subject(ref: SubjectRef) -> dict[str, Any]:
    """The contents of the subject ``ref`` names (see :data:`SubjectRef`).

    Raises
    ------
    SourceError
        When its file cannot be read or is not of the SSVEP-Exo layout.
    """
    if "file" in ref:
        return load_npz_epochs(Path(ref["file"]))
    from telegrasp.commander.virtual.config import PAPER, PopulationConfig
    from telegrasp.commander.virtual.dataset import simulate_subject

    return simulate_subject(PAPER, PopulationConfig(), int(ref["seed"]), int(ref["simulated"]))


def bench_subject(ref: SubjectRef, names: list[str], windows: list[float],
                  start: float | None, gaze_shift: float, dynamic: list[str],
                  target_accuracy: float) -> dict[str, Any]:
    """One unit of the benchmark: load the subject ``ref`` and :func:`evaluate` it; its
    result plus ``n_classes`` (the subject's number of targets)."""
    data = load_subject(ref)
    out = evaluate(data, names, windows, start, gaze_shift, target_accuracy=target_accuracy,
                   dynamic=dynamic)
    out["n_classes"] = len(np.asarray(data["freqs"])) - 1
    return out


@dataclass(frozen=True)
class Transfer:
    """``bench decode --train``: the people the calibrated decoders are trained on, the
    new user's labelled trials per class added (``calibration_trials``) and whether each
    person is recentred (see :mod:`telegrasp.commander.decoding.transferbench`)."""

    train: tuple[tuple[str, SubjectRef], ...]
    calibration_trials: int = 0
    recentre: bool = True


def subject_units(subjects: list[tuple[str, SubjectRef]], names: list[str],
                  windows: list[float], start: float | None, gaze_shift: float,
                  dynamic: list[str], target_accuracy: float,
                  transfer: Transfer | None = None) -> list[Unit]:
    """One :class:`~telegrasp.shared.fanout.Unit` per subject, keyed by its name."""
    if transfer is not None:
        from telegrasp.commander.decoding.transferbench import bench_transfer_subject

        return [Unit(name, bench_transfer_subject,
                     (ref, list(transfer.train), list(names), list(windows), start,
                      gaze_shift, transfer.calibration_trials, transfer.recentre))
                for name, ref in subjects]
    return [Unit(name, bench_subject, (ref, list(names), list(windows), start, gaze_shift,
                                       list(dynamic), target_accuracy))
            for name, ref in subjects]


def sweep_header(subjects: list[tuple[str, SubjectRef]], names: list[str],
                 windows: list[float], start: float | None, gaze_shift: float,
                 dynamic: list[str], target_accuracy: float,
                 transfer: Transfer | None = None) -> dict[str, Any]:
    """Every setting the results depend on: the journal's header, so that ``--resume``
    refuses the journal of another sweep."""
    head: dict[str, Any] = {"bench": "decode", "subjects": dict(subjects), "decoders": list(names),
                            "windows_s": list(windows), "start_s": start,
                            "gaze_shift_s": gaze_shift, "dynamic": list(dynamic),
                            "target_accuracy": target_accuracy}
    if transfer is not None:
        head["transfer"] = {"train": dict(transfer.train),
                            "calibration_trials": transfer.calibration_trials,
                            "recentre": transfer.recentre}
    return head


def _subject_line(d: Done, names: list[str], windows: list[float]) -> str:
    """The line printed as a subject finishes: the first decoders' accuracy at the
    longest window."""
    if not d.ok:
        return f"{d.key}: failed, {d.error}"
    decs = d.record["decoders"]
    line = "  ".join(f"{n}@{w}s={decs[n][f'{w:.1f}']['accuracy']:.2f}"
                     for n in names[:3] for w in windows[-1:] if n in decs)
    return f"{d.key}: {line}" + ("  (resumed)" if d.resumed else "")


def run_bench(subjects: list[tuple[str, SubjectRef]], source: str, names: list[str],
              windows: list[float], start: float | None, gaze_shift: float,
              dynamic: list[str], target_accuracy: float, *, workers: int = 1,
              scheduler: str | None = None, journal: Path | None = None,
              resume: Path | None = None, transfer: Transfer | None = None,
              run: Callable[..., list[Done]] = fan_out) -> dict[str, Any]:
    """Every decoder on every subject (progress on stderr); the report ``bench decode`` emits.

    ``subjects`` are ``(name, reference)`` (:func:`file_refs`, :func:`simulated_refs`);
    ``source`` says where they came from (it is the report's ``dataset``).  The subjects
    are units of :func:`~telegrasp.shared.fanout.fan_out` (``run``, with ``workers``,
    ``scheduler``, ``journal`` and ``resume``); a subject that failed is left out of the
    means and listed, with its traceback, in the report's ``failed_units``.  With
    ``transfer`` the calibrated decoders are trained on other people instead
    (:class:`Transfer`), and the report also has ``train``, ``calibration_trials`` and
    ``recentre``.
    """
    from tqdm import tqdm

    args = (subjects, names, windows, start, gaze_shift, dynamic, target_accuracy, transfer)
    done = run(subject_units(*args), workers=workers, scheduler=scheduler, journal=journal,
               resume=resume, header=sweep_header(*args), desc="subjects",
               on_done=lambda d: tqdm.write(_subject_line(d, names, windows),
                                            file=sys.stderr))
    per = {d.key: d.record for d in done if d.ok}
    mean = (mean_over_subjects(per) if per
            else {"decoders": {}, "dynamic": {}, "no_control": {}})
    report = {
        "dataset": source,
        "windows_s": windows,
        "start_s": start if start is not None else "file window_start, else 1.0",
        "itr_gaze_shift_s": gaze_shift,
        "n_classes": next(iter(per.values()))["n_classes"] if per else 0,
        "cv": "leave-one-block-out over the file's session index (calibrated decoders)",
        "decoders": mean["decoders"],
        "dynamic": mean["dynamic"],
        "no_control": mean["no_control"],
        "spread": spread_over_subjects(per),
        "per_subject": {k: v["decoders"] for k, v in per.items()},
        "per_subject_dynamic": {k: v["dynamic"] for k, v in per.items()},
        # decoders left out, per subject, and why (e.g. one session: nothing to validate on)
        "skipped": {k: v["skipped"] for k, v in per.items() if v["skipped"]},
        # subjects whose unit raised (left out of everything above), with the traceback
        "failed_units": failures(done),
    }
    if transfer is not None:
        report["cv"] = ("calibrated decoders trained on the --train people (the subject left "
                        "out), plus the subject's first calibration_trials labelled trials per "
                        "class; scored on the subject's other labelled trials")
        report["train"] = [name for name, _ in transfer.train]
        # whom each subject's decoders learned from (never the subject, nor a copy of it)
        report["per_subject_train"] = {k: v["train"] for k, v in per.items()}
        report["calibration_trials"] = transfer.calibration_trials
        report["recentre"] = transfer.recentre
    return report


def summary_lines(report: dict[str, Any], names: list[str]) -> list[str]:
    """The human-readable table of :func:`run_bench`'s means: accuracy per window, and
    each dynamic-stopping decoder's accuracy, mean window and ITR."""
    lines = []
    why = {d: reason for skipped in report.get("skipped", {}).values()
           for d, reason in skipped.items()}
    for d in names:
        if d not in report["decoders"]:
            lines.append(f"{d:13s} skipped: {why.get(d, 'no result')}")
            continue
        row = "  ".join(f"{w}: {100 * report['decoders'][d][w]['accuracy']:5.1f}%"
                        for w in report["decoders"][d])
        lines.append(f"{d:13s} {row}")
    for d, v in report["dynamic"].items():
        if "accuracy" in v:
            lines.append(f"{d:13s} dynamic stopping: {100 * v['accuracy']:5.1f}% in "
                         f"{v['mean_window_s']:.2f} s on average, {v['itr_bpm']:.1f} bits/min")
    return lines


def plot_report(report: dict[str, Any], path: Path) -> None:
    """Save a PNG of :func:`run_bench`'s means: accuracy (left) and ITR (right) against
    window length, one line per decoder, chance level dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_acc, ax_itr) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    n_cls = None
    for name, by_w in report["decoders"].items():
        ws = [float(w) for w in by_w]
        ax_acc.plot(ws, [100 * by_w[w]["accuracy"] for w in by_w], "o-", label=name)
        ax_itr.plot(ws, [by_w[w]["itr_bpm"] for w in by_w], "o-", label=name)
    n_cls = report.get("n_classes")
    if n_cls:
        ax_acc.axhline(100 / n_cls, color="grey", ls="--", lw=1, label="chance")
    ax_acc.set(xlabel="window, s", ylabel="accuracy, %", ylim=(0, 100),
               title="accuracy by window")
    ax_itr.set(xlabel="window, s", ylabel="ITR, bits/min",
               title=f"ITR (+{report.get('itr_gaze_shift_s', 1.0)} s gaze shift)")
    for ax in (ax_acc, ax_itr):
        ax.grid(alpha=0.3)
    ax_acc.legend(fontsize=8)
    fig.suptitle(str(report.get("dataset", "")), fontsize=9)
    fig.savefig(path, dpi=100)
    plt.close(fig)
