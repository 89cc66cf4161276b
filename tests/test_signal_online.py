"""The live buffer: no window across a gap or bad signal, mismatched streams refused."""

from __future__ import annotations

import numpy as np
import pytest

from commander.eeg.base import SourceInfo, make_chunk
from commander.signal.config import FilterConfig, QualityConfig
from commander.signal.online import BadWindow, SignalBuffer, StreamMismatch

INFO = SourceInfo("t", ("Oz", "O1", "O2"), 250.0)


def _chunks(t0: float, n: int, rng: np.random.Generator, size: int = 25):
    for i in range(0, n, size):
        ts = t0 + (i + np.arange(size)) / 250.0
        yield make_chunk(rng.standard_normal((3, size)) * 1e-5, ts)


def test_window_ok_then_gap_refused() -> None:
    rng = np.random.default_rng(0)
    buf = SignalBuffer(INFO, FilterConfig(), QualityConfig())
    for c in _chunks(0.0, 1000, rng):
        buf.feed(c)
    w = buf.window(1.0, 2.0)
    assert isinstance(w, np.ndarray) and w.shape == (3, 500)
    for c in _chunks(4.5, 1000, rng):  # 0.5 s of samples lost
        buf.feed(c)
    bad = buf.window(3.0, 2.0)
    assert isinstance(bad, BadWindow) and "gap" in bad.reason
    assert isinstance(buf.window(5.0, 2.0), np.ndarray)
    assert isinstance(buf.window(7.0, 2.0), BadWindow)  # not there yet


def test_nan_chunk_marks_window_bad() -> None:
    rng = np.random.default_rng(0)
    buf = SignalBuffer(INFO, FilterConfig(), QualityConfig())
    for i, c in enumerate(_chunks(0.0, 1000, rng)):
        if i == 20:
            c.data[1, 3] = np.nan
        buf.feed(c)
    w = buf.window(1.5, 1.0)
    assert isinstance(w, BadWindow) and "NaN" in w.reason and "O1" in w.reason
    assert isinstance(buf.window(2.5, 1.0), np.ndarray)


def test_wrong_montage_refused() -> None:
    with pytest.raises(StreamMismatch, match="channel count"):
        SignalBuffer(INFO, FilterConfig(), QualityConfig(), expected_channels=("Oz", "O1"))
    buf = SignalBuffer(INFO, FilterConfig(), QualityConfig())
    rep = buf.feed(make_chunk(np.zeros((2, 10)), np.arange(10) / 250.0))
    assert not rep.ok and "channels" in str(rep)


def test_wrong_rate_is_caught_over_a_span_not_per_chunk() -> None:
    rng = np.random.default_rng(0)
    buf = SignalBuffer(INFO, FilterConfig(), QualityConfig())
    jitter = 0
    for c in _chunks(0.0, 1000, rng):  # 250 Hz with per-chunk timestamp jitter
        ts = c.timestamps + rng.normal(0, 0.002)
        jitter += not buf.feed(make_chunk(c.data, np.sort(ts))).ok
    assert jitter == 0
    slow = SignalBuffer(INFO, FilterConfig(), QualityConfig())
    reps = [slow.feed(make_chunk(c.data, c.timestamps * 250 / 200))  # really 200 Hz
            for c in _chunks(0.0, 1000, rng)]
    assert not reps[-1].ok and "measured rate" in str(reps[-1])
