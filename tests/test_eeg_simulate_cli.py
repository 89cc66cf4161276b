"""`telegrasp simulate-eeg` publishes a real LSL outlet that the LSL inlet reads."""

from __future__ import annotations

import subprocess
import sys
import time
import uuid

import numpy as np
import pytest
from telegrasp.commander.eeg.base import find_gaps


def test_simulate_eeg_end_to_end_over_lsl() -> None:
    pytest.importorskip("pylsl")
    from telegrasp.commander.eeg.lsl import LSLSource

    name = f"sim-{uuid.uuid4().hex[:8]}"
    proc = subprocess.Popen([sys.executable, "-m", "telegrasp.lab", "simulate-eeg", "--name", name,
                             "--target", "4", "--duration", "8"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        src = LSLSource(name=name, resolve_timeout_s=15.0)
        src.open()
        try:
            assert src.info.rate == 250.0 and src.info.n_channels == 9
            assert src.info.ch_names[0] == "Pz"
            chunks = []
            deadline = time.monotonic() + 10.0
            while sum(c.n_samples for c in chunks) < 375 and time.monotonic() < deadline:
                c = src.read(timeout=0.5)
                if c is not None:
                    chunks.append(c)
        finally:
            src.close()
        ts = np.concatenate([c.timestamps for c in chunks])
        assert ts.size >= 375
        assert not find_gaps(ts, 250.0, tolerance=3.0)
        rate = (ts.size - 1) / (ts[-1] - ts[0])
        assert rate == pytest.approx(250.0, rel=0.05)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
