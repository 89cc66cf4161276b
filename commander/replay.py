"""``telegrasp replay FILE``: run a decoder over a recorded session, offline.

A session recording (XDF, :mod:`telegrasp.shared.recorder`) holds the raw EEG and the
trial-onset and decision markers the commander wrote. Replay feeds the EEG
through the same causal filters and the same decision rule as the live loop,
in recorded time order, and decides every recorded trial again - with the
decoder of the session or any other - so decoders can be compared on what
an operator really produced.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
from telegrasp.commander.blocks import to_block
from telegrasp.commander.decoding.base import Outcome
from telegrasp.commander.decoding.config import DecoderConfig, build_stopper
from telegrasp.commander.decoding.online import GazeDecider
from telegrasp.commander.eeg.base import Chunk, SourceInfo
from telegrasp.commander.signal.config import FilterConfig, QualityConfig
from telegrasp.commander.signal.online import SignalBuffer

_ONSET = re.compile(r"onset trial=(\d+) substep=(\S+) intended=(\S+)")
_DECISION = re.compile(r"decision trial=(\d+) outcome=(\S+) block=(\S+) intended=(\S+)")


class ReplayError(ValueError):
    """A file that is not a telegrasp session recording; the message says why."""


@dataclass(frozen=True)
class Trial:
    """One recorded trial and its replayed decision (blocks numbered from 1)."""

    trial: int
    onset: float
    substep: str
    intended: Optional[int]
    recorded: Optional[int]
    recorded_outcome: str
    replayed: Optional[int]
    replayed_outcome: str
    replayed_window_s: float


def _int(text: str) -> Optional[int]:
    return None if text in ("None", "-", "") else int(text)


def load_session(path: Path) -> tuple[SourceInfo, np.ndarray, np.ndarray, list[tuple[float, str]]]:
    """EEG info, samples (n_channels, n_samples) in volts, timestamps and markers of a recording."""
    try:
        import pyxdf
    except ImportError as exc:  # pragma: no cover - pyxdf is in the test extra
        raise ReplayError("replay needs pyxdf (pip install 'telegrasp[xdf]')") from exc
    try:
        streams, _ = pyxdf.load_xdf(str(path), dejitter_timestamps=False)
    except Exception as exc:
        raise ReplayError(f"{path}: not a readable XDF file ({exc})") from None
    eeg = [s for s in streams if s["info"]["type"][0].upper() == "EEG"]
    marks = [s for s in streams if s["info"]["name"][0] == "telegrasp-markers"]
    if not eeg or not marks:
        names = ", ".join(s["info"]["name"][0] for s in streams) or "none"
        raise ReplayError(f"{path}: needs an EEG stream and telegrasp-markers (streams: {names})")
    s = eeg[0]
    chans = s["info"].get("desc", [None])[0]
    try:
        labels = tuple(c["label"][0] for c in chans["channels"][0]["channel"])
    except (TypeError, KeyError, IndexError):
        labels = tuple(f"ch{i + 1}" for i in range(int(s["info"]["channel_count"][0])))
    info = SourceInfo(s["info"]["name"][0], labels, float(s["info"]["nominal_srate"][0]))
    data = np.asarray(s["time_series"], dtype=np.float32).T
    markers = [
        (float(t), str(v[0]))
        for t, v in zip(marks[0]["time_stamps"], marks[0]["time_series"], strict=True)
    ]
    return info, data, np.asarray(s["time_stamps"], dtype=np.float64), markers


def replay(
    path: Path,
    decoder: DecoderConfig,
    freqs: np.ndarray,
    filters: FilterConfig | None = None,
    quality: QualityConfig | None = None,
    chunk_s: float = 0.04,
    chunk_samples: int | None = None,
) -> list[Trial]:
    """Decide every recorded trial of ``path`` again with ``decoder``.

    The samples go through the live path (:class:`SignalBuffer`, :class:`GazeDecider`)
    in chunks, each trial asked for a decision after every chunk as the live loop does;
    decisions and refusals do not depend on the chunk size.

    Parameters
    ----------
    freqs : (n_blocks,) float
        The blocks' flicker frequencies, Hz, in block order.
    chunk_s : float
        Chunk length, s (rounded to whole samples, at least one).
    chunk_samples : int, optional
        Chunk length in samples; overrides ``chunk_s``.
    """
    if chunk_samples is not None and chunk_samples < 1:
        raise ValueError(f"chunk_samples must be at least 1, got {chunk_samples}")
    info, data, ts, markers = load_session(path)
    onsets: dict[int, tuple[float, str, Optional[int]]] = {}
    recorded: dict[int, tuple[str, Optional[int]]] = {}
    for t, text in markers:
        if m := _ONSET.match(text):
            onsets[int(m.group(1))] = (t, m.group(2), _int(m.group(3)))
        elif m := _DECISION.match(text):
            recorded[int(m.group(1))] = (m.group(2), _int(m.group(3)))
    if not onsets:
        raise ReplayError(f"{path}: no trial onsets among {len(markers)} markers")
    buffer = SignalBuffer(info, filters or FilterConfig(), quality or QualityConfig())
    stopper = build_stopper(decoder, np.asarray(freqs, dtype=float), buffer.rate, info.ch_names)
    decider = GazeDecider(buffer, stopper, latency_s=decoder.latency_s)
    pending = sorted((t, n) for n, (t, _, _) in onsets.items())
    results: dict[int, Trial] = {}
    step = chunk_samples if chunk_samples is not None else max(1, int(round(chunk_s * info.rate)))
    for start in range(0, data.shape[1], step):
        chunk = Chunk(data[:, start : start + step], ts[start : start + step])
        buffer.feed(chunk)
        now = float(chunk.timestamps[-1])
        still = []
        for onset, n in pending:
            if onset > now:
                still.append((onset, n))
                continue
            d = decider.decide(onset, now)
            if d.outcome is Outcome.UNDECIDED:
                still.append((onset, n))
                continue
            t0, substep, intended = onsets[n]
            rec_outcome, rec_block = recorded.get(n, ("missing", None))
            results[n] = Trial(
                n,
                t0,
                substep,
                intended,
                rec_block,
                rec_outcome,
                to_block(d.block),
                d.outcome.value,
                d.window_s,
            )
        pending = still
    for _, n in pending:  # the recording ended inside this trial's window
        t0, substep, intended = onsets[n]
        rec_outcome, rec_block = recorded.get(n, ("missing", None))
        results[n] = Trial(
            n, t0, substep, intended, rec_block, rec_outcome, None, "incomplete", 0.0
        )
    return [results[n] for n in sorted(results)]


def summarise(trials: list[Trial]) -> dict[str, Any]:
    """Accuracy against the intended block, recorded and replayed, and their agreement."""
    judged = [t for t in trials if t.intended is not None]

    def acc(pick: str) -> Optional[float]:
        if not judged:
            return None
        return round(sum(getattr(t, pick) == t.intended for t in judged) / len(judged), 4)

    both = [t for t in trials if t.recorded is not None or t.replayed is not None]
    agree = sum(t.recorded == t.replayed for t in both)
    return {
        "trials": len(trials),
        "with_intended_block": len(judged),
        "recorded_accuracy": acc("recorded"),
        "replayed_accuracy": acc("replayed"),
        "agreement": round(agree / len(both), 4) if both else None,
        "mean_replayed_window_s": round(float(np.mean([t.replayed_window_s for t in trials])), 3),
        "per_trial": [asdict(t) for t in trials],
    }


#: The dynamic-stopping steps of ``telegrasp replay --dynamic``, up to its ``--gaze-s``, s.
REPLAY_STEPS_S = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0)


def replay_recording(path: Path, method: str, calibration: Path | None, gaze_s: float,
                     dynamic: bool, config: Path | None = None,
                     chunk_samples: int | None = None) -> list[Trial]:
    """:func:`replay` with the commander's configuration (``config``: its TOML file).

    The blocks' frequencies, the filters, the quality checks and the chunk
    length come from the configuration; the decoder is ``method`` with a
    fixed ``gaze_s`` window, or with dynamic stopping at :data:`REPLAY_STEPS_S`
    up to ``gaze_s``.

    Raises
    ------
    ConfigError, ReplayError, ValueError, OSError
        A bad configuration or recording.
    """
    from telegrasp.commander.config import CommanderConfig
    from telegrasp.shared.config import load_config

    cfg = load_config(CommanderConfig, "commander", path=config)
    steps = tuple(s for s in REPLAY_STEPS_S if s < gaze_s) + (gaze_s,)
    dec = DecoderConfig(
        method=method,
        calibration=calibration,
        dynamic=dynamic,
        steps_s=steps if dynamic else (gaze_s,),
    )
    freqs = np.array([b.freq_hz for b in cfg.gui.blocks.block])
    return replay(
        path,
        dec,
        freqs,
        cfg.eeg.filters,
        cfg.eeg.quality,
        chunk_s=cfg.eeg.replay.chunk_s,
        chunk_samples=chunk_samples,
    )
