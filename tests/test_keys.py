"""The pre-shared key: where it may come from and what it must look like.

Like ssh with a private key, a key file that group or other can read is
refused (anyone with a shell on the host could then command the robot), and so
is a key with fewer than 16 distinct bytes (``aaaa...``, ``0101...``: a
placeholder or a typo, not a secret).  Each refusal is one line that says why
and what to do, never a traceback.
"""

from __future__ import annotations

import base64
import os
import secrets
import subprocess
import sys
from pathlib import Path

import pytest
from telegrasp.protocol.config import KEY_ENV, NetworkConfig, generate_key

ROOT = Path(__file__).resolve().parents[1]
GOOD = "lab-key-7Qm2-xR9v-Lp4s-Zt8w"

posix_only = pytest.mark.skipif(os.name != "posix", reason="file modes are POSIX")


def _key_file(tmp_path: Path, text: str, mode: int = 0o600, name: str = "key") -> Path:
    path = tmp_path / name
    path.write_text(text)
    path.chmod(mode)
    return path


@pytest.fixture(autouse=True)
def _no_key_in_env(monkeypatch):
    monkeypatch.delenv(KEY_ENV, raising=False)


@posix_only
@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660, 0o606])
def test_key_file_open_to_group_or_other_is_refused(tmp_path, mode):
    path = _key_file(tmp_path, GOOD, mode)
    with pytest.raises(ValueError) as err:
        NetworkConfig(key_file=path).load_key()
    message = str(err.value)
    assert str(path) in message and f"{mode:04o}" in message
    assert f"chmod 600 {path}" in message
    assert "\n" not in message


@posix_only
@pytest.mark.parametrize("mode", [0o600, 0o400])
def test_private_key_file_is_accepted(tmp_path, mode):
    path = _key_file(tmp_path, GOOD + "\n", mode)
    assert NetworkConfig(key_file=path).load_key() == GOOD.encode()


@pytest.mark.parametrize(
    "weak,distinct",
    [("a" * 31, 1), ("01" * 15, 2), ("0123456789abcde" * 3, 15), ("passwordpassword", 7)],
)
def test_key_with_few_distinct_bytes_is_refused(tmp_path, monkeypatch, weak, distinct):
    path = _key_file(tmp_path, weak)
    with pytest.raises(ValueError, match=rf"only {distinct} distinct bytes; at least 16"):
        NetworkConfig(key_file=path).load_key()
    monkeypatch.setenv(KEY_ENV, weak)
    with pytest.raises(ValueError, match=rf"{KEY_ENV}: key has only {distinct} distinct"):
        NetworkConfig().load_key()


@pytest.mark.parametrize("make", [
    lambda: secrets.token_hex(16),  # openssl rand -hex 16: at most 16 different digits
    lambda: secrets.token_hex(32),
    lambda: secrets.token_urlsafe(32),  # openssl rand -base64 32, near enough
    lambda: base64.b64encode(os.urandom(24)).decode(),
])
def test_random_keys_of_the_usual_generators_always_pass(monkeypatch, make):
    for _ in range(1000):
        key = make()
        monkeypatch.setenv(KEY_ENV, key)
        assert NetworkConfig().load_key() == key.encode()


def test_hex_keys_count_the_bytes_they_encode(monkeypatch):
    monkeypatch.setenv(KEY_ENV, "01" * 16)  # a pattern in hex is still a pattern
    with pytest.raises(ValueError, match="hex key decodes to what has only 1 distinct bytes"):
        NetworkConfig().load_key()


def test_sixteen_distinct_bytes_are_enough(monkeypatch):
    monkeypatch.setenv(KEY_ENV, "0123456789abcdef")
    assert NetworkConfig().load_key() == b"0123456789abcdef"


def test_generated_keys_pass_the_rules(tmp_path):
    keys = {generate_key() for _ in range(50)}
    assert len(keys) == 50
    for key in keys:
        assert len(set(key)) >= 16 and key.strip() == key and key.isascii()
        path = _key_file(tmp_path, key.decode())
        assert NetworkConfig(key_file=path).load_key() == key


@posix_only
def test_cli_refuses_a_readable_key_file_in_one_line(tmp_path):
    path = _key_file(tmp_path, GOOD, 0o644)
    env = {k: v for k, v in os.environ.items() if k != KEY_ENV}
    out = subprocess.run(
        [sys.executable, "-m", "telegrasp.lab", "send", "127.0.0.1:9", "[S]",
         "--key-file", str(path)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
    )
    assert out.returncode == 2, out.stdout + out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "chmod 600" in lines[0]
    assert "Traceback" not in out.stderr


def test_compose_demo_key_passes_the_rules(monkeypatch):
    """docker-compose.yml's default TELEGRASP_KEY must start its (0.0.0.0-bound) executor."""
    import re

    text = (ROOT / "docker-compose.yml").read_text()
    default = re.search(r"TELEGRASP_KEY:\s*\$\{TELEGRASP_KEY:-([^}]+)\}", text)
    assert default is not None
    monkeypatch.setenv(KEY_ENV, default.group(1))
    assert NetworkConfig().load_key() == default.group(1).encode()
