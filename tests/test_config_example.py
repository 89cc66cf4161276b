"""configs/commander.toml is the full, commented example of the commander's settings."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest
from pydantic import BaseModel, Field
from telegrasp.commander import config as commander_config
from telegrasp.commander.config import CommanderConfig
from telegrasp.shared.config import load_config
from telegrasp.shared.config_example import example_toml, main, toml_value

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "configs" / "commander.toml"
SETTING = re.compile(r"^# (\w+) = (.+)$")


def _generated() -> str:
    return example_toml(CommanderConfig, "commander", commander_config.EXAMPLE_TITLE,
                        commander_config.EXAMPLE_SKIP)


def test_the_shipped_example_is_the_generated_one() -> None:
    assert SHIPPED.read_text(encoding="utf-8") == _generated(), (
        "configs/commander.toml is out of date: regenerate it with python -m "
        "telegrasp.shared.config_example telegrasp.commander.config:CommanderConfig "
        "commander > configs/commander.toml")


def test_the_example_changes_nothing() -> None:
    assert load_config(CommanderConfig, "commander", path=SHIPPED, environ={}) == \
        CommanderConfig()


def _settings(text: str) -> list[tuple[str, str, int]]:
    """(table, key, line number) of every commented setting."""
    table, out = "", []
    for i, line in enumerate(text.splitlines()):
        if line.startswith("["):
            table = line.strip("[]")
        elif (m := SETTING.match(line)) and m.group(2) != "<unset>":
            out.append((table, m.group(1), i))
    return out


def _field(table: str, key: str) -> object:
    model: object = CommanderConfig()
    for part in [*table.split(".")[1:], key]:
        model = getattr(model, part)
    return model


def test_every_setting_is_named_and_each_line_uncommented_is_its_default() -> None:
    text = SHIPPED.read_text(encoding="utf-8")
    lines = text.splitlines()
    found = _settings(text)
    assert len(found) > 90  # every section is there, not a sample of it
    for table, key, i in found:
        edited = list(lines)
        edited[i] = edited[i][2:]  # uncomment this one line
        doc = tomllib.loads("\n".join(edited))
        node = doc
        for part in table.split("."):
            node = node[part]
        assert key in node, (table, key)
        cfg = CommanderConfig.model_validate(doc["commander"])
        assert cfg == CommanderConfig(), (table, key)
        assert node[key] == _comparable(_field(table, key)), (table, key)


def _comparable(value: object) -> object:
    return [_comparable(v) for v in value] if isinstance(value, (list, tuple)) else value


def test_every_field_of_the_model_is_in_the_example() -> None:
    text = SHIPPED.read_text(encoding="utf-8")
    named = {(t, k) for t, k, _ in _settings(text)} | {
        (t, m.group(1)) for t, m in _unset(text)}

    def walk(model: type[BaseModel], table: str) -> None:
        for name, field in model.model_fields.items():
            dotted = f"{table}.{name}"[len("commander") + 1:]
            if dotted in commander_config.EXAMPLE_SKIP:
                assert f"# {name}: " in text
                continue
            ann = field.annotation
            if isinstance(ann, type) and issubclass(ann, BaseModel):
                walk(ann, f"{table}.{name}")
            else:
                assert (table, name) in named, f"{table}.{name} is missing"

    walk(CommanderConfig, "commander")


def _unset(text: str) -> list[tuple[str, re.Match[str]]]:
    table, out = "", []
    for line in text.splitlines():
        if line.startswith("["):
            table = line.strip("[]")
        elif (m := SETTING.match(line)) and m.group(2) == "<unset>":
            out.append((table, m))
    return out


class _Small(BaseModel):
    """A small model."""

    path: str | None = Field(None, description="Where.")
    mode: str = Field("a", description="How.")


def test_values_and_the_module_entry_point(capsys: pytest.CaptureFixture[str]) -> None:
    assert toml_value(None) == "<unset>"
    assert toml_value(True) == "true"
    assert toml_value([1.0, 2]) == "[1.0, 2]"
    assert toml_value('a "b"') == '"a \\"b\\""'
    with pytest.raises(TypeError, match="cannot write"):
        toml_value({"a": 1})
    assert example_toml(_Small, "small") == (
        "[small]\n# A small model.\n# Where.\n# path = <unset>\n# How.\n# mode = \"a\"\n")
    assert main(["telegrasp.commander.config:CommanderConfig", "commander"]) == 0
    assert capsys.readouterr().out == _generated()
    assert main(["nonsense"]) == 2
