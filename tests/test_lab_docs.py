"""docs/lab.md's marker table is the marker contract (commander/markers.py EVENTS)."""

from __future__ import annotations

import re
from pathlib import Path

from telegrasp.commander.markers import EVENTS

DOC = Path(__file__).resolve().parents[1] / "docs" / "lab.md"
ROW = re.compile(r"^\| `(\w+)` \| (\d+) \| (.+) \|$")


def test_the_docs_marker_table_is_the_event_table() -> None:
    rows = [ROW.match(line) for line in DOC.read_text(encoding="utf-8").splitlines()]
    table = {m.group(1): (int(m.group(2)), m.group(3).replace("\\|", "|"))
             for m in rows if m}
    assert table == EVENTS
