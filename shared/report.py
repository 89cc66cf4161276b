"""How a command hands over its result as JSON.

A benchmark prints one JSON object as the last line of stdout
(:func:`emit_json`).  Every other command's ``--json`` takes a path, ``-``
meaning standard output (:func:`write_json`): the same option means the same
thing everywhere.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def emit_json(result: dict[str, Any], json_path: Path | None = None) -> None:
    """Print ``result`` as one line of JSON on stdout; with ``json_path`` also write it there
    (indented, for people), creating the folder."""
    if json_path is not None:
        json_path = Path(json_path)
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    print(json.dumps(result), flush=True)


def write_json(result: Any, target: str | Path) -> None:
    """``--json TARGET``: ``result`` indented into the file ``target`` (its folder made),
    or as one line on standard output for ``-``.

    Raises
    ------
    OSError
        When the file cannot be written.
    """
    if str(target) == "-":
        print(json.dumps(result), flush=True)
        return
    path = Path(target)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
