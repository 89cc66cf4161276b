"""Progress bars that read well in a terminal and in a log file.

:func:`progress` is :class:`tqdm.tqdm` with its output on standard error.  In
a terminal it draws the usual bar.  When standard error is not a terminal (a
pipe, a CI log, ``2> file``) a bar redrawn with carriage returns becomes a
garble, so there it writes a plain line instead, at most every
:data:`PLAIN_EVERY_S` seconds, and a last one when it closes.
"""

from __future__ import annotations

import re
import sys
from typing import Any, TextIO

from tqdm import tqdm

#: Least time between two plain progress lines, s.
PLAIN_EVERY_S = 10.0

#: The cursor moves tqdm draws a second bar below the first with (``ESC [ A``).
_CURSOR = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


class _Lines:
    """A file for tqdm that turns each redraw (``\\r...``) into one plain line (two bars at
    once, e.g. a command's and its sweep's, are lines one after the other)."""

    def __init__(self, out: TextIO) -> None:
        self._out = out

    def write(self, s: str) -> int:
        text = _CURSOR.sub("", s.replace("\r", "")).strip()
        if text:
            self._out.write(text + "\n")
        return len(s)

    def flush(self) -> None:
        self._out.flush()


def _is_terminal(out: TextIO) -> bool:
    try:
        return out.isatty()
    except (AttributeError, ValueError):  # closed or not a real file
        return False


def progress(iterable: Any = None, *, file: TextIO | None = None, **kwargs: Any) -> tqdm:
    """A progress bar on ``file`` (standard error): a bar in a terminal, plain lines
    every :data:`PLAIN_EVERY_S` s elsewhere; the other arguments are tqdm's."""
    out = file if file is not None else sys.stderr
    if _is_terminal(out):
        return tqdm(iterable, file=out, **kwargs)
    kwargs.setdefault("mininterval", PLAIN_EVERY_S)
    kwargs.setdefault("ascii", True)
    return tqdm(iterable, file=_Lines(out), dynamic_ncols=False, ncols=80, **kwargs)
