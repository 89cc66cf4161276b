"""The live buffer: no window across a gap or bad signal, mismatched streams refused."""

from __future__ import annotations

import numpy as np
import pytest
from telegrasp.commander.eeg.base import SourceInfo, make_chunk
from telegrasp.commander.signal.config import FilterConfig, QualityConfig
from telegrasp.commander.signal.online import BadWindow, SignalBuffer, StreamMismatch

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
    for c in _chunks(4.5, 1500, rng):  # 0.5 s of samples lost
        buf.feed(c)
    bad = buf.window(3.0, 2.0)
    assert isinstance(bad, BadWindow) and "gap" in bad.reason
    settling = buf.window(5.0, 2.0)  # the filters restarted at 4.5 s
    assert isinstance(settling, BadWindow) and "settling" in settling.reason
    assert isinstance(buf.window(6.6, 2.0), np.ndarray)
    assert isinstance(buf.window(9.0, 2.0), BadWindow)  # not there yet


def test_nan_chunk_marks_window_bad() -> None:
    rng = np.random.default_rng(0)
    buf = SignalBuffer(INFO, FilterConfig(), QualityConfig())
    for i, c in enumerate(_chunks(0.0, 2000, rng)):
        if i == 20:
            c.data[1, 3] = np.nan
        buf.feed(c)
    w = buf.window(1.5, 1.0)
    assert isinstance(w, BadWindow) and "NaN" in w.reason and "O1" in w.reason
    w = buf.window(2.5, 1.0)  # the filters restarted at 2.1 s and settle for 2 s
    assert isinstance(w, BadWindow) and "settling" in w.reason
    assert isinstance(buf.window(4.5, 1.0), np.ndarray)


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


def _offset_stream(t0: float, n: int, rng: np.random.Generator, size: int = 25,
                   offset_v: float = 0.03):
    """Chunks of 10 µV noise on a 30 mV electrode offset (unfiltered amplifiers have volts)."""
    for i in range(0, n, size):
        ts = t0 + (i + np.arange(size)) / 250.0
        yield make_chunk(offset_v + rng.standard_normal((3, size)) * 1e-5, ts)


def test_bad_chunk_is_not_filtered_and_the_restart_settles() -> None:
    # A 10-sample NaN chunk on O1 at 4.0 s. Before the fix its samples were zeroed and filtered,
    # and the windows 0, 0.5 and 1.0 s after it were accepted with O1 peaks of tens of mV.
    rng = np.random.default_rng(1)
    buf = SignalBuffer(INFO, FilterConfig(), QualityConfig())
    for c in _offset_stream(0.0, 1000, rng):
        buf.feed(c)
    bad = make_chunk(0.03 + rng.standard_normal((3, 10)) * 1e-5, 4.0 + np.arange(10) / 250.0)
    bad.data[1, :] = np.nan
    assert not buf.feed(bad).ok
    for c in _offset_stream(4.04, 2500, rng):
        buf.feed(c)
    accepted = []
    for start in np.arange(4.04, 12.0, 0.25):
        w = buf.window(float(start), 1.0)
        if isinstance(w, np.ndarray):
            assert np.isfinite(w).all()
            peak_uv = float(np.abs(w).max()) * 1e6
            assert peak_uv < 100.0, f"window at {start:.2f} s accepted with a {peak_uv:.0f} µV peak"
            accepted.append(start)
        else:
            assert start <= 4.04 + QualityConfig().settle_s, (start, w.reason)
    assert accepted and min(accepted) >= 4.04 + QualityConfig().settle_s


def _with_gap(chunk_ts: np.ndarray, gap_s: float, at: int) -> np.ndarray:
    ts = chunk_ts.copy()
    ts[at:] += gap_s
    return ts


def test_gap_inside_a_chunk_restarts_the_filters_there() -> None:
    # 50-sample chunks; the sender loses 0.5 s between samples 20 and 21 of one chunk and the
    # electrode offset is different afterwards (30 mV -> -20 mV). Before the fix the filters
    # ran straight across the gap and windows after it were accepted with mV transients.
    rng = np.random.default_rng(2)
    buf = SignalBuffer(INFO, FilterConfig(), QualityConfig())
    n, size, t = 0, 50, 0.0
    gap_at = None
    while n < 3000:
        ts = t + np.arange(size) / 250.0
        off = np.full(size, 0.03)
        if n == 1000:
            ts = _with_gap(ts, 0.5, 21)
            off[21:] = -0.02
            gap_at = float(ts[21])
        elif n > 1000:
            off[:] = -0.02
        buf.feed(make_chunk(off + rng.standard_normal((3, size)) * 1e-5, ts))
        t, n = float(ts[-1]) + 1 / 250.0, n + size
    assert gap_at is not None
    accepted = []
    for start in np.arange(gap_at - 0.2, t - 1.0, 0.25):
        w = buf.window(float(start), 1.0)
        if isinstance(w, np.ndarray):
            peak_uv = float(np.abs(w).max()) * 1e6
            assert peak_uv < 100.0, f"window at {start:.2f} s accepted with a {peak_uv:.0f} µV peak"
            accepted.append(start)
    assert accepted and min(accepted) >= gap_at + QualityConfig().settle_s


def test_rate_is_measured_from_the_gap_inside_a_chunk() -> None:
    # A 10 s loss inside a chunk: the samples before it must not enter the rate measurement
    # (before the fix every chunk for ~4 s after was refused as "measured rate differs").
    rng = np.random.default_rng(3)
    buf = SignalBuffer(INFO, FilterConfig(), QualityConfig())
    reps = []
    for i, c in enumerate(_chunks(0.0, 3000, rng)):
        ts = c.timestamps + (10.0 if i >= 60 else 0.0)
        if i == 59:
            ts = _with_gap(ts, 10.0, 10)
        reps.append(buf.feed(make_chunk(c.data, ts)))
    assert all(r.ok for r in reps), [str(r) for r in reps if not r.ok][:2]


def test_empty_chunk_is_harmless() -> None:
    buf = SignalBuffer(INFO, FilterConfig(), QualityConfig())
    assert buf.feed(make_chunk(np.zeros((3, 0)), np.zeros(0))).ok  # was an IndexError
    assert buf.latest == -np.inf
    rng = np.random.default_rng(4)
    for c in _chunks(0.0, 500, rng):
        assert buf.feed(c).ok
    assert buf.feed(make_chunk(np.zeros((3, 0)), np.zeros(0))).ok
    assert isinstance(buf.window(0.5, 1.0), np.ndarray)
