"""Replay of recorded files as a live source: SSVEP-Exo npz epochs and XDF streams.

npz files hold epochs ``X (n_trials, C, S)`` that were cut from a longer
recording, so they are not contiguous: replay lays them one after another on
a timeline with ``epoch_gap_s`` between them, which gap detection then reports,
so no decoding window ever spans two epochs.  Each epoch's cue (t = 0) is a
``"cue"`` marker whose value is the target class index (``y - 1``; -1 = rest).
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from telegrasp.commander.eeg.base import (
    Chunk,
    EEGSource,
    Marker,
    SourceError,
    SourceInfo,
    make_chunk,
)
from telegrasp.commander.eeg.units import scale_to_volts


class ArrayReplay(EEGSource):
    """Replays ``data (C, n)`` with ``timestamps (n,)`` in chunks.

    Parameters
    ----------
    realtime : pace chunks by ``time.perf_counter`` (else as fast as they are read).  In
        real time the file's timeline is moved onto that clock, the commander's flip
        clock, at the first read (the first sample is stamped then, markers move with the
        samples), so a replay can stand in for a live source; else the file's own
        timestamps are kept
    """

    kind = "array"

    def __init__(self, info: SourceInfo, data: np.ndarray, timestamps: np.ndarray,
                 markers: list[Marker] | None = None, chunk_s: float = 0.04,
                 realtime: bool = False) -> None:
        if data.shape[0] != info.n_channels or data.shape[1] != timestamps.size:
            raise SourceError(f"replay data {data.shape} does not match {info.n_channels} "
                              f"channels and {timestamps.size} timestamps")
        self._info = info
        self.data = data
        self.timestamps = np.asarray(timestamps, np.float64)
        self.markers = sorted(markers or [], key=lambda m: m.time)
        self.chunk = max(1, int(round(chunk_s * info.rate)))
        self.realtime = realtime
        self._pos = 0
        self._mpos = 0
        self._t_start: float | None = None
        self._shift = 0.0  # file timeline -> perf_counter, in real time
        self.exhausted = False

    @property
    def info(self) -> SourceInfo:
        return self._info

    def read(self, timeout: float = 1.0) -> Chunk | None:
        if self._pos >= self.data.shape[1]:
            self.exhausted = True
            return None
        end = min(self._pos + self.chunk, self.data.shape[1])
        if self.realtime:
            if self._t_start is None:
                self._t_start = time.perf_counter()
                self._shift = self._t_start - float(self.timestamps[0])
            due = self._t_start + (self.timestamps[end - 1] - self.timestamps[0])
            wait = due - time.perf_counter()
            if wait > timeout:
                time.sleep(timeout)
                return None
            if wait > 0:
                time.sleep(wait)
        ts = self.timestamps[self._pos:end] + self._shift
        t_next = self.timestamps[end] if end < self.timestamps.size else np.inf
        mk = []
        while self._mpos < len(self.markers) and self.markers[self._mpos].time < t_next:
            m = self.markers[self._mpos]
            mk.append(replace(m, time=m.time + self._shift) if self._shift else m)
            self._mpos += 1
        chunk = make_chunk(self.data[:, self._pos:end], ts, tuple(mk))
        self._pos = end
        return chunk


def load_npz_epochs(path: Path) -> dict[str, Any]:
    """Read an SSVEP-Exo-layout file and check its keys; raises SourceError naming what is off."""
    try:
        d = np.load(path, allow_pickle=False)
    except OSError as exc:
        raise SourceError(f"cannot read {path}: {exc.strerror or exc}") from exc
    except ValueError:  # numpy takes bytes that are not an .npz for a pickle
        raise SourceError(f"{path} is not an .npz file") from None
    need = {"X", "y", "freqs", "ch_names", "sfreq", "tmin"}
    missing = need - set(d.files)
    if missing:
        raise SourceError(f"{path} lacks keys {sorted(missing)} of the SSVEP-Exo layout")
    out = {k: d[k] for k in d.files}
    X = out["X"]
    if X.ndim != 3 or X.shape[1] != len(out["ch_names"]):
        raise SourceError(f"{path}: X has shape {X.shape}, expected (trials, "
                          f"{len(out['ch_names'])} channels, samples)")
    if len(out["y"]) != X.shape[0]:
        raise SourceError(f"{path}: y has {len(out['y'])} labels for {X.shape[0]} trials")
    return out


class NpzReplay(ArrayReplay):
    """Replays the epochs of an SSVEP-Exo-layout npz file (see module docs)."""

    kind = "npz"

    def __init__(self, path: Path | str, chunk_s: float = 0.04, realtime: bool = False,
                 epoch_gap_s: float = 1.0, t0: float = 0.0) -> None:
        path = Path(path)
        d = load_npz_epochs(path)
        X = d["X"].astype(np.float32)
        rate = float(d["sfreq"])
        n_tr, n_ch, n_s = X.shape
        step = n_s / rate + epoch_gap_s
        starts = t0 + np.arange(n_tr) * step
        ts = (starts[:, None] + np.arange(n_s)[None, :] / rate).ravel()
        data = np.transpose(X, (1, 0, 2)).reshape(n_ch, -1)
        tmin = float(d["tmin"])
        markers = [Marker(float(s - tmin), "cue", int(y) - 1) for s, y in zip(starts, d["y"],
                                                                            strict=True)]
        info = SourceInfo(path.stem, tuple(str(c) for c in d["ch_names"]), rate, str(path))
        super().__init__(info, data, ts, markers, chunk_s, realtime)

    @classmethod
    def from_config(cls, config: Any, **overrides: Any) -> NpzReplay:
        rc = config.replay
        if rc.path is None:
            raise SourceError("npz replay needs replay.path")
        kw = dict(chunk_s=rc.chunk_s, realtime=rc.realtime, epoch_gap_s=rc.epoch_gap_s)
        kw.update(overrides)
        return cls(rc.path, **kw)


def _channels(stream: dict[str, Any]) -> list[dict[str, Any]]:
    """The ``<channel>`` entries of a pyxdf stream's description ([] when there are none)."""
    try:
        chans = stream["info"]["desc"][0]["channels"][0]["channel"]
    except (KeyError, IndexError, TypeError):
        return []
    return [c for c in chans if isinstance(c, dict)]


class XdfReplay(ArrayReplay):
    """Replays one EEG stream of an XDF file (pyxdf), with a marker stream if present.

    Each channel is scaled to volts from its own ``<unit>`` (any spelling of
    :mod:`~telegrasp.commander.eeg.units`; none: volts); an unknown unit is a
    :class:`SourceError` that names the channel.

    Parameters
    ----------
    stream : name of the stream (default: the first stream of type EEG)
    """

    kind = "xdf"

    def __init__(self, path: Path | str, stream: str | None = None, chunk_s: float = 0.04,
                 realtime: bool = False) -> None:
        try:
            import pyxdf
        except ImportError as exc:
            raise SourceError("XDF replay needs pyxdf (pip install pyxdf)") from exc
        path = Path(path)
        # No dejitter: pyxdf's fits a line across any gap under max(1 s, 500 samples) and
        # smears it away; gaps are found downstream by GapDetector on the raw timestamps.
        streams, _ = pyxdf.load_xdf(str(path), dejitter_timestamps=False)

        def sinfo(s: dict, key: str) -> str:
            v = s["info"].get(key, [""])
            return str(v[0]) if isinstance(v, list) and v else str(v)

        eeg = [s for s in streams if (stream is None and sinfo(s, "type").upper() == "EEG")
               or (stream is not None and sinfo(s, "name") == stream)]
        if not eeg:
            found = [f"{sinfo(s, 'name')} ({sinfo(s, 'type')})" for s in streams]
            raise SourceError(f"{path}: no stream {'of type EEG' if stream is None else stream!r}"
                              f"; streams are: {found}")
        s = eeg[0]
        data = np.asarray(s["time_series"], dtype=np.float64).T
        ts = np.asarray(s["time_stamps"], dtype=np.float64)
        rate = float(sinfo(s, "nominal_srate") or 0) or (len(ts) - 1) / (ts[-1] - ts[0])
        names: list[str] = []
        scale = np.ones((data.shape[0], 1))
        chans = _channels(s)
        if len(chans) == data.shape[0]:
            names = [str((c.get("label") or [f"ch{i + 1}"])[0]) for i, c in enumerate(chans)]
            for i, c in enumerate(chans):
                unit = (c.get("unit") or [None])[0]
                if unit:  # a channel without a unit is taken as volts (as written here)
                    try:
                        scale[i] = scale_to_volts(str(unit))
                    except ValueError as exc:
                        raise SourceError(f"{path}: stream {sinfo(s, 'name')!r} channel "
                                          f"{names[i]}: {exc}") from None
        if len(names) != data.shape[0]:
            names = [f"ch{i + 1}" for i in range(data.shape[0])]
        markers = []
        for m in streams:
            if sinfo(m, "type").lower() == "markers":
                for t, v in zip(m["time_stamps"], m["time_series"], strict=False):
                    label = str(v[0]) if len(v) else ""
                    markers.append(Marker(float(t), label))
        info = SourceInfo(sinfo(s, "name"), tuple(names), rate, sinfo(s, "source_id"))
        super().__init__(info, data * scale, ts, markers, chunk_s, realtime)

    @classmethod
    def from_config(cls, config: Any, **overrides: Any) -> XdfReplay:
        rc = config.replay
        if rc.path is None:
            raise SourceError("xdf replay needs replay.path")
        kw = dict(stream=rc.stream, chunk_s=rc.chunk_s, realtime=rc.realtime)
        kw.update(overrides)
        return cls(rc.path, **kw)
