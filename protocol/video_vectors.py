"""Render ``protocol/video_vectors.json`` as the video-hello vectors of PROTOCOL.md §10.

``python -m telegrasp.protocol.video_vectors`` rewrites the section between its markers in
``protocol/PROTOCOL.md``; a test checks that the section is up to date.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from telegrasp.protocol.vectors import write_section

HERE = Path(__file__).resolve().parent
BEGIN, END = "<!-- video-vectors:begin -->", "<!-- video-vectors:end -->"


def _shown(text: str) -> str:
    return "`" + json.dumps(text)[1:-1].replace("`", "'").replace("|", "\\|") + "`"


def load() -> dict[str, Any]:
    """The vectors file as plain data."""
    doc: dict[str, Any] = json.loads((HERE / "video_vectors.json").read_text())
    return doc


def render() -> str:
    """The markdown of the vectors, markers included."""
    doc = load()
    lines = [
        BEGIN,
        "",
        f"Tags use the key `{doc['key']}` (ASCII bytes); `\\n` is the LF ending each line.",
        "",
        "#### Conversations",
        "",
    ]
    for c in doc["conversations"]:
        lines += [
            f"**{c['name']}** (server nonce `{c['snonce']}`, client nonce `{c['cnonce']}`):",
            "",
            "```",
            f"S: {c['hello']}".rstrip("\n"),
            f"C: {c['auth']}".rstrip("\n"),
            f"S: {c['answer']}".rstrip("\n"),
            "```",
            "",
        ]
    lines += [
        "#### AUTH lines a server with server nonce `snonce` refuses (closes at once)",
        "",
        "| name | snonce | AUTH line | reason |",
        "|---|---|---|---|",
    ]
    for v in doc["server_refuses"]:
        lines.append(f"| {v['name']} | `{v['snonce']}` | {_shown(v['auth'])} | `{v['reason']}` |")
    lines += [
        "",
        "#### What a client refuses (after its AUTH, when the server sent HELLO `snonce`)",
        "",
        "| name | role, snonce, cnonce | server sends | reason |",
        "|---|---|---|---|",
    ]
    for v in doc["client_refuses"]:
        where = f"{v['role']}, `{v['snonce'] or '-'}`, `{v['cnonce']}`"
        lines.append(f"| {v['name']} | {where} | {_shown(v['server'])} | `{v['reason']}` |")
    lines += ["", END]
    return "\n".join(lines)


def main() -> None:
    """Rewrite the section in PROTOCOL.md."""
    write_section(render(), BEGIN, END)


if __name__ == "__main__":
    main()
