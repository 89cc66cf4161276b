"""How a benchmark hands over its result: one JSON object as the last line of stdout."""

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
