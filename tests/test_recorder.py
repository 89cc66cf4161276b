"""The XDF session recorder: pyxdf reads it back; a killed writer loses at most a second."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from telegrasp.shared.recorder import SessionRecorder, StreamInfo

pyxdf = pytest.importorskip("pyxdf", reason="pyxdf (extra: xdf) reads the recordings back")
ROOT = Path(__file__).resolve().parents[1]
LABELS = ("Oz", "O1", "O2", "PO3", "POz", "PO7", "PO8", "PO4")


def _streams(path: Path) -> dict:
    streams, _ = pyxdf.load_xdf(str(path), synchronize_clocks=False, dejitter_timestamps=False)
    return {s["info"]["name"][0]: s for s in streams}


def test_round_trip_through_pyxdf(tmp_path):
    path = tmp_path / "s.xdf"
    rng = np.random.default_rng(0)
    eeg = rng.standard_normal((500, 8)).astype(np.float32) * 1e-5
    t = 100.0 + np.arange(500) / 250.0
    with SessionRecorder(path, session_id="test") as rec:
        e = rec.add_stream(StreamInfo("EEG", "EEG", 8, 250.0, "float32", LABELS, "volts"))
        m = rec.add_stream(StreamInfo("Markers", "Markers", 1, 0.0, "string"))
        r = rec.add_stream(
            StreamInfo("RobotState", "State", 3, 0.0, "double64", ("x_mm", "y_mm", "z_mm"))
        )
        rec.push(e, eeg[:200], t[:200])
        rec.marker(m, "trial onset 1", 100.5)
        rec.flush()
        rec.push(e, eeg[200:], t[200:])
        rec.marker(m, "decision block=3 cmd=[O,T,y,50]", 101.2)
        rec.push(r, [[0.0, 0.0, 200.0], [0.0, 50.0, 200.0]], [100.9, 101.9])
    s = _streams(path)
    np.testing.assert_array_equal(s["EEG"]["time_series"], eeg)
    np.testing.assert_allclose(s["EEG"]["time_stamps"], t)
    labels = [c["label"][0] for c in s["EEG"]["info"]["desc"][0]["channels"][0]["channel"]]
    assert tuple(labels) == LABELS
    assert [row[0] for row in s["Markers"]["time_series"]] == [
        "trial onset 1",
        "decision block=3 cmd=[O,T,y,50]",
    ]
    np.testing.assert_allclose(s["RobotState"]["time_series"][1], [0.0, 50.0, 200.0])
    assert s["EEG"]["footer"]["info"]["sample_count"][0] == "500"


def test_bad_input_is_refused_and_nothing_is_overwritten(tmp_path):
    path = tmp_path / "s.xdf"
    with SessionRecorder(path) as rec:
        e = rec.add_stream(StreamInfo("EEG", "EEG", 2, 250.0, "float32"))
        with pytest.raises(ValueError, match="expected"):
            rec.push(e, np.zeros((3, 5)), [0.0, 0.1, 0.2])
        with pytest.raises(ValueError, match="unknown stream"):
            rec.push(9, np.zeros((1, 2)), [0.0])
        with pytest.raises(ValueError, match="labels"):
            rec.add_stream(StreamInfo("X", "X", 2, 0.0, "float32", ("a",)))
    with pytest.raises(FileExistsError):
        SessionRecorder(path)


WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from telegrasp.shared.recorder import SessionRecorder, StreamInfo
    rec = SessionRecorder(sys.argv[1], flush_s=0.5, clock=time.time)
    e = rec.add_stream(StreamInfo("EEG", "EEG", 4, 250.0, "float32"))
    m = rec.add_stream(StreamInfo("Markers", "Markers", 1, 0.0, "string"))
    n = 0
    print("ready", flush=True)
    while True:
        now = time.time()
        rec.push(e, np.full((10, 4), n, np.float32), now - (9 - np.arange(10)) / 250.0)
        rec.marker(m, f"tick {n}", now)
        n += 1
        time.sleep(0.04)
    """
)


def test_killed_writer_loses_at_most_the_last_second(tmp_path):
    path = tmp_path / "killed.xdf"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path)], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(2.5)
        killed_at = time.time()
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(10)
    s = _streams(path)
    last = s["EEG"]["time_stamps"][-1]
    assert killed_at - last <= 1.0, f"lost {killed_at - last:.2f} s"
    assert len(s["EEG"]["time_stamps"]) > 250  # more than a second made it to disk
    assert s["Markers"]["time_series"][-1][0].startswith("tick")
