"""Logging set-up for every command and child process: one format, level by flag."""

from __future__ import annotations

import logging
from typing import TextIO

LEVELS = ("debug", "info", "warning", "error")

#: Without a prefix: ``12:00:01 INFO    telegrasp.executor.runner: ...``.
FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"

#: With a prefix (processes logging beside each other): milliseconds and the
#: process's name, ``12:00:01.234 executor INFO    telegrasp...: ...``.
PREFIXED_FORMAT = "%(asctime)s.%(msecs)03d {prefix} %(levelname)-7s %(name)s: %(message)s"

DATEFMT = "%H:%M:%S"

#: Marks the handler :func:`setup_logging` installed.
_OURS = "_telegrasp_setup"


def level_number(level: str | int) -> int:
    """A ``--log-level`` name (or a ``logging`` level number) as a level number.

    Raises
    ------
    ValueError
        When ``level`` is not one of :data:`LEVELS`.
    """
    if isinstance(level, int):
        return level
    if level not in LEVELS:
        raise ValueError(f"--log-level {level!r}: choose one of {', '.join(LEVELS)}")
    return int(getattr(logging, level.upper()))


def setup_logging(level: str | int = "info", prefix: str | None = None,
                  stream: TextIO | None = None) -> None:
    """Log to ``stream`` (default stderr) in the one format of the project.

    The first call installs the handler; a later one only sets the level (the
    root app sets every command up at ``warning``, and a command with a
    ``--log-level`` or ``--verbose`` flag calls it again with that).  When the
    root logger has handlers that are not this function's (a test harness),
    it leaves them and the level alone, like :func:`logging.basicConfig`.

    Parameters
    ----------
    level : str or int
        ``debug``, ``info``, ``warning`` or ``error`` (a command's
        ``--log-level``), or a ``logging`` level number (a child process is
        handed its parent's).
    prefix : str, optional
        Names the process in every line (``executor``, ``video-encoder``), for
        processes whose logs interleave on one terminal; adds milliseconds.
    stream : file, optional
        Where to write (default: ``sys.stderr``).

    Raises
    ------
    ValueError
        When ``level`` is not one of :data:`LEVELS`.
    """
    number = level_number(level)
    root = logging.getLogger()
    if any(getattr(h, _OURS, False) for h in root.handlers):
        root.setLevel(number)
        return
    if root.handlers:
        return
    fmt = FORMAT if prefix is None else PREFIXED_FORMAT.format(prefix=prefix)
    handler = logging.StreamHandler(stream)
    handler.setFormatter(logging.Formatter(fmt, DATEFMT))
    setattr(handler, _OURS, True)
    root.addHandler(handler)
    root.setLevel(number)
