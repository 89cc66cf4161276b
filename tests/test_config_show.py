"""`telegrasp config show`: every setting in force and where it came from; "none" unsets."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from telegrasp.commander.config import CommanderConfig
from telegrasp.lab.cli import app
from telegrasp.shared.config import ConfigError, load_config, show_config
from typer.testing import CliRunner


def test_each_setting_names_its_source(tmp_path: Path) -> None:
    toml = tmp_path / "c.toml"
    toml.write_text('[commander.decoder]\nmethod = "fbcca"\n[commander.eeg.filters]\n'
                    'notch_hz = "none"\n')
    env = {"TELEGRASP_COMMANDER__LOOP__MODE": "select"}
    rows = {k: (v, src) for k, v, src in show_config(CommanderConfig, "commander", path=toml,
                                                     environ=env)}
    assert rows["commander.decoder.method"] == ("fbcca", str(toml))
    assert rows["commander.eeg.filters.notch_hz"] == (None, str(toml))  # "none" unsets it
    assert rows["commander.loop.mode"] == ("select", "environment")
    assert rows["commander.executor"] == ("127.0.0.1:47800", "default")
    assert len(rows) > 100


def test_none_from_the_environment_only_where_a_setting_may_be_unset() -> None:
    cfg = load_config(CommanderConfig, "commander",
                      environ={"TELEGRASP_COMMANDER__EEG__FILTERS__NOTCH_HZ": "None"})
    assert cfg.eeg.filters.notch_hz is None
    with pytest.raises(ConfigError, match="commander.eeg.filters.highpass_hz = 'none'"):
        load_config(CommanderConfig, "commander",
                    environ={"TELEGRASP_COMMANDER__EEG__FILTERS__HIGHPASS_HZ": "none"})


def test_the_command_prints_them_and_refuses_a_bad_process(tmp_path: Path) -> None:
    out = CliRunner().invoke(app, ["config", "show", "--process", "executor"],
                             terminal_width=200)
    assert out.exit_code == 0, out.output
    assert any(line.startswith("executor.network.heartbeat_s ") and line.endswith("# default")
               for line in out.output.splitlines())
    out = CliRunner().invoke(app, ["config", "show", "--json", "-"])
    rows = json.loads(out.stdout)
    assert {"setting": "commander.decoder.method", "value": "cca", "source": "default"} in rows
    bad = CliRunner().invoke(app, ["config", "show", "--process", "robot"])
    assert bad.exit_code == 2 and "--process 'robot' is not one of" in bad.output
