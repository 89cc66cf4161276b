"""How the suite's parallel workers share the CPU: a realtime test runs alone.

pytest-xdist runs the suite in several worker processes (pyproject.toml's ``addopts``).
A test that holds real-time margins (a physics thread paced by the wall clock, short
link timeouts, a stream at its frame rate) loses them when another worker's test keeps
the cores busy: on 2 cores the kill-and-restart test saw its link reported lost before
the kill.  So every test holds one lock file while it runs: the others share it, a
``realtime`` test holds it alone.  A realtime test first takes a second lock, the
turnstile, which every other test passes through before it takes its share: the tests
that start after it wait for it instead of overtaking it.

The lock files are in the folder all the workers' temporary folders are in, so one run
of the suite never waits for another.
"""

from __future__ import annotations

import contextlib
import fcntl
from pathlib import Path
from typing import Iterator


@contextlib.contextmanager
def cpu_share(folder: Path, alone: bool) -> Iterator[None]:
    """Hold the suite's CPU lock in ``folder``: shared, or with ``alone`` exclusive."""
    with open(folder / "cpu.lock", "a") as cpu, open(folder / "turnstile.lock", "a") as gate:
        fcntl.flock(gate, fcntl.LOCK_EX)
        try:
            if not alone:
                fcntl.flock(gate, fcntl.LOCK_UN)
            fcntl.flock(cpu, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        finally:
            fcntl.flock(gate, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(cpu, fcntl.LOCK_UN)
