"""Session recording to XDF 1.0, written incrementally.

Every session (demo, commander, calibration) writes its EEG, markers (trial
onsets, decisions), commands and replies, and robot state to one ``.xdf``
file, the ecosystem's open format (pyxdf, EEGLAB, MNE, LabRecorder read it).
Samples are buffered and written at least every ``flush_s`` seconds, each
batch as one ``write`` of whole chunks followed by ``fsync``, so a killed
process loses at most the last ``flush_s`` of data and never leaves a chunk
half written; pyxdf reads such a file (stream footers are simply missing).

The chunk encoders (:func:`chunk`, :func:`samples_chunk`, ...) are pure
functions of their arguments; :class:`SessionRecorder` adds the file, a lock
(EEG threads and the event loop push concurrently) and the flush timer.
"""

from __future__ import annotations

import os
import socket
import struct
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal, Optional, Sequence, Union
from xml.sax.saxutils import escape

import numpy as np

#: XDF chunk tags
FILE_HEADER, STREAM_HEADER, SAMPLES, CLOCK_OFFSET, BOUNDARY, STREAM_FOOTER = 1, 2, 3, 4, 5, 6
BOUNDARY_UUID = bytes(
    [0x43, 0xA5, 0x46, 0xDC, 0xCB, 0xF5, 0x41, 0x0F, 0xB3, 0x0E, 0xD5, 0x46, 0x73, 0x83, 0xCB, 0xE4]
)
Format = Literal["float32", "double64", "int32", "string"]
_DTYPES = {"float32": "<f4", "double64": "<f8", "int32": "<i4"}


def varlen(n: int) -> bytes:
    """XDF variable-length integer: 1, 4 or 8 length bytes."""
    if n < 256:
        return struct.pack("<BB", 1, n)
    if n < 2**32:
        return struct.pack("<BI", 4, n)
    return struct.pack("<BQ", 8, n)


def chunk(tag: int, content: bytes) -> bytes:
    """One chunk: [NumLengthBytes][Length][Tag][Content]; Length counts tag and content."""
    return varlen(len(content) + 2) + struct.pack("<H", tag) + content


def samples_chunk(
    stream_id: int,
    fmt: Format,
    timestamps: np.ndarray,
    values: Union[np.ndarray, Sequence[Sequence[str]]],
) -> bytes:
    """A Samples chunk.

    Parameters
    ----------
    timestamps : ndarray, shape (n_samples,)
        Seconds on the session clock.
    values : ndarray, shape (n_samples, n_channels), or rows of strings
        Numeric samples (cast to ``fmt``) or, for ``string`` streams, one
        sequence of ``n_channels`` strings per sample.
    """
    n = len(timestamps)
    out = [struct.pack("<I", stream_id), varlen(n)]
    if fmt == "string":
        for t, row in zip(timestamps, values, strict=True):
            out.append(struct.pack("<Bd", 8, float(t)))
            for value in row:
                data = str(value).encode("utf-8")
                out.append(varlen(len(data)) + data)
    else:
        arr = np.ascontiguousarray(values, dtype=_DTYPES[fmt])
        if arr.ndim != 2 or arr.shape[0] != n:
            raise ValueError(f"values shape {arr.shape} does not match {n} timestamps")
        # per sample: [TimestampBytes=8][timestamp][values]; build it in one structured array
        rec = np.empty(n, dtype=[("tb", "u1"), ("t", "<f8"), ("v", arr.dtype, (arr.shape[1],))])
        rec["tb"] = 8
        rec["t"] = timestamps
        rec["v"] = arr
        out.append(rec.tobytes())
    return chunk(SAMPLES, b"".join(out))


@dataclass(frozen=True)
class StreamInfo:
    """A stream's header fields (the ``<info>`` of its StreamHeader)."""

    name: str
    type: str
    channel_count: int
    nominal_srate: float  # Hz; 0 for irregular streams (markers, commands)
    channel_format: Format
    labels: tuple[str, ...] = ()
    unit: str = ""
    source_id: str = ""

    def header_xml(self, session_id: str, created_at: float) -> str:
        channels = "".join(
            f"<channel><label>{escape(label)}</label>"
            + (f"<unit>{escape(self.unit)}</unit>" if self.unit else "")
            + "</channel>"
            for label in self.labels
        )
        return (
            '<?xml version="1.0"?><info>'
            f"<name>{escape(self.name)}</name><type>{escape(self.type)}</type>"
            f"<channel_count>{self.channel_count}</channel_count>"
            f"<nominal_srate>{self.nominal_srate}</nominal_srate>"
            f"<channel_format>{self.channel_format}</channel_format>"
            f"<source_id>{escape(self.source_id or self.name)}</source_id>"
            f"<version>1.1</version><created_at>{created_at}</created_at>"
            f"<uid>{uuid.uuid4()}</uid><session_id>{escape(session_id)}</session_id>"
            f"<hostname>{escape(socket.gethostname())}</hostname>"
            f"<desc><channels>{channels}</channels></desc></info>"
        )


@dataclass
class _Stream:
    info: StreamInfo
    pending_t: list[np.ndarray] = field(default_factory=list)
    pending_v: list[object] = field(default_factory=list)
    first: Optional[float] = None
    last: Optional[float] = None
    count: int = 0


class SessionRecorder:
    """Write one session to an XDF file, incrementally.

    Parameters
    ----------
    path : Path
        The ``.xdf`` file (created; an existing file is refused, never overwritten).
    session_id : str
        Written into every stream header.
    flush_s : float
        Longest time pushed data waits in memory, s.
    clock : callable
        The session clock (seconds); timestamps pushed must use the same one.
    """

    def __init__(
        self,
        path: Path,
        session_id: str = "",
        flush_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if flush_s <= 0:
            raise ValueError(f"flush_s must be > 0, got {flush_s}")
        self.path = Path(path)
        self.session_id = session_id
        self.flush_s = flush_s
        self._clock = clock
        self._lock = threading.Lock()
        self._streams: list[_Stream] = []
        self._closed = False
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        header = (
            f'<?xml version="1.0"?><info><version>1.0</version><datetime>{stamp}</datetime></info>'
        )
        self._write(b"XDF:" + chunk(FILE_HEADER, header.encode()))
        self._last_flush = clock()
        self._timer_stop = threading.Event()
        self._timer = threading.Thread(target=self._flush_loop, name="xdf-flush", daemon=True)
        self._timer.start()

    def add_stream(self, info: StreamInfo) -> int:
        """Declare a stream; returns its id for :meth:`push`. Its header is written at once."""
        if info.labels and len(info.labels) != info.channel_count:
            raise ValueError(
                f"{info.name}: {len(info.labels)} labels for {info.channel_count} channels"
            )
        with self._lock:
            self._check_open()
            sid = len(self._streams) + 1
            self._streams.append(_Stream(info))
            xml = info.header_xml(self.session_id, self._clock()).encode("utf-8")
            self._write(chunk(STREAM_HEADER, struct.pack("<I", sid) + xml))
        return sid

    def push(
        self, stream_id: int, values: object, timestamps: Sequence[float] | np.ndarray
    ) -> None:
        """Queue samples: ``values`` shaped (n_samples, n_channels), or rows of strings.

        Raises
        ------
        ValueError
            For an unknown stream, a wrong channel count, or timestamps that do
            not match the samples.
        """
        ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        with self._lock:
            self._check_open()
            if not 1 <= stream_id <= len(self._streams):
                raise ValueError(f"unknown stream id {stream_id}")
            s = self._streams[stream_id - 1]
            if s.info.channel_format == "string":
                rows = [list(r) for r in values]  # type: ignore[union-attr]
                if len(rows) != len(ts) or any(len(r) != s.info.channel_count for r in rows):
                    raise ValueError(
                        f"{s.info.name}: expected {len(ts)} rows of {s.info.channel_count} strings"
                    )
                v: object = rows
            else:
                arr = np.asarray(values, dtype=np.float64)
                if arr.ndim == 1 and s.info.channel_count == 1:
                    arr = arr[:, None]
                if arr.shape != (len(ts), s.info.channel_count):
                    raise ValueError(
                        f"{s.info.name}: samples shaped {arr.shape}, "
                        f"expected ({len(ts)}, {s.info.channel_count})"
                    )
                v = arr
            if len(ts) == 0:
                return
            s.pending_t.append(ts)
            s.pending_v.append(v)
            s.first = float(ts[0]) if s.first is None else s.first
            s.last = float(ts[-1])
            s.count += len(ts)

    def marker(self, stream_id: int, text: str, timestamp: float) -> None:
        """Push one string sample (a marker, a command, a reply)."""
        self.push(stream_id, [[text]], [timestamp])

    def flush(self) -> None:
        """Write everything pending as whole chunks, in one write, then fsync."""
        with self._lock:
            if self._closed:
                return
            self._flush_locked()

    def close(self) -> None:
        """Flush, write stream footers and close the file (idempotent)."""
        self._timer_stop.set()
        if self._timer.is_alive() and threading.current_thread() is not self._timer:
            self._timer.join(5)
        with self._lock:
            if self._closed:
                return
            self._flush_locked()
            footers = []
            for sid, s in enumerate(self._streams, 1):
                xml = (
                    '<?xml version="1.0"?><info>'
                    f"<first_timestamp>{s.first if s.first is not None else 0}</first_timestamp>"
                    f"<last_timestamp>{s.last if s.last is not None else 0}</last_timestamp>"
                    f"<sample_count>{s.count}</sample_count></info>"
                )
                footers.append(chunk(STREAM_FOOTER, struct.pack("<I", sid) + xml.encode()))
            self._write(b"".join(footers))
            os.fsync(self._fd)
            os.close(self._fd)
            self._closed = True

    def __enter__(self) -> "SessionRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # internals -------------------------------------------------------------------
    def _flush_locked(self) -> None:
        parts = []
        for sid, s in enumerate(self._streams, 1):
            if not s.pending_t:
                continue
            ts = np.concatenate(s.pending_t)
            if s.info.channel_format == "string":
                rows = [row for block in s.pending_v for row in block]  # type: ignore[attr-defined]
                parts.append(samples_chunk(sid, "string", ts, rows))
            else:
                vals = np.concatenate(s.pending_v)  # type: ignore[arg-type]
                parts.append(samples_chunk(sid, s.info.channel_format, ts, vals))
        if parts:
            parts.append(chunk(BOUNDARY, BOUNDARY_UUID))
            self._write(b"".join(parts))  # raises on a full disk: pending data stays queued
            os.fsync(self._fd)
            for s in self._streams:
                s.pending_t.clear()
                s.pending_v.clear()
        self._last_flush = self._clock()

    def _flush_loop(self) -> None:
        while not self._timer_stop.wait(self.flush_s / 2):
            try:
                with self._lock:
                    if self._closed:
                        return
                    if self._clock() - self._last_flush >= self.flush_s / 2:
                        self._flush_locked()
            except OSError:  # disk full, say: keep the data in memory and try again
                continue

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"recording {self.path} is closed")
