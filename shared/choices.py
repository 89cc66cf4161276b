"""Command-line options that take one of a fixed set of words.

``typer.Option(default, "--decoder", **choice(DECODERS))`` lists the choices in
the help (``--decoder [cca|fbcca|...]``), refuses any other word before the
command starts (exit 2, one line naming the choices), and offers the choices
to shell completion.  The value stays a plain string.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from telegrasp.shared.logs import LEVELS as LOG_LEVELS  # every command's --log-level

__all__ = ["LOG_LEVELS", "choice"]


def choice(values: Sequence[str]) -> dict[str, Any]:
    """Keyword arguments for ``typer.Option`` that restrict it to ``values``."""
    words = tuple(values)

    def check(value: str | None) -> str | None:
        if value is None or value in words:
            return value
        import typer

        raise typer.BadParameter(f"{value!r} is not one of {', '.join(words)}")

    def complete(incomplete: str) -> list[str]:
        return [w for w in words if w.startswith(incomplete)]

    callback: Callable[[str | None], str | None] = check
    return {"metavar": "[" + "|".join(words) + "]", "callback": callback,
            "autocompletion": complete}
