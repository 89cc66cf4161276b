"""The distribution: one top-level package, the configuration shipped inside it.

A wheel built from the tracked files holds only ``telegrasp/`` (and its
dist-info); installed without the checkout (no editable finder, no
``TELEGRASP_CONFIG_DIR``) it runs ``telegrasp executor`` and ``telegrasp send``
from an empty folder.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import sysconfig
import time
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAPPED = ("protocol", "shared", "commander", "executor", "lab", "configs")


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_package_folder_is_listed_and_mapped() -> None:
    tool = _pyproject()["tool"]["setuptools"]
    assert tool["package-dir"] == {f"telegrasp.{p}": p for p in MAPPED}
    found = {
        "telegrasp." + ".".join(init.parent.relative_to(ROOT).parts)
        for p in MAPPED
        for init in (ROOT / p).rglob("__init__.py")
        if "__pycache__" not in init.parts
    }
    assert set(tool["packages"]) == found


def test_the_console_script_is_the_lab_app() -> None:
    assert _pyproject()["project"]["scripts"] == {"telegrasp": "telegrasp.lab.cli:main"}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A wheel built from a copy of the tracked files (what a clean clone has)."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs the git checkout to know the tracked files")
    src = tmp_path_factory.mktemp("src")
    listed = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT,
                            capture_output=True, text=True, check=True).stdout.split("\n")
    for name in filter(None, listed):
        if (ROOT / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name)
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                    "-q", "-w", str(out), str(src)], check=True, capture_output=True, timeout=300)
    (whl,) = out.glob("telegrasp-*.whl")
    return whl


def test_the_wheel_holds_only_telegrasp(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/", 1)[0] for n in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"telegrasp"}
    assert "telegrasp/__init__.py" not in names  # a PEP 420 namespace
    for shipped in ("configs/blocks.toml", "configs/commander.toml", "configs/executor.toml",
                    "configs/network.toml", "configs/lsl_api.cfg",
                    "configs/scenarios/default.toml", "protocol/PROTOCOL.md",
                    "protocol/vectors.json", "lab/cli.py"):
        assert f"telegrasp/{shipped}" in names, shipped


def _installed_env(target: Path) -> dict[str, str]:
    """Run the installed copy only: no site (so no editable finder), deps by path."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("TELEGRASP_") and k != "PYTHONPATH"}
    env["PYTHONPATH"] = os.pathsep.join([str(target), sysconfig.get_paths()["purelib"],
                                         sysconfig.get_paths()["platlib"]])
    return env


def test_an_installed_wheel_runs_executor_and_send_from_an_empty_folder(
    wheel: Path, tmp_path: Path
) -> None:
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target",
                    str(target), str(wheel)], check=True, capture_output=True, timeout=300)
    empty = tmp_path / "empty"
    empty.mkdir()
    env = _installed_env(target)
    py = [sys.executable, "-S"]
    where = subprocess.run(
        py + ["-c", "import telegrasp.lab.cli as c, telegrasp.shared.config as s;"
              "print(c.__file__); print(s.default_config_dir())"],
        cwd=empty, env=env, capture_output=True, text=True, check=True, timeout=60,
    ).stdout.split()
    assert all(Path(p).is_relative_to(target) for p in where), where

    log = tmp_path / "executor.log"
    with log.open("w") as sink:
        ex = subprocess.Popen(py + ["-m", "telegrasp.lab", "executor", "--bind", "127.0.0.1:0",
                                    "--no-video"],
                              cwd=empty, env=env, stdout=sink, stderr=subprocess.STDOUT)
    try:
        port = None
        deadline = time.monotonic() + 90
        while port is None and time.monotonic() < deadline and ex.poll() is None:
            m = re.search(r"commands on udp://127\.0\.0\.1:(\d+)", log.read_text())
            port = int(m.group(1)) if m else None
            time.sleep(0.2)
        assert port, log.read_text()
        sent = subprocess.run(py + ["-m", "telegrasp.lab", "send", f"127.0.0.1:{port}", "[S]"],
                              cwd=empty, env=env, capture_output=True, text=True, timeout=60)
        assert sent.returncode == 0, sent.stdout + sent.stderr
        assert "[S]: done" in sent.stdout, sent.stdout
    finally:
        ex.terminate()
        ex.wait(timeout=30)
    assert list(empty.iterdir()) == []


def test_the_license_file_matches_the_metadata() -> None:
    import tomllib

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert meta["license"] == "MIT"  # an SPDX expression (PEP 639), not the old table
    assert meta["license-files"] == ["LICENSE"]
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")
