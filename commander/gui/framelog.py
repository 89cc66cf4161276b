"""The frame log: every presented frame's flip time and measured block luminance.

Format (text, one file per presentation run, ``*.framelog.csv``)::

    # telegrasp frame log 1
    # {"refresh_hz": 64.0, "width": 1920, "height": 1080, "freqs_hz": [...], ...}
    frame,t_flip,t_onset,substep,lum1,lum2,lum3,lum4,lum5,lum6
    0,12.000000000,12.000000000,translate,0.500000,0.500000,...

``frame`` is the presentation's frame counter (gaps are frames that were never
presented), ``t_flip`` the flip time and ``t_onset`` the current trial's onset,
both in seconds on the stimulus clock, and ``lumN`` block N's luminance in
[0, 1] *measured from the composited pixels* (never copied from the formula),
so the log is evidence of what was on the screen.  The header's JSON holds the
nominal refresh rate, canvas size and each block's nominal frequency and
phase; :mod:`telegrasp.commander.gui.flicker` needs nothing else.
"""

from __future__ import annotations

import io
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Sequence

import numpy as np

MAGIC = "# telegrasp frame log 1"


class FrameLogError(ValueError):
    """A frame log that cannot be read; the message names the file and line."""


@dataclass(frozen=True)
class FrameLogMeta:
    """What a frame log says about its own presentation.

    Attributes
    ----------
    refresh_hz : float
        Nominal display refresh rate.
    width, height : int
        Canvas size, px.
    freqs_hz, phases_deg : tuple of float
        Each block's nominal flicker frequency and onset phase.
    gamma : float
        Display gamma the pixel values were written with.
    presenter : str
        What presented the frames ("recorder", "window", "probe", ...).
    """

    refresh_hz: float
    width: int
    height: int
    freqs_hz: tuple[float, ...]
    phases_deg: tuple[float, ...]
    gamma: float = 1.0
    presenter: str = ""
    extra: dict[str, object] = field(default_factory=dict)

    @property
    def n_blocks(self) -> int:
        """Number of blocks."""
        return len(self.freqs_hz)


@dataclass(frozen=True)
class FrameLog:
    """A frame log in memory.

    Attributes
    ----------
    meta : FrameLogMeta
    frame : np.ndarray
        Frame counters, shape ``(n,)`` int64.
    t_flip, t_onset : np.ndarray
        Flip times and trial onsets, shape ``(n,)`` float64, s.
    substep : tuple of str
        Substep shown in each frame, length ``n``.
    luminance : np.ndarray
        Measured luminance, shape ``(n, n_blocks)`` float64 in [0, 1].
    """

    meta: FrameLogMeta
    frame: np.ndarray
    t_flip: np.ndarray
    t_onset: np.ndarray
    substep: tuple[str, ...]
    luminance: np.ndarray

    def __len__(self) -> int:
        return int(self.t_flip.shape[0])


class FrameLogWriter:
    """Append presented frames to a frame log file (or any text stream).

    Parameters
    ----------
    target : Path or text stream
        Where to write; a path is opened (and closed by :meth:`close`).
    meta : FrameLogMeta
        Written as the header.
    """

    def __init__(self, target: Path | IO[str], meta: FrameLogMeta) -> None:
        self.meta = meta
        if isinstance(target, (str, Path)):
            self._fh: IO[str] = open(target, "w", encoding="utf-8", newline="\n")  # noqa: SIM115
            self._owns = True
        else:
            self._fh, self._owns = target, False
        self.count = 0
        header = asdict(meta)
        self._fh.write(MAGIC + "\n# " + json.dumps(header) + "\n")
        cols = ",".join(f"lum{i + 1}" for i in range(meta.n_blocks))
        self._fh.write(f"frame,t_flip,t_onset,substep,{cols}\n")

    def append(self, frame: int, t_flip: float, t_onset: float, substep: str,
               luminance: np.ndarray) -> None:
        """Log one presented frame; ``luminance`` has shape ``(n_blocks,)``."""
        lum = np.asarray(luminance, dtype=float)
        if lum.shape != (self.meta.n_blocks,):
            raise ValueError(f"luminance must have shape ({self.meta.n_blocks},), got {lum.shape}")
        vals = ",".join(f"{v:.6f}" for v in lum)
        self._fh.write(f"{frame},{t_flip:.9f},{t_onset:.9f},{substep},{vals}\n")
        self.count += 1

    def flush(self) -> None:
        """Flush buffered rows to the file."""
        self._fh.flush()

    def close(self) -> None:
        """Flush, and close the file if this writer opened it."""
        self._fh.flush()
        if self._owns:
            self._fh.close()

    def __enter__(self) -> FrameLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _parse_meta(line: str, where: str) -> FrameLogMeta:
    try:
        raw = json.loads(line.lstrip("#").strip())
        return FrameLogMeta(
            refresh_hz=float(raw["refresh_hz"]),
            width=int(raw["width"]),
            height=int(raw["height"]),
            freqs_hz=tuple(float(f) for f in raw["freqs_hz"]),
            phases_deg=tuple(float(p) for p in raw["phases_deg"]),
            gamma=float(raw.get("gamma", 1.0)),
            presenter=str(raw.get("presenter", "")),
            extra=dict(raw.get("extra", {})),
        )
    except (ValueError, KeyError, TypeError) as exc:
        raise FrameLogError(f"{where}: line 2: bad header ({exc})") from None


def read_framelog(source: Path | str | IO[str]) -> FrameLog:
    """Read a frame log written by :class:`FrameLogWriter`.

    Raises
    ------
    FrameLogError
        When the file is not a frame log or a row is malformed (naming the line).
    """
    if isinstance(source, (str, Path)):
        where = str(source)
        try:
            text = Path(source).read_text(encoding="utf-8")
        except OSError as exc:
            raise FrameLogError(f"{where}: cannot read: {exc.strerror}") from None
    else:
        where, text = "<stream>", source.read()
    lines = text.splitlines()
    if len(lines) < 3 or lines[0].strip() != MAGIC:
        raise FrameLogError(f"{where}: not a telegrasp frame log (first line must be {MAGIC!r})")
    meta = _parse_meta(lines[1], where)
    n_b = meta.n_blocks
    frames, tf, to, sub, lum = [], [], [], [], []
    for k, line in enumerate(lines[3:], start=4):
        if not line.strip():
            continue
        parts = line.split(",")
        if len(parts) != 4 + n_b:
            raise FrameLogError(f"{where}: line {k}: expected {4 + n_b} fields, got {len(parts)}")
        try:
            frames.append(int(parts[0]))
            tf.append(float(parts[1]))
            to.append(float(parts[2]))
            sub.append(parts[3])
            lum.append([float(v) for v in parts[4:]])
        except ValueError as exc:
            raise FrameLogError(f"{where}: line {k}: {exc}") from None
    return FrameLog(
        meta,
        np.asarray(frames, np.int64),
        np.asarray(tf, float),
        np.asarray(to, float),
        tuple(sub),
        np.asarray(lum, float).reshape(-1, n_b),
    )


def framelog_from_arrays(meta: FrameLogMeta, t_flip: Sequence[float], t_onset: Sequence[float],
                         luminance: np.ndarray, substep: Sequence[str] | None = None,
                         frame: Sequence[int] | None = None) -> FrameLog:
    """Build a :class:`FrameLog` in memory (round-tripped through the text format).

    Going through the writer and reader keeps in-memory logs exactly as
    precise as files (9 decimals of time, 6 of luminance).
    """
    n = len(t_flip)
    buf = io.StringIO()
    w = FrameLogWriter(buf, meta)
    subs = list(substep) if substep is not None else [""] * n
    idx = list(frame) if frame is not None else list(range(n))
    for k in range(n):
        w.append(idx[k], float(t_flip[k]), float(t_onset[k]), subs[k], luminance[k])
    buf.seek(0)
    return read_framelog(buf)
