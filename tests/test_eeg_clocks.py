"""Every source stamps its samples on the commander's flip clock, ``time.perf_counter``.

The commander times its flips and gaze onsets with ``time.perf_counter`` and cuts
decoding windows at those times out of the EEG, so a source on another clock (the wall
clock, a file's own timeline) would have every window in the wrong place.  Each source
is opened as ``open_source`` opens it for a live session (real-time pacing) and read for
a while; the lag of a chunk is ``time.perf_counter()`` at its receipt minus the timestamp
of its newest sample.  The bound per source (the one ``commander/eeg/base.py`` states):

- virtual: 20 ms (samples are generated up to now: a chunk and a sample at most);
- npz / xdf replay: 20 ms (a chunk is handed over when its last sample is due);
- lsl: 20 ms (a sender on this host stamping its samples when it pushes them);
- brainflow (synthetic board): 20 ms (wall-clock stamps mapped onto ``perf_counter``).

90 % of the chunks must lie within the bound (a scheduler hiccup may delay a few), none
more than a few bounds away.
"""

from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from telegrasp.commander.eeg.base import EEGSource
from telegrasp.commander.eeg.config import EEGConfig
from telegrasp.commander.eeg.registry import open_source

BOUND_S = {"virtual": 0.02, "npz": 0.02, "xdf": 0.02, "lsl": 0.02, "brainflow": 0.02}
READ_S = {"virtual": 1.0, "npz": 1.0, "xdf": 1.0, "lsl": 1.0, "brainflow": 2.0}


def test_lsl_local_clock_is_perf_counter() -> None:
    pylsl = pytest.importorskip("pylsl")
    diffs = []
    for _ in range(5):
        a = time.perf_counter()
        t = pylsl.local_clock()
        b = time.perf_counter()
        diffs.append(t - (a + b) / 2)
    assert abs(float(np.median(diffs))) < 1e-3


class _LSLSender:
    """A sender on this host, in its own thread: every 4 ms it pushes the samples due up
    to now, stamped on its clock (as an amplifier's LSL app does)."""

    rate = 250.0

    def __init__(self, name: str) -> None:
        from telegrasp.commander.eeg.base import SourceInfo
        from telegrasp.commander.eeg.lsl import LSLOutlet

        self.outlet = LSLOutlet(SourceInfo(name, ("Oz", "O1"), self.rate), source_id=name)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lsl-sender")

    def _run(self) -> None:
        from telegrasp.commander.eeg.base import make_chunk
        from telegrasp.commander.eeg.lsl import local_clock

        t0, sent = local_clock(), 0
        while not self._stop.wait(0.004):
            due = int((local_clock() - t0) * self.rate) + 1
            if due > sent:
                k = np.arange(sent, due)
                self.outlet.push(make_chunk(1e-6 * np.ones((2, k.size)), t0 + k / self.rate))
                sent = due

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        self.outlet.close()


def _open(kind: str, tmp: Path) -> tuple[EEGSource, _LSLSender | None]:
    sender = None
    if kind == "virtual":
        src = open_source(EEGConfig(source="virtual"), realtime=True)
    elif kind == "npz":
        from test_eeg_contract import _npz

        src = open_source(EEGConfig(source="npz", replay={"path": _npz(tmp), "realtime": True}))
    elif kind == "xdf":
        pytest.importorskip("pyxdf")
        from test_eeg_xdf import write_xdf

        ts = 1000.0 + np.arange(400) / 100.0  # the recording's own clock
        write_xdf(tmp / "r.xdf", np.zeros((2, 400), np.float32), ts, [(1001.0, "onset")])
        src = open_source(EEGConfig(source="xdf", replay={"path": tmp / "r.xdf",
                                                          "realtime": True}))
    elif kind == "brainflow":
        pytest.importorskip("brainflow")
        src = open_source(EEGConfig(source="brainflow"))
    else:
        pytest.importorskip("pylsl")
        name = f"test-{uuid.uuid4().hex[:8]}"
        sender = _LSLSender(name)
        src = open_source(EEGConfig(source="lsl", lsl={"name": name, "resolve_timeout_s": 10.0}))
    return src, sender


@pytest.mark.realtime
@pytest.mark.parametrize("kind", ["virtual", "npz", "xdf", "lsl", "brainflow"])
def test_timestamps_are_on_the_flip_clock(kind: str, tmp_path: Path) -> None:
    src, sender = _open(kind, tmp_path)
    src.open()
    lags = []
    markers = []
    try:
        if sender is not None:
            sender.start()
        end = time.perf_counter() + READ_S[kind]
        while time.perf_counter() < end:
            c = src.read(timeout=0.5)
            now = time.perf_counter()
            if c is not None:
                lags.append(now - float(c.timestamps[-1]))
                markers += [m.time - now for m in c.markers]
    finally:
        src.close()
        if sender is not None:
            sender.stop()
    bound = BOUND_S[kind]
    lag = np.abs(np.asarray(lags))
    assert lag.size >= 5, f"{kind}: only {lag.size} chunks"
    assert np.percentile(lag, 90) < bound, (
        f"{kind}: newest sample {np.median(lags) * 1e3:.1f} ms (median) before receipt, "
        f"90th percentile of |lag| {np.percentile(lag, 90) * 1e3:.1f} ms, bound "
        f"{bound * 1e3:.0f} ms")
    # another clock would be off by seconds or decades (Unix time against perf_counter);
    # one chunk late by a few hundred ms is a busy machine, not another clock
    assert lag.max() < 1.0, f"{kind}: a chunk {lag.max() * 1e3:.0f} ms off: another clock?"
    # markers (replay cues, virtual onsets) move with the samples: near now, not in the file
    assert all(abs(m) < 10.0 for m in markers), f"{kind}: markers on another clock"


def test_replay_as_fast_as_possible_keeps_the_file_timeline(tmp_path: Path) -> None:
    pytest.importorskip("pyxdf")
    from test_eeg_xdf import write_xdf

    ts = 1000.0 + np.arange(400) / 100.0
    write_xdf(tmp_path / "r.xdf", np.zeros((2, 400), np.float32), ts, [(1001.0, "onset")])
    src = open_source(EEGConfig(source="xdf", replay={"path": tmp_path / "r.xdf",
                                                      "realtime": False}))
    chunks = list(src.chunks())
    got = np.concatenate([c.timestamps for c in chunks])
    np.testing.assert_array_equal(got, ts)
    assert [m.time for c in chunks for m in c.markers] == [1001.0]


def test_brainflow_wall_clock_offset_is_measured_and_followed(monkeypatch) -> None:
    pytest.importorskip("brainflow")
    from telegrasp.commander.eeg import brainflow_source as bf

    off = bf.wall_to_perf()
    assert abs(off - (time.perf_counter() - time.time())) < 1e-3
    src = bf.BrainFlowSource()  # not started: the offset logic only
    src._wall_offset, src._next_check = 5.0, 0.0
    monkeypatch.setattr(bf, "wall_to_perf", lambda readings=5: 5.004)
    src._follow_wall_clock()  # a small change: followed slowly
    assert src._wall_offset == pytest.approx(5.0 + bf.CLOCK_FOLLOW * 0.004)
    src._next_check = 0.0
    monkeypatch.setattr(bf, "wall_to_perf", lambda readings=5: 6.0)
    src._follow_wall_clock()  # a step of the wall clock: taken at once
    assert src._wall_offset == 6.0
    src._next_check = time.perf_counter() + 100.0
    monkeypatch.setattr(bf, "wall_to_perf", lambda readings=5: 7.0)
    src._follow_wall_clock()  # not due yet
    assert src._wall_offset == 6.0
