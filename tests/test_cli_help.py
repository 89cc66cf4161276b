"""Help texts are printed as written: TOML table names and defaults in brackets survive."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from telegrasp.lab.cli import app
from typer.testing import CliRunner


@pytest.mark.parametrize(("command", "text"), [
    (["calibrate"], "[commander.gui]"),
    (["calibrate"], "[default: [commander.eeg.lsl]]"),
    (["simulate-eeg"], "[default telegrasp-markers]"),
    (["executor"], "[default 127.0.0.1:47800]"),
])
def test_brackets_in_help_are_kept(command: list[str], text: str) -> None:
    out = CliRunner().invoke(app, [*command, "--help"], terminal_width=400)
    assert out.exit_code == 0, out.output
    assert text in " ".join(out.output.split()), out.output


def _commands() -> list[list[str]]:
    from typer.main import get_command

    def walk(cmd: object, path: list[str]) -> list[list[str]]:
        subs = getattr(cmd, "commands", None)
        if subs is None:
            return [path]
        return [p for name, sub in subs.items() for p in walk(sub, [*path, name])]

    return walk(get_command(app), [])


def test_every_commands_help_reads_whole() -> None:
    """No command's help has a hole where bracketed text was eaten ('an  table', 'for
    commands .', '( )')."""
    commands = _commands()
    assert len(commands) >= 20 and ["bench", "decode"] in commands
    hole = re.compile(r"\w  +[.,;)]|\(\s*\)|\[\s*\]|\w \.(\s|$)| [a-z]+  +[a-z]")
    for command in commands:
        out = CliRunner().invoke(app, [*command, "--help"], terminal_width=200)
        assert out.exit_code == 0, (command, out.output)
        found = [out.output[max(0, m.start() - 40):m.end() + 10] for m in hole.finditer(
            out.output)]
        assert not found, (command, found)


def test_choice_options_list_their_words_which_are_the_registries() -> None:
    from telegrasp.commander import cli as commander_cli
    from telegrasp.commander.decoding import DECODERS
    from telegrasp.commander.eeg.registry import SOURCES
    from telegrasp.commander.modes import MODES
    from telegrasp.commander.virtual.config import PRESETS

    assert set(commander_cli.DECODERS) == set(DECODERS)
    assert set(commander_cli.EEG_SOURCES) == set(SOURCES)
    assert set(commander_cli.MODE_NAMES) == set(MODES)
    assert set(commander_cli.PRESET_NAMES) == set(PRESETS)
    out = CliRunner().invoke(app, ["commander", "--help"], terminal_width=200)
    assert "--decoder [cca|cca_weighted|fbcca|trca|tdca|dsf]" in out.output
    assert "--log-level [debug|info|warning|error]" in out.output


@pytest.mark.parametrize(("words", "offered"), [
    ("telegrasp commander --decoder t", ["trca", "tdca"]),
    ("telegrasp calibrate --source b", ["brainflow"]),
    ("telegrasp demo --mode s", ["substep", "select"]),
])
def test_shell_completion_offers_the_choices(words: str, offered: list[str]) -> None:
    import os
    import subprocess
    import sys

    env = dict(os.environ, _TELEGRASP_COMPLETE="complete_bash", COMP_WORDS=words,
               COMP_CWORD=str(len(words.split()) - 1))
    script = Path(sys.executable).parent / "telegrasp"  # the installed command
    if not script.exists():
        pytest.skip(f"no installed telegrasp command beside {sys.executable}")
    out = subprocess.run([str(script)], capture_output=True, text=True, env=env, timeout=60)
    assert out.stdout.split() == offered, (out.stdout, out.stderr)
