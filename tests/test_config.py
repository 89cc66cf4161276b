"""Layered configuration: precedence and error messages that name the field."""

from __future__ import annotations

import pytest
from telegrasp.commander.config import CommanderConfig
from telegrasp.executor.config import ExecutorConfig
from telegrasp.protocol.config import NetworkConfig
from telegrasp.shared.config import ConfigError, describe, load_config, parse_host_port


def test_defaults(tmp_path):
    cfg = load_config(ExecutorConfig, "executor", path=None, environ={})
    assert cfg.bind == "127.0.0.1:47800"
    assert cfg.network.watchdog_s == 1.0


def test_precedence_file_env_cli(tmp_path):
    f = tmp_path / "executor.toml"
    f.write_text(
        '[executor]\nbind = "127.0.0.1:1000"\n'
        "[executor.network]\nwatchdog_s = 2.0\nheartbeat_s = 0.5\n"
    )
    cfg = load_config(ExecutorConfig, "executor", path=f, environ={})
    assert (cfg.bind, cfg.network.watchdog_s) == ("127.0.0.1:1000", 2.0)
    env = {
        "TELEGRASP_EXECUTOR__BIND": "127.0.0.1:2000",
        "TELEGRASP_EXECUTOR__NETWORK__WATCHDOG_S": "3",
    }
    cfg = load_config(ExecutorConfig, "executor", path=f, environ=env)
    assert (cfg.bind, cfg.network.watchdog_s, cfg.network.heartbeat_s) == (
        "127.0.0.1:2000",
        3.0,
        0.5,
    )
    cfg = load_config(
        ExecutorConfig, "executor", path=f, environ=env, overrides={"bind": "127.0.0.1:3000"}
    )
    assert cfg.bind == "127.0.0.1:3000"


def test_unset_nested_flags_do_not_hide_lower_layers():
    env = {"TELEGRASP_EXECUTOR__NETWORK__WATCHDOG_S": "3"}
    cfg = load_config(
        ExecutorConfig, "executor", environ=env, overrides={"network": {"watchdog_s": None}}
    )
    assert cfg.network.watchdog_s == 3.0


def test_bad_value_names_field_value_source_and_rule(tmp_path):
    env = {"TELEGRASP_EXECUTOR__NETWORK__WATCHDOG_S": "-1"}
    with pytest.raises(ConfigError) as err:
        load_config(ExecutorConfig, "executor", environ=env)
    msg = str(err.value)
    assert "executor.network.watchdog_s" in msg and "'-1'" in msg and "environment" in msg
    assert "greater than 0" in msg


def test_bad_host_port_from_cli():
    with pytest.raises(ConfigError) as err:
        load_config(CommanderConfig, "commander", environ={}, overrides={"executor": "nohost"})
    assert "commander.executor" in str(err.value) and "HOST:PORT" in str(err.value)
    assert "command line" in str(err.value)


def test_unknown_key_lists_known(tmp_path):
    f = tmp_path / "n.toml"
    f.write_text("[network]\nheartbeat = 0.1\n")
    with pytest.raises(ConfigError) as err:
        load_config(NetworkConfig, "network", path=f, environ={})
    assert "unknown setting" in str(err.value) and "heartbeat_s" in str(err.value)


def test_broken_toml_and_missing_file(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[network\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(NetworkConfig, "network", path=f, environ={})
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(NetworkConfig, "network", path=tmp_path / "none.toml", environ={})


def test_watchdog_must_exceed_heartbeat():
    with pytest.raises(ValueError, match="watchdog_s must exceed heartbeat_s"):
        NetworkConfig(heartbeat_s=1.0, watchdog_s=0.5)


def test_key_rules(tmp_path, monkeypatch):
    monkeypatch.delenv("TELEGRASP_KEY", raising=False)
    assert NetworkConfig().load_key() is None
    short = tmp_path / "short.key"
    short.write_text("abc")
    short.chmod(0o600)
    with pytest.raises(ValueError, match="at least 16"):
        NetworkConfig(key_file=short).load_key()
    good = tmp_path / "good.key"
    good.write_text("0123456789abcdef0123\n")
    good.chmod(0o600)  # the owner's only, like an ssh key (tests/test_keys.py)
    assert NetworkConfig(key_file=good).load_key() == b"0123456789abcdef0123"
    monkeypatch.setenv("TELEGRASP_KEY", "from-the-environment-0123456789")
    assert NetworkConfig().load_key() == b"from-the-environment-0123456789"


@pytest.mark.parametrize(
    "text,expected",
    [("127.0.0.1:80", ("127.0.0.1", 80)), ("[::1]:9", ("::1", 9)), ("host.lan:0", ("host.lan", 0))],
)
def test_host_port(text, expected):
    assert parse_host_port(text) == expected


@pytest.mark.parametrize("text", ["127.0.0.1", ":80", "h:70000", "h:x"])
def test_host_port_bad(text):
    with pytest.raises(ValueError):
        parse_host_port(text)


@pytest.mark.parametrize("model", [ExecutorConfig, CommanderConfig, NetworkConfig])
def test_every_field_is_described(model):
    missing = [name for name, _, desc in describe(model) if not desc]
    assert not missing, f"fields without a description: {missing}"


def test_shipped_config_files_load():
    load_config(ExecutorConfig, "executor", environ={})
    load_config(CommanderConfig, "commander", environ={})
    load_config(NetworkConfig, "network", environ={})
