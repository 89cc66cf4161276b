"""A commented example TOML file for a configuration model: every key, its default, its
description.

``configs/commander.toml`` is generated from :class:`~telegrasp.commander.config.
CommanderConfig` with it, and a test keeps the two equal, so the shipped example names
every setting there is::

    python -m telegrasp.shared.config_example telegrasp.commander.config:CommanderConfig \
        commander > configs/commander.toml

Every key is written commented out with its default (``# key = value``): the file
changes nothing until a line is uncommented.  A setting whose default is unset (None)
is written ``# key = <unset>``.  Lists of tables (the block layout) are left to their
own file and named in a comment.
"""

from __future__ import annotations

import importlib
import json
import sys
import textwrap
import types
from enum import Enum
from pathlib import PurePath
from typing import Any, Literal, Union, get_args, get_origin

from pydantic import BaseModel

#: Width of the comment lines, characters.
WIDTH = 88


def toml_value(value: Any) -> str:
    """``value`` as a TOML literal (None -> ``<unset>``, which is not TOML: commented only).

    Raises
    ------
    TypeError
        For a value TOML cannot write inline (a table).
    """
    if value is None:
        return "<unset>"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, Enum):
        return toml_value(value.value)
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (str, PurePath)):
        return json.dumps(str(value), ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} ({type(value).__name__}) as a TOML value")


def _comment(text: str, indent: str = "") -> list[str]:
    return textwrap.wrap(text, WIDTH - len(indent) - 2, initial_indent=indent + "# ",
                         subsequent_indent=indent + "# ") if text else []


def _choices(annotation: Any) -> tuple[Any, ...]:
    """The values of a ``Literal`` annotation (also inside ``X | None``), else ()."""
    if get_origin(annotation) is Literal:
        return get_args(annotation)
    if get_origin(annotation) in (Union, types.UnionType):
        for arg in get_args(annotation):
            if get_origin(arg) is Literal:
                return get_args(arg)
    return ()


def example_toml(model: type[BaseModel], table: str, title: str = "",
                 skip: dict[str, str] | None = None) -> str:
    """The commented example of ``model`` as the TOML table ``[table]``.

    Parameters
    ----------
    model : the configuration model
    table : its table name (``commander``)
    title : the file's first comment lines
    skip : dotted field paths left out, with the comment that replaces them
    """
    skip = skip or {}
    out: list[str] = [*_comment(title), ""] if title else []

    def section(m: type[BaseModel], path: str, doc: str) -> None:
        out.append(f"[{path}]")
        out.extend(_comment(doc))
        subs: list[tuple[type[BaseModel], str, str]] = []
        for name, field in m.model_fields.items():
            dotted = f"{path}.{name}"[len(table) + 1:]
            if dotted in skip:
                out.extend(_comment(f"{name}: {skip[dotted]}"))
                continue
            if isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel):
                subs.append((field.annotation, f"{path}.{name}", field.description or ""))
                continue
            default = field.get_default(call_default_factory=True)
            doc = field.description or ""
            choices = _choices(field.annotation)
            if choices:
                doc += " One of: " + ", ".join(toml_value(c) for c in choices) + "."
            out.extend(_comment(doc.strip()))
            out.append(f"# {name} = {toml_value(default)}")
        out.append("")
        for sub, sub_path, sub_doc in subs:
            section(sub, sub_path, sub_doc)

    section(model, table, (model.__doc__ or "").strip().splitlines()[0])
    return "\n".join(out).rstrip() + "\n"


def main(argv: list[str]) -> int:
    """``python -m telegrasp.shared.config_example MODULE:MODEL TABLE``."""
    if len(argv) != 2 or ":" not in argv[0]:
        sys.stderr.write("usage: python -m telegrasp.shared.config_example MODULE:MODEL TABLE\n")
        return 2
    module, _, name = argv[0].partition(":")
    model = getattr(importlib.import_module(module), name)
    text = getattr(importlib.import_module(module), "EXAMPLE_TITLE", "")
    skip = getattr(importlib.import_module(module), "EXAMPLE_SKIP", None)
    sys.stdout.write(example_toml(model, argv[1], text, skip))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
