"""File names of a session's recordings: BIDS-like, numbered by run, never overwritten.

With a subject and a session label a run's files are named as BIDS names
them (https://bids-specification.readthedocs.io, "entities"), so a lab can
file them as they are::

    sub-<subject>_ses-<session>_task-<task>_run-<K>_eeg.xdf
    sub-<subject>_ses-<session>_task-<task>_run-<K>_gui.mkv
    sub-<subject>_ses-<session>_task-<task>_run-<K>_framelog.csv
    sub-<subject>_ses-<session>_task-<task>_run-<K>_summary.json

Without them the first run is ``session.xdf`` (``gui.mkv``,
``gui.framelog.csv``, ``summary.json``), the next ``session-2.xdf``
(``gui-2.mkv``, ...).  Runs are numbered from 1: a new run takes the number
after the highest one in the folder.  :func:`claim_run` creates the run's
recording with ``O_EXCL`` (the caller's ``create``) and takes the next number
when another process got there first, so two sessions started at once into
one folder never share, let alone overwrite, a file.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TypeVar

T = TypeVar("T")

#: A BIDS label: letters and digits only.
_LABEL = re.compile(r"[A-Za-z0-9]+")
#: Runs tried past the highest one found before giving up.
MAX_TRIES = 1000


def check_label(entity: str, value: str) -> str:
    """``value`` if it is a valid BIDS label for ``entity`` (``sub``, ``ses``, ``task``).

    Raises
    ------
    ValueError
        Naming the entity and the value, when it is not letters and digits only.
    """
    if not _LABEL.fullmatch(value):
        raise ValueError(f"{entity} label {value!r} must be letters and digits only "
                         "(BIDS), e.g. 01 or pilot3")
    return value


@dataclass(frozen=True)
class RunLabels:
    """The BIDS entities of a recording: subject, session and task labels.

    Raises
    ------
    ValueError
        When a label is not letters and digits only.
    """

    subject: str
    session: str
    task: str = "grasp"

    def __post_init__(self) -> None:
        check_label("subject", self.subject)
        check_label("session", self.session)
        check_label("task", self.task)

    @property
    def prefix(self) -> str:
        """``sub-<subject>_ses-<session>_task-<task>``."""
        return f"sub-{self.subject}_ses-{self.session}_task-{self.task}"


@dataclass(frozen=True)
class RunFiles:
    """The files of run ``run`` in ``folder``."""

    folder: Path
    run: int
    xdf: Path
    gui_video: Path
    frame_log: Path
    summary: Path

    @property
    def all(self) -> tuple[Path, ...]:
        return (self.xdf, self.gui_video, self.frame_log, self.summary)


def run_files(folder: Path, run: int, labels: RunLabels | None = None) -> RunFiles:
    """The names of run ``run`` (1, 2, ...) in ``folder`` (nothing is created)."""
    if run < 1:
        raise ValueError(f"runs are numbered from 1, got {run}")
    folder = Path(folder)
    if labels is not None:
        stem = f"{labels.prefix}_run-{run}"
        return RunFiles(folder, run, folder / f"{stem}_eeg.xdf", folder / f"{stem}_gui.mkv",
                        folder / f"{stem}_framelog.csv", folder / f"{stem}_summary.json")
    n = "" if run == 1 else f"-{run}"
    return RunFiles(folder, run, folder / f"session{n}.xdf", folder / f"gui{n}.mkv",
                    folder / f"gui{n}.framelog.csv", folder / f"summary{n}.json")


def highest_run(folder: Path, labels: RunLabels | None = None) -> int:
    """The highest run number whose files are in ``folder`` (0: none)."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    if labels is not None:
        pattern = re.compile(re.escape(labels.prefix) + r"_run-(\d+)_")
    else:
        pattern = re.compile(r"(?:session|gui|summary)(?:-(\d+))?\.")
    runs = [0]
    for path in folder.iterdir():
        m = pattern.match(path.name)
        if m:
            runs.append(int(m.group(1) or 1))
    return max(runs)


def claim_run(folder: Path, create: Callable[[Path], T],
              labels: RunLabels | None = None) -> tuple[RunFiles, T]:
    """The next run's files in ``folder`` (created if need be), and its created recording.

    Parameters
    ----------
    create : callable
        Creates the run's XDF file exclusively (``O_EXCL``: raises
        ``FileExistsError`` when it is there) and returns what it made (a
        :class:`~telegrasp.shared.recorder.SessionRecorder`).
    labels : RunLabels, optional
        BIDS names; without them ``session.xdf``, ``session-2.xdf``, ...

    Raises
    ------
    FileExistsError
        When no free run was found in :data:`MAX_TRIES` tries.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    first = highest_run(folder, labels) + 1
    for run in range(first, first + MAX_TRIES):
        files = run_files(folder, run, labels)
        if any(p.exists() for p in files.all):
            continue
        try:
            made = create(files.xdf)
        except FileExistsError:  # another session took this run just now
            continue
        return files, made
    raise FileExistsError(f"no free run in {folder} after {MAX_TRIES} tries")
