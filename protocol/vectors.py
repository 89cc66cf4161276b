"""Render ``protocol/vectors.json`` as the golden-vector section of PROTOCOL.md.

``python -m telegrasp.protocol.vectors`` rewrites the section between the markers in
``protocol/PROTOCOL.md``; a test checks that every vector appears there.
"""

from __future__ import annotations

import json
from pathlib import Path

HERE = Path(__file__).resolve().parent
BEGIN, END = "<!-- vectors:begin -->", "<!-- vectors:end -->"


def render() -> str:
    doc = json.loads((HERE / "vectors.json").read_text())
    lines = [BEGIN, "", f"Signed vectors use the key `{doc['key']}` (ASCII bytes).", ""]
    titles = {
        "body": "Command bodies",
        "request": "Commander datagrams",
        "reply": "Executor datagrams",
        "server": "What the executor does with a datagram",
        "auto-body": "Autonomous-mode extension: command bodies (§2.1)",
        "auto-reply": "Autonomous-mode extension: replies with markers (§4.1)",
        "auto-server": "Autonomous-mode extension: what the executor does with a datagram",
        "clock-reply": "Clock extension: heartbeat answers with the executor's clock (§6.1)",
    }
    for layer, title in titles.items():
        lines += [f"#### {title}", "", "| name | datagram | key | expected |", "|---|---|---|---|"]
        for v in doc["vectors"]:
            if v["layer"] != layer:
                continue
            e = v["expect"]
            if "decision" in e:
                want = e["decision"] + (f" `{e['reason']}`" if e["reason"] else "")
            elif e["ok"]:
                want = "valid: " + json.dumps(e["value"], separators=(",", ":"))
            else:
                want = f"refused `{e['reason']}`"
            shown = json.dumps(v["datagram"])[1:-1]
            if len(shown) > 200:
                shown = shown[:200] + "…"
            lines.append(f"| {v['name']} | `{shown}` | {'yes' if v['key'] else 'no'} | {want} |")
        lines.append("")
    lines.append(END)
    return "\n".join(lines)


def write_section(rendered: str, begin: str = BEGIN, end: str = END) -> None:
    """Put ``rendered`` (which starts with ``begin`` and ends with ``end``) in PROTOCOL.md
    in place of the section between those markers."""
    path = HERE / "PROTOCOL.md"
    text = path.read_text()
    start, stop = text.index(begin), text.index(end) + len(end)
    path.write_text(text[:start] + rendered + text[stop:])


def main() -> None:
    write_section(render())


if __name__ == "__main__":
    main()
