"""Session recording to XDF 1.0, written incrementally.

Every session (demo, commander, calibration) writes its EEG, markers (trial
onsets, decisions), commands and replies, and robot state to one ``.xdf``
file, the ecosystem's open format (pyxdf, EEGLAB, MNE, LabRecorder read it).
Samples are buffered and written at least every ``flush_s`` seconds, each
batch as one ``write`` of whole chunks followed by ``fsync``, so a killed
process loses at most the last ``flush_s`` of data; pyxdf reads such a file
(stream footers are simply missing).

A write that fails (a full disk, a file size limit, a filesystem remounted
read-only, an I/O error) may have put part of its batch on disk: the file is
cut back to the end of the last complete batch before anything else is
written, so it stays readable up to there and a later write never follows a
half chunk (pyxdf would read garbage from it on).  The batch stays in memory,
bounded by ``max_pending_bytes`` (the oldest samples of the largest stream go
first, so markers outlive EEG), and is written when the disk takes it again.
The failure is logged once and readable as :attr:`SessionRecorder.failure`,
for a status line.

Every stream gets ClockOffset chunks as LabRecorder writes them (the time of
the measurement and the offset to add to the stream's timestamps): one with
its header, then every ``offset_every_s`` with the flushes, and one at close.
All streams of a session are stamped on this host's clock, so the offset is
always 0; with them pyxdf's ``synchronize_clocks`` (its default) has what it
expects and does not warn that segments and clock segments differ.

A stream's header carries, per channel, its label, type and unit, and may
carry more description (``StreamInfo.desc_xml``): the EEG stream
(:func:`eeg_stream_info`) keeps the unit the amplifier sent and the
source's own stream header beside the volts it stores.

The chunk encoders (:func:`chunk`, :func:`samples_chunk`, ...) are pure
functions of their arguments; :class:`SessionRecorder` adds the file, a lock
(EEG threads and the event loop push concurrently) and the flush timer.
"""

from __future__ import annotations

import logging
import os
import socket
import struct
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Optional, Sequence, Union
from xml.etree import ElementTree
from xml.sax.saxutils import escape

import numpy as np

#: XDF chunk tags
FILE_HEADER, STREAM_HEADER, SAMPLES, CLOCK_OFFSET, BOUNDARY, STREAM_FOOTER = 1, 2, 3, 4, 5, 6
BOUNDARY_UUID = bytes(
    [0x43, 0xA5, 0x46, 0xDC, 0xCB, 0xF5, 0x41, 0x0F, 0xB3, 0x0E, 0xD5, 0x46, 0x73, 0x83, 0xCB, 0xE4]
)
Format = Literal["float32", "double64", "int32", "string"]
_DTYPES = {"float32": "<f4", "double64": "<f8", "int32": "<i4"}

log = logging.getLogger(__name__)

#: Default bound on samples held in memory while the disk refuses writes (about an
#: hour of 9-channel EEG at 250 Hz).
MAX_PENDING_BYTES = 64 * 2**20
#: While writes fail, the flush timer retries this often at most, s (a retry
#: encodes everything pending again).
RETRY_S = 2.0
#: ClockOffset chunks are written this often (with a flush), s; LabRecorder measures every 5 s.
OFFSET_EVERY_S = 5.0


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


def clock_offset_chunk(stream_id: int, collection_time: float, offset: float = 0.0) -> bytes:
    """A ClockOffset chunk: when the offset was measured and the offset, s (as LabRecorder)."""
    return chunk(CLOCK_OFFSET, struct.pack("<Idd", stream_id, collection_time, offset))


@dataclass(frozen=True)
class StreamInfo:
    """A stream's header fields (the ``<info>`` of its StreamHeader).

    Attributes
    ----------
    labels, types, units : tuple of str
        Per channel (each empty, or one entry per channel); ``unit`` is every
        channel's unit where ``units`` is empty.
    desc_xml : str
        Well-formed XML elements appended inside ``<desc>``, after ``<channels>``.
    """

    name: str
    type: str
    channel_count: int
    nominal_srate: float  # Hz; 0 for irregular streams (markers, commands)
    channel_format: Format
    labels: tuple[str, ...] = ()
    unit: str = ""
    source_id: str = ""
    types: tuple[str, ...] = ()
    units: tuple[str, ...] = ()
    desc_xml: str = ""

    def check(self) -> None:
        """Refuse per-channel fields of the wrong length and a malformed ``desc_xml``.

        Raises
        ------
        ValueError
            Naming the stream and what is wrong.
        """
        for what, values in (("labels", self.labels), ("types", self.types),
                             ("units", self.units)):
            if values and len(values) != self.channel_count:
                raise ValueError(f"{self.name}: {len(values)} {what} for "
                                 f"{self.channel_count} channels")
        if self.desc_xml:
            try:
                ElementTree.fromstring(f"<desc>{self.desc_xml}</desc>")
            except ElementTree.ParseError as exc:
                raise ValueError(f"{self.name}: desc_xml is not well-formed XML ({exc})") from None

    def channels_xml(self) -> str:
        """The ``<channel>`` elements: one per channel where any per-channel field is given."""
        if not (self.labels or self.types or self.units or self.unit):
            return ""
        out = []
        for i in range(self.channel_count):
            unit = self.units[i] if self.units else self.unit
            out.append(
                "<channel>"
                + (f"<label>{escape(self.labels[i])}</label>" if self.labels else "")
                + (f"<type>{escape(self.types[i])}</type>" if self.types else "")
                + (f"<unit>{escape(unit)}</unit>" if unit else "")
                + "</channel>")
        return "".join(out)

    def header_xml(self, session_id: str, created_at: float) -> str:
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
            f"<desc><channels>{self.channels_xml()}</channels>{self.desc_xml}</desc></info>"
        )


def source_header_xml(header: str) -> str:
    """``<source_header>`` holding a source's own stream header (e.g. pylsl ``as_xml()``).

    A well-formed header is nested as XML (without its ``<?xml?>`` declaration),
    so readers see its fields; anything else is kept as escaped text.
    """
    try:
        root = ElementTree.fromstring(header.strip())
    except ElementTree.ParseError:
        return f"<source_header>{escape(header)}</source_header>"
    return f"<source_header>{ElementTree.tostring(root, encoding='unicode')}</source_header>"


def eeg_stream_info(source: Any) -> StreamInfo:
    """The recording's EEG stream for an EEG source's description: volts, float32.

    Parameters
    ----------
    source : SourceInfo-like
        ``name``, ``ch_names``, ``rate`` and ``source_id``, and where the source
        has them ``unit_in`` (the unit the amplifier sent, e.g. ``"microvolts"``;
        the samples reach the recording scaled to volts), ``header_xml`` (the
        source's own stream header) and ``ch_types`` (per channel; ``EEG`` by default).

    Returns
    -------
    StreamInfo
        Every channel labelled ``volts``; ``<unit_in>`` and ``<source_header>``
        (when the source has a header) in the description.
    """
    names = tuple(source.ch_names)
    n = len(names)
    types = tuple(getattr(source, "ch_types", ()) or ()) or ("EEG",) * n
    unit_in = getattr(source, "unit_in", "") or "volts"
    header = getattr(source, "header_xml", "") or ""
    desc = f"<unit_in>{escape(unit_in)}</unit_in>" + (source_header_xml(header) if header else "")
    return StreamInfo(source.name or "EEG", "EEG", n, float(source.rate), "float32", names,
                      source_id=source.source_id, types=types, units=("volts",) * n,
                      desc_xml=desc)


@dataclass
class _Stream:
    info: StreamInfo
    pending_t: list[np.ndarray] = field(default_factory=list)
    pending_v: list[object] = field(default_factory=list)
    pending_bytes: list[int] = field(default_factory=list)  # estimated, per pending block
    pending_total: int = 0
    # of what is on disk, for the footer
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
    max_pending_bytes : int
        Most bytes of samples kept in memory while writes fail; beyond it the
        oldest samples of the largest stream are dropped (and counted).
    offset_every_s : float
        How often every stream gets a ClockOffset chunk (offset 0: one clock), s.

    Raises
    ------
    OSError
        When the file cannot be created or its header not written.
    """

    def __init__(
        self,
        path: Path,
        session_id: str = "",
        flush_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        max_pending_bytes: int = MAX_PENDING_BYTES,
        offset_every_s: float = OFFSET_EVERY_S,
    ) -> None:
        if flush_s <= 0:
            raise ValueError(f"flush_s must be > 0, got {flush_s}")
        if offset_every_s <= 0:
            raise ValueError(f"offset_every_s must be > 0, got {offset_every_s}")
        if max_pending_bytes <= 0:
            raise ValueError(f"max_pending_bytes must be > 0, got {max_pending_bytes}")
        self.path = Path(path)
        self.session_id = session_id
        self.flush_s = flush_s
        self.max_pending_bytes = max_pending_bytes
        self.offset_every_s = offset_every_s
        self._clock = clock
        self._lock = threading.Lock()
        self._streams: list[_Stream] = []
        self._headers: list[bytes] = []  # stream headers not on disk yet
        self._pending_bytes = 0
        self._closed = False
        self._end = 0  # the file is whole up to here: the end of the last complete write
        self._dirty = False  # bytes of a failed write may lie beyond _end
        self._error: Optional[str] = None  # why writes fail now
        self._dropped = 0
        self._drop_reason = ""
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        header = (
            f'<?xml version="1.0"?><info><version>1.0</version><datetime>{stamp}</datetime></info>'
        )
        try:
            self._commit(b"XDF:" + chunk(FILE_HEADER, header.encode()))
        except OSError as exc:
            os.close(self._fd)
            self.path.unlink(missing_ok=True)
            raise OSError(exc.errno, f"cannot write the recording {self.path}: "
                          f"{exc.strerror or exc}") from exc
        self._last_flush = clock()
        self._last_offsets = clock()  # when the streams' clock offsets were last written
        self._timer_stop = threading.Event()
        self._timer = threading.Thread(target=self._flush_loop, name="xdf-flush", daemon=True)
        self._timer.start()

    @property
    def failure(self) -> Optional[str]:
        """Why the recording is failing or incomplete, for a status line; None when all is well.

        Set while writes fail (the reason, e.g. "No space left on device"); it
        stays set once samples had to be dropped, since the file then lacks them.
        """
        error = self._error
        if self._dropped:
            lost = f"{self._dropped} samples dropped"
            return f"{error} ({lost})" if error else f"{lost} ({self._drop_reason})"
        return error

    def add_stream(self, info: StreamInfo) -> int:
        """Declare a stream; returns its id for :meth:`push`.

        Its header is written at once (or, while the disk refuses, with the next batch).
        """
        info.check()
        with self._lock:
            self._check_open()
            sid = len(self._streams) + 1
            self._streams.append(_Stream(info))
            now = self._clock()
            xml = info.header_xml(self.session_id, now).encode("utf-8")
            self._headers.append(chunk(STREAM_HEADER, struct.pack("<I", sid) + xml)
                                 + clock_offset_chunk(sid, now))
            self._flush_locked()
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
                rows = [list(r) for r in values]  # type: ignore[attr-defined]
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
            if s.info.channel_format == "string":
                size = sum(9 + sum(len(str(x)) + 5 for x in row) for row in rows)
            else:
                size = len(ts) * (9 + 8 * s.info.channel_count)
            s.pending_t.append(ts)
            s.pending_v.append(v)
            s.pending_bytes.append(size)
            s.pending_total += size
            self._pending_bytes += size
            if self._pending_bytes > self.max_pending_bytes:
                self._drop_oldest()

    def marker(self, stream_id: int, text: str, timestamp: float) -> None:
        """Push one string sample (a marker, a command, a reply)."""
        self.push(stream_id, [[text]], [timestamp])

    def flush(self) -> bool:
        """Write everything pending as whole chunks, in one write, then fsync.

        Returns True when nothing is left pending.  A failed write is not
        raised: it is undone, logged (once until writes work again) and shown
        by :attr:`failure`, and the data stays pending for the next flush.
        """
        with self._lock:
            if self._closed:
                return True
            return self._flush_locked()

    def close(self) -> None:
        """Flush, write stream footers and close the file (idempotent).

        On a disk that still refuses writes the file ends at its last complete
        chunk; what could not be written is logged as lost.
        """
        self._timer_stop.set()
        if self._timer.is_alive() and threading.current_thread() is not self._timer:
            self._timer.join(5)
        with self._lock:
            if self._closed:
                return
            if not self._flush_locked():
                self._lose_pending()
                os.close(self._fd)
                self._closed = True
                return
            now = self._clock()
            footers = [clock_offset_chunk(sid, now) for sid in range(1, len(self._streams) + 1)]
            for sid, s in enumerate(self._streams, 1):
                xml = (
                    '<?xml version="1.0"?><info>'
                    f"<first_timestamp>{s.first if s.first is not None else 0}</first_timestamp>"
                    f"<last_timestamp>{s.last if s.last is not None else 0}</last_timestamp>"
                    f"<sample_count>{s.count}</sample_count></info>"
                )
                footers.append(chunk(STREAM_FOOTER, struct.pack("<I", sid) + xml.encode()))
            try:
                self._commit(b"".join(footers))
            except OSError as exc:
                # footers are optional in XDF: the file reads without them
                self._failed(exc)
                log.warning("recording %s: stream footers not written", self.path)
            os.close(self._fd)
            self._closed = True

    def __enter__(self) -> "SessionRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # internals -------------------------------------------------------------------
    def _flush_locked(self) -> bool:
        parts = list(self._headers)
        now = self._clock()
        offsets_due = now - self._last_offsets >= self.offset_every_s
        for sid, s in enumerate(self._streams, 1):
            if not s.pending_t:
                continue
            ts = np.concatenate(s.pending_t)
            if s.info.channel_format == "string":
                rows = [row for block in s.pending_v for row in block]  # type: ignore[attr-defined]
                parts.append(samples_chunk(sid, "string", ts, rows))
            else:
                vals: np.ndarray = np.concatenate(s.pending_v)  # type: ignore[arg-type]
                parts.append(samples_chunk(sid, s.info.channel_format, ts, vals))
        ok = True
        if len(parts) > len(self._headers):
            parts.append(chunk(BOUNDARY, BOUNDARY_UUID))
        if offsets_due:
            parts += [clock_offset_chunk(sid, now) for sid in range(1, len(self._streams) + 1)]
        if parts:
            try:
                self._commit(b"".join(parts))
            except OSError as exc:
                self._failed(exc)
                ok = False
            else:
                self._written()
                if offsets_due:
                    self._last_offsets = now
        self._last_flush = self._clock()
        return ok

    def _written(self) -> None:
        """(lock held) Everything pending is on disk now."""
        self._headers.clear()
        for s in self._streams:
            if s.pending_t:
                s.first = float(s.pending_t[0][0]) if s.first is None else s.first
                s.last = float(s.pending_t[-1][-1])
                s.count += sum(len(t) for t in s.pending_t)
            s.pending_t.clear()
            s.pending_v.clear()
            s.pending_bytes.clear()
            s.pending_total = 0
        self._pending_bytes = 0
        if self._error is not None:
            log.warning("recording %s: writing again (%s before)", self.path, self._error)
            self._error = None

    def _failed(self, exc: OSError) -> None:
        """(lock held) A write failed and was undone: say so once per outage."""
        reason = exc.strerror or str(exc)
        if self._error is None:
            log.error("recording %s: write failed (%s); the file ends at its last complete "
                      "chunk, new data waits in memory (up to %d MiB) and is retried",
                      self.path, reason, self.max_pending_bytes // 2**20)
        self._error = reason

    def _drop_oldest(self) -> None:
        """(lock held) Drop the oldest pending blocks of the largest streams until under bound."""
        dropped = 0
        while self._pending_bytes > self.max_pending_bytes:
            s = max(self._streams, key=lambda st: st.pending_total)
            if sum(len(st.pending_t) for st in self._streams) <= 1:
                break  # one block above the bound on its own: it goes with the next write
            dropped += len(s.pending_t.pop(0))
            s.pending_v.pop(0)
            size = s.pending_bytes.pop(0)
            s.pending_total -= size
            self._pending_bytes -= size
        if dropped:
            if not self._dropped:
                log.error("recording %s: over %d MiB waiting for the disk; dropping the "
                          "oldest samples", self.path, self.max_pending_bytes // 2**20)
            self._dropped += dropped
            self._drop_reason = self._error or "the disk did not keep up"

    def _lose_pending(self) -> None:
        """(lock held) At close on a refusing disk: count what stays unwritten."""
        lost = sum(len(t) for s in self._streams for t in s.pending_t)
        log.error("recording %s: %d samples lost (%s); the file ends at its last complete chunk",
                  self.path, lost, self._error)

    def _flush_loop(self) -> None:
        while not self._timer_stop.wait(self.flush_s / 2):
            with self._lock:
                if self._closed:
                    return
                wait = self.flush_s / 2 if self._error is None else max(self.flush_s, RETRY_S)
                if self._clock() - self._last_flush >= wait:
                    self._flush_locked()

    def _commit(self, data: bytes) -> None:
        """Append ``data`` at the end of the last complete write and fsync, or undo it.

        Raises
        ------
        OSError
            When the write (or fsync) failed.  The file is cut back to the last
            complete write; when even that fails, it is cut back before the next
            try, so nothing is ever written after part of a chunk.
        """
        try:
            if self._dirty:
                os.ftruncate(self._fd, self._end)
                self._dirty = False
            view = memoryview(data)
            at = self._end
            self._dirty = True
            while view:
                # at an explicit offset: a short write moved no file position to undo
                n = os.pwrite(self._fd, view, at)
                at += n
                view = view[n:]
            os.fsync(self._fd)
        except OSError:
            try:
                os.ftruncate(self._fd, self._end)
                self._dirty = False
            except OSError:
                pass
            raise
        self._end = at
        self._dirty = False

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"recording {self.path} is closed")
