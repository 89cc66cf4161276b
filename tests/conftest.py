"""Fixtures shared by the whole suite.

- ``shared_data``: the ``../shared/data`` folder beside the checkout; tests that
  need the real recordings skip with a clear reason when it is absent.
- an autouse leak check: a test that leaves a non-daemon thread running or a
  PyBullet client connected fails, so resource leaks show up where they start.
- ``@pytest.mark.realtime`` tests (they hold real-time margins: a physics thread paced
  by the wall clock, short link timeouts) run alone: while one runs, the other
  pytest-xdist workers wait (``cpu_share.py``).  They run first, so that waiting for
  the test a worker has begun (some take minutes) is rare.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import Iterator

import pytest

ROOT = Path(__file__).resolve().parents[1]
# liblsl reads its configuration once, when pylsl is first imported: keep every
# test's stream discovery on this host (no multicast or broadcast beyond it);
# subprocesses the tests start inherit it.
os.environ.setdefault("LSLAPICFG", str(ROOT / "configs" / "lsl_api.cfg"))
SHARED_DATA = Path(os.environ.get("TELEGRASP_DATA_DIR", ROOT.parent / "shared" / "data"))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The ``realtime`` tests first, the others in their order."""
    items.sort(key=lambda item: item.get_closest_marker("realtime") is None)


@pytest.fixture(autouse=True)
def _realtime_runs_alone(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[None]:
    """Under pytest-xdist: a ``realtime`` test holds the CPU alone, the others share it."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        yield
        return
    from cpu_share import cpu_share

    alone = request.node.get_closest_marker("realtime") is not None
    with cpu_share(tmp_path_factory.getbasetemp().parent, alone):
        yield


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ``../shared/data``; skips the test when the folder is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent (set TELEGRASP_DATA_DIR)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def ssvep_exo(shared_data: Path) -> Path:
    """Path of the SSVEP-Exo recordings; skips when none are there."""
    folder = shared_data / "ssvep-exo"
    if not any(folder.glob("*.npz")):
        pytest.skip(f"no SSVEP-Exo recordings (*.npz) in {folder}")
    return folder


def _pybullet_clients() -> set[int]:
    try:
        import pybullet as p
    except ImportError:
        return set()
    return {i for i in range(16) if p.isConnected(physicsClientId=i)}


@pytest.fixture(autouse=True)
def _no_leaks():
    threads_before = set(threading.enumerate())
    clients_before = _pybullet_clients()
    yield
    deadline = time.monotonic() + 2.0
    leaked = []
    while time.monotonic() < deadline:
        leaked = [
            t
            for t in threading.enumerate()
            if t not in threads_before and t.is_alive() and not t.daemon
        ]
        if not leaked:
            break
        time.sleep(0.02)
    clients = _pybullet_clients() - clients_before
    problems = []
    if leaked:
        problems.append("threads left running: " + ", ".join(t.name for t in leaked))
    if clients:
        problems.append(f"PyBullet clients left connected: {sorted(clients)}")
    if problems:
        pytest.fail("; ".join(problems))
