"""Help texts are printed as written: TOML table names and defaults in brackets survive."""

from __future__ import annotations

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
