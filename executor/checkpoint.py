"""The executor's state file (``telegrasp executor --state PATH``).

The file keeps the simulated world (:class:`~telegrasp.executor.robot.world.WorldState`:
joints, objects, the arm's servo, the hand's grip, the reported facts, the
clock) and the command protocol's bookkeeping (:class:`ProtocolState`: the
epochs of earlier runs and every session's high-water marks), so that an
executor started again after a crash goes on with the same world and runs no
command of before the crash a second time.  It is JSON, indented, with a
format name, a version, the scenario and robot settings it was written for
and a SHA-256 checksum of its contents: a person can read it, and a file that
is damaged, truncated, of another version or of another world is refused with
one line that names it and says what is wrong (:class:`StateFileError`).

:meth:`StateStore.write` replaces the file atomically: the new contents go to
a temporary file in the same folder, which is flushed and fsynced, renamed
over the file, and the folder is fsynced; a crash at any point leaves either
the old file or the new one.  :class:`Checkpointer` does that on a thread of
its own, the newest snapshot winning, so that neither the physics thread nor
the event loop waits for a disk.
"""

from __future__ import annotations

import contextlib
import fcntl
import glob
import hashlib
import json
import logging
import os
import re
import secrets
import tempfile
import threading
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final, Iterable, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from telegrasp.executor.config import ExecutorConfig
from telegrasp.executor.robot.world import WorldState
from telegrasp.shared.scenario import Scenario

log = logging.getLogger(__name__)

#: The ``format`` field of every state file.
FORMAT: Final = "telegrasp-executor-state"
#: The format version this executor writes and reads.
VERSION: Final = 1
#: Epochs of earlier runs kept, so that a new run never takes one of theirs.
PAST_EPOCHS: Final = 256
#: Robot settings that do not change the world (pacing, rendering, the state
#: report's rate, perception and planning), and the scenario's path (its
#: contents are compared instead): a state file is not refused for these.
NOT_THE_WORLD: Final = frozenset({"realtime", "clock_log_s", "raise_priority", "render",
                                   "state_hz", "autonomous", "scenario"})
#: What to do about a refused file, the end of every refusal.
RESET_HINT: Final = "start with --state-reset to discard it and begin a new world"

_EPOCH = re.compile(r"^[0-9a-f]{8}$")
_SID = re.compile(r"^[0-9a-f]{16}$")


class StateFileError(ValueError):
    """A state file that cannot be used; the message is one line naming the file."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MadeFor(_Model):
    """The world a state file belongs to."""

    backend: str = Field(description="Robot backend (executor.backend).")
    scenario_file: str = Field(description="The scenario's path (for a person; not compared).")
    scenario: dict[str, Any] = Field(description="The scenario's contents.")
    robot: dict[str, Any] = Field(
        description="The robot settings, less those that do not change the world "
        "(NOT_THE_WORLD)."
    )

    @classmethod
    def of(cls, config: ExecutorConfig, scenario: Scenario) -> MadeFor:
        """What ``config`` and its ``scenario`` make."""
        robot = config.robot.model_dump(mode="json", exclude=set(NOT_THE_WORLD))
        return cls(backend=config.backend, scenario_file=str(config.robot.scenario),
                   scenario=scenario.model_dump(mode="json"), robot=robot)

    def difference(self, other: MadeFor) -> str | None:
        """``None`` when ``other`` (this executor's) makes the same world, else the first
        difference in words (``other`` is "here", ``self`` "in the file")."""
        for part in ("backend", "scenario", "robot"):
            found = _first_difference(getattr(self, part), getattr(other, part), part)
            if found is not None:
                return found
        return None


class ProtocolState(_Model):
    """What the command protocol carries across a restart (PROTOCOL.md §3, Epoch).

    The new run draws an epoch none of the earlier ones had, so the commander
    sees ``restarted`` and no datagram of an earlier run names the new one;
    and it keeps every session's high-water marks, so that a command seen
    before the restart, sent again with the new epoch, is not run again.
    """

    epoch: str = Field(description="The epoch of the run that wrote the file.")
    past_epochs: list[str] = Field(
        default_factory=list, description=f"The epochs of the runs before it (the last "
        f"{PAST_EPOCHS}, oldest first)."
    )
    sessions: dict[str, tuple[int, int]] = Field(
        default_factory=dict,
        description="Session id -> (last command seq, last heartbeat seq).",
    )

    @field_validator("epoch")
    @classmethod
    def _check_epoch(cls, value: str) -> str:
        if not _EPOCH.match(value):
            raise ValueError(f"an epoch is 8 lower-case hex digits, not {value!r}")
        return value

    @field_validator("past_epochs")
    @classmethod
    def _check_past(cls, value: list[str]) -> list[str]:
        for e in value:
            cls._check_epoch(e)
        return value

    @field_validator("sessions")
    @classmethod
    def _check_sessions(cls, value: dict[str, tuple[int, int]]) -> dict[str, tuple[int, int]]:
        for sid, (seq, hb) in value.items():
            if not _SID.match(sid) or seq < 0 or hb < 0:
                raise ValueError(f"bad session entry {sid!r}: {[seq, hb]}")
        return value

    def epochs(self) -> list[str]:
        """Every epoch the file knows of, the latest last (at most ``PAST_EPOCHS + 1``)."""
        return [*self.past_epochs, self.epoch][-(PAST_EPOCHS + 1):]


class StateDoc(_Model):
    """A state file's contents."""

    format: Literal["telegrasp-executor-state"]
    version: Literal[1]
    written_at: str = Field(description="UTC wall-clock time of the write (for a person).")
    checksum: str = Field(description="sha256: of the canonical JSON of everything else.")
    made_for: MadeFor
    protocol: ProtocolState
    world: WorldState


def new_epoch(past: Iterable[str] = ()) -> str:
    """A random epoch (8 hex digits) that is none of ``past``."""
    taken = set(past)
    while True:
        epoch = secrets.token_hex(4)
        if epoch not in taken:
            return epoch


@dataclass(frozen=True, slots=True)
class Snapshot:
    """What one checkpoint writes: the world, and the protocol's bookkeeping read at the
    same moment (the world holds exactly the commands these marks have seen)."""

    world: WorldState
    protocol: ProtocolState


class StateStore:
    """One state file: load it, check it against this executor's world, write it.

    Parameters
    ----------
    path : Path
        The state file.
    made_for : MadeFor
        This executor's backend, scenario and robot settings.
    """

    def __init__(self, path: Path, made_for: MadeFor) -> None:
        self.path = Path(path)
        self.made_for = made_for
        self._lock_fd: int | None = None

    # ----------------------------------------------------------------- the lock

    def lock(self) -> None:
        """Take the file for this process: two executors writing one world would each
        overwrite the other's.  An advisory lock on ``.NAME.lock`` beside it, which the
        kernel releases when the process dies, ``kill -9`` included.

        Raises
        ------
        StateFileError
            When another process holds it, or the lock file cannot be opened.
        """
        if self._lock_fd is not None:
            return
        lock = self.path.parent / f".{self.path.name}.lock"
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o600)
        except OSError as exc:
            raise StateFileError(f"state file {self.path}: cannot open its lock file {lock} "
                                 f"({exc.strerror or exc})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise StateFileError(f"state file {self.path} is in use by another executor "
                                 f"(it holds {lock}); stop that one first, or give this one "
                                 "another --state file") from None
        self._lock_fd = fd

    def unlock(self) -> None:
        """Let the file go (idempotent)."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    # ----------------------------------------------------------------- reading

    def load(self) -> StateDoc | None:
        """The file's contents, checked; ``None`` when there is no file.

        Raises
        ------
        StateFileError
            When it cannot be read, is not JSON or is truncated, is not a state
            file, has another format version, fails its checksum, was written
            for another scenario or robot, or has a damaged entry.
        """
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise self.refusal(f"cannot be read ({exc.strerror or exc})") from None
        return self.parse(raw)

    def parse(self, raw: bytes) -> StateDoc:
        """Check ``raw`` (a state file's bytes) as :meth:`load` does."""
        if not raw.strip():
            raise self.refusal("is empty")
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise self.refusal("is not text (not UTF-8)") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            body = text.strip()
            if body.startswith("{") and not body.endswith("}"):
                # a state file is one object: it ends with its closing brace
                raise self.refusal(f"is truncated (its {len(raw)} bytes end before the "
                                   "JSON does)") from None
            raise self.refusal(f"is not valid JSON (line {exc.lineno} column {exc.colno}: "
                               f"{exc.msg})") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise self.refusal(f"is not a telegrasp executor state file (no format "
                                f"{FORMAT!r})")
        version = data.get("version")
        if version != VERSION:
            raise self.refusal(f"has format version {version!r}; this executor reads "
                                f"version {VERSION}")
        checksum = data.get("checksum")
        if checksum != _checksum(data):
            raise self.refusal("is damaged: its checksum does not match its contents")
        try:
            made_for = MadeFor.model_validate(data.get("made_for"))
        except ValidationError as exc:
            raise self.refusal(f"is damaged: made_for.{_first_error(exc)}") from None
        different = made_for.difference(self.made_for)
        if different is not None:
            raise self.refusal(f"was written for another world: {different}")
        try:
            return StateDoc.model_validate(data)
        except ValidationError as exc:
            raise self.refusal(f"is damaged: {_first_error(exc)}") from None

    def refusal(self, what: str) -> StateFileError:
        """The error for this file and ``what`` is wrong with it (one line)."""
        return StateFileError(f"state file {self.path} {what}; {RESET_HINT}")

    # ----------------------------------------------------------------- writing

    def encode(self, snapshot: Snapshot) -> bytes:
        """The file's bytes for ``snapshot`` (indented JSON, checksum included)."""
        body: dict[str, Any] = {
            "format": FORMAT,
            "version": VERSION,
            "written_at": datetime.now(UTC).isoformat(timespec="milliseconds"),
            "checksum": "",
            "made_for": self.made_for.model_dump(mode="json"),
            "protocol": snapshot.protocol.model_dump(mode="json"),
            "world": snapshot.world.model_dump(mode="json"),
        }
        body["checksum"] = _checksum(body)
        return (_pretty(body) + "\n").encode("ascii")

    def write(self, snapshot: Snapshot) -> None:
        """Replace the file with ``snapshot`` atomically (see the module doc).

        Raises
        ------
        OSError
            When the folder cannot be written; the old file is left as it was.
        """
        write_atomically(self.path, self.encode(snapshot))

    def remove_leftovers(self) -> list[Path]:
        """Delete temporary files an interrupted write left beside the file; returns them."""
        gone = []
        for tmp in self.path.parent.glob(f".{glob.escape(self.path.name)}.*.tmp"):
            with contextlib.suppress(OSError):
                tmp.unlink()
                gone.append(tmp)
        return gone


def write_atomically(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash leaves the old file or the new one.

    A temporary file in the same folder (so that the rename stays on one file
    system) is written, flushed and fsynced, renamed over ``path``, and the
    folder is fsynced so that the rename itself survives a power cut.  On an
    error the temporary file is removed and ``path`` is untouched.
    """
    folder = path.parent
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    dir_fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


class Checkpointer:
    """Writes snapshots to a :class:`StateStore` on a thread of its own.

    :meth:`offer` hands over a snapshot and returns at once (from any thread:
    the physics thread captures the world); the thread writes the newest one
    it has, so snapshots offered faster than the disk takes them are skipped,
    never queued.  A write that fails is logged (the old file stays) and the
    next one is tried as usual.

    Attributes
    ----------
    writes, failures : int
        Files written, writes that failed.
    last_write_s : float
        Seconds the last write took (encode, write, fsyncs, rename).
    """

    def __init__(self, store: StateStore) -> None:
        self.store = store
        self.writes = 0
        self.failures = 0
        self.last_write_s = 0.0
        self._wake = threading.Condition()
        self._next: Optional[Snapshot] = None
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="executor-state", daemon=False)
        self._thread.start()

    def offer(self, snapshot: Snapshot) -> None:
        """Write ``snapshot`` soon (replacing one offered earlier and not written yet)."""
        with self._wake:
            if self._closing:
                return
            self._next = snapshot
            self._wake.notify()

    def close(self, last: Snapshot | None = None) -> None:
        """Write ``last`` (or what is still waiting) and stop the thread (idempotent)."""
        with self._wake:
            if last is not None and not self._closing:
                self._next = last
            self._closing = True
            self._wake.notify()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join()

    def _run(self) -> None:
        while True:
            with self._wake:
                while self._next is None and not self._closing:
                    self._wake.wait()
                snapshot, self._next = self._next, None
                closing = self._closing
            if snapshot is not None:
                self._write(snapshot)
            if closing and snapshot is None:
                return

    def _write(self, snapshot: Snapshot) -> None:
        t0 = time.perf_counter()
        try:
            self.store.write(snapshot)
        except (OSError, ValueError) as exc:  # a full disk; NaN from a broken physics step
            self.failures += 1
            if self.failures == 1 or self.failures % 100 == 0:
                log.error("cannot write state file %s (%d failures; the file keeps the "
                          "last good world): %s", self.store.path, self.failures, exc)
            return
        self.last_write_s = time.perf_counter() - t0
        self.writes += 1
        log.debug("state file %s written in %.1f ms", self.store.path, self.last_write_s * 1e3)


# ----------------------------------------------------------------------- helpers


def _checksum(body: dict[str, Any]) -> str:
    """``sha256:<hex>`` of the canonical JSON (sorted keys, no spaces) of everything in
    ``body`` but ``checksum``; numbers are compared as JSON writes them."""
    rest = {k: v for k, v in body.items() if k != "checksum"}
    canonical = json.dumps(rest, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return "sha256:" + hashlib.sha256(canonical.encode("ascii")).hexdigest()


def _pretty(value: Any, indent: int = 0) -> str:
    """JSON for a person: one entry a line, indented by two, a short list of numbers or
    names on one line (a position, a quaternion)."""
    if isinstance(value, (dict, list)) and value:
        flat = json.dumps(value, allow_nan=False)
        if isinstance(value, list) and len(flat) <= 160 and not any(
                isinstance(v, (dict, list)) for v in value):
            return flat
        pad = "  " * (indent + 1)
        if isinstance(value, dict):
            items = [f"{pad}{json.dumps(k)}: {_pretty(v, indent + 1)}" for k, v in value.items()]
            return "{\n" + ",\n".join(items) + "\n" + "  " * indent + "}"
        items = [pad + _pretty(v, indent + 1) for v in value]
        return "[\n" + ",\n".join(items) + "\n" + "  " * indent + "]"
    return json.dumps(value, allow_nan=False)


def _first_error(exc: ValidationError) -> str:
    """The first validation error as ``where: what`` (one line)."""
    err = exc.errors()[0]
    where = ".".join(str(part) for part in err["loc"]) or "(top level)"
    return f"{where}: {err['msg']}"


def _first_difference(theirs: Any, ours: Any, where: str) -> str | None:
    """Where ``theirs`` (in the file) and ``ours`` (here) first differ, in words."""
    if isinstance(theirs, dict) and isinstance(ours, dict):
        for key in list(theirs) + [k for k in ours if k not in theirs]:
            if key not in ours:
                return f"{where}.{key} is in the file, not here"
            if key not in theirs:
                return f"{where}.{key} is here, not in the file"
            found = _first_difference(theirs[key], ours[key], f"{where}.{key}")
            if found is not None:
                return found
        return None
    if isinstance(theirs, list) and isinstance(ours, list):
        if len(theirs) != len(ours):
            return f"{where} has {len(theirs)} entries in the file, {len(ours)} here"
        for k, (a, b) in enumerate(zip(theirs, ours, strict=True)):
            found = _first_difference(a, b, f"{where}[{k}]")
            if found is not None:
                return found
        return None
    if theirs != ours:
        return f"{where} is {_short(theirs)} in the file, {_short(ours)} here"
    return None


def _short(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 60 else text[:57] + "..."
