"""``telegrasp pretrain``: a decoder file made from other people's recordings.

A new user need not sit through a calibration session: the file holds other people's
labelled trials (SSVEP-Exo layout npz files, real or from ``simulate-dataset``), each
trial tagged with its person, in the per-user file's format.  The commander fits the
decoder on them, recentred per person (:mod:`telegrasp.commander.decoding.transfer`),
and recentres the user's own EEG as it comes; its stopping margins are learned from
leave-one-person-out scores, so they describe how sure the decoder is on someone it
never saw.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from telegrasp.commander.calibration import CalibrationResult
from telegrasp.commander.decoding.bench import dataset_files
from telegrasp.commander.decoding.transfer import held_out_person_scores
from telegrasp.commander.decoding.transferbench import person_windows
from telegrasp.commander.eeg.base import SourceError
from telegrasp.commander.eeg.replay import load_npz_epochs
from telegrasp.commander.signal.config import FilterConfig

REPORT_WINDOWS = (0.5, 1.0, 2.0, 4.0)


def pretrain(dataset: Path, base: str = "dsf", filters: FilterConfig | None = None,
             start_s: float | None = None, length_s: float = 4.0,
             progress: Callable[[str], None] | None = None) -> CalibrationResult:
    """The pretrained file's contents from every npz at ``dataset`` (one person each).

    Its ``accuracy`` holds the leave-one-person-out accuracy of ``base`` (recentred) at
    0.5 / 1 / 2 / 4 s (those that fit ``length_s``): what a new user can expect.

    Raises
    ------
    SourceError
        Naming the file, when the files disagree (channels, frequencies, rate), fewer
        than two people are given, or a file is not of the SSVEP-Exo layout.
    """
    filters = filters or FilterConfig()
    files = dataset_files(dataset)
    if len(files) < 2:
        raise SourceError(f"pretrain needs the recordings of at least 2 people, {dataset} "
                          f"has {len(files)}")
    Xs, ys, gs, rests, rgs = [], [], [], [], []
    first: dict[str, Any] = {}
    start_used = 0.0
    rate = 0.0
    for i, f in enumerate(files):
        d = load_npz_epochs(f)
        ch = tuple(str(c) for c in d["ch_names"])
        freqs = np.asarray(d["freqs"], np.float64)[1:]
        if not first:
            first = {"file": f, "ch": ch, "freqs": freqs}
        elif ch != first["ch"] or len(freqs) != len(first["freqs"]) or \
                not np.allclose(freqs, first["freqs"]):
            raise SourceError(f"{f.name} has channels {list(ch)} and frequencies "
                              f"{freqs.tolist()} Hz, {first['file'].name} has "
                              f"{list(first['ch'])} and {first['freqs'].tolist()} Hz")
        try:
            W, yw, r, start = person_windows(d, filters, start_s, length_s)
        except SourceError as exc:
            raise SourceError(f"{f.name}: {exc}") from None
        X, y, R = W[yw >= 0], yw[yw >= 0], W[yw < 0]
        if y.size and (y.max() >= len(freqs) or yw.min() < -1):
            raise SourceError(f"{f.name}: labels {sorted(set((yw + 1).tolist()))} do not fit "
                              f"its {len(freqs)} frequencies (0 rest, 1..{len(freqs)})")
        if rate and abs(r - rate) > 1e-6:
            raise SourceError(f"{f.name} filters to {r} Hz, the others to {rate} Hz")
        if i and abs(start - start_used) > 1e-9:
            raise SourceError(f"{f.name} starts its windows {start:g} s after t = 0, "
                              f"{files[0].name} {start_used:g} s: give --start")
        start_used = start
        rate = r
        Xs.append(X)
        ys.append(y)
        gs.append(np.full(len(y), i))
        rests.append(R)
        rgs.append(np.full(len(R), i))
        if progress:
            progress(f"{f.name}: {len(y)} trials, {len(R)} rest")
    X, y, g = np.concatenate(Xs), np.concatenate(ys), np.concatenate(gs)
    R, rg = np.concatenate(rests), np.concatenate(rgs)
    freqs = first["freqs"]
    windows = sorted({w for w in REPORT_WINDOWS if w <= length_s + 1e-9} | {length_s})
    # as the commander will: each person recentred with their rest trials, rest shown to
    # the decoders that use it, each held-out person scored causally
    scores = held_out_person_scores(base, freqs, rate, X.astype(np.float64), y, g,
                                    [int(round(w * rate)) for w in windows],
                                    R.astype(np.float64), rg)
    name = f"{base}+recentred"
    accuracy = {name: {f"{w:.1f}": float(np.mean(np.argmax(s, 1) == y))
                       for w, s in zip(windows, scores, strict=True)}}
    K = len(freqs)
    return CalibrationResult(
        X, y, freqs, first["ch"], rate, np.ones(K), np.zeros(K, np.int64),
        np.zeros(K, np.int64), accuracy, np.zeros(len(y)), start_used, R,
        pretrained_from=tuple(f.name for f in files), groups=g, rest_groups=rg)


def report(result: CalibrationResult) -> str:
    """Short human-readable report of a pretrained file."""
    (name, by_w), = result.accuracy.items()
    people = np.bincount(result.groups, minlength=len(result.pretrained_from))
    lines = [f"pretrained from {len(result.pretrained_from)} people: "
             + ", ".join(f"{p} ({n} trials)" for p, n in zip(result.pretrained_from, people,
                                                                strict=True)),
             f"{len(result.freqs)} blocks at {result.freqs.tolist()} Hz, "
             f"{len(result.ch_names)} channels, {result.rate:g} Hz, windows from "
             f"{result.latency_s:g} s after t = 0",
             f"{name}, leave-one-person-out accuracy (a new user, recentred as they go): "
             + "  ".join(f"{w} s {100 * a:.1f}%" for w, a in by_w.items())]
    return "\n".join(lines)
