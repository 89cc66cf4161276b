"""One contract suite for every EEG source that can run here (LSL on loopback included)."""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from telegrasp.commander.eeg.base import EEGSource, GapDetector, SourceError, find_gaps
from telegrasp.commander.eeg.config import EEGConfig
from telegrasp.commander.eeg.registry import SOURCES, open_source, source_class
from telegrasp.commander.virtual.config import EXO, PAPER, PopulationConfig
from telegrasp.commander.virtual.dataset import simulate_subject


def _npz(tmp: Path) -> Path:
    d = simulate_subject(EXO.model_copy(update={"trials_per_class": 1, "sessions": 1,
                                                "gaze_s": 1.0}), PopulationConfig(), 0, 0)
    path = tmp / "subject01.npz"
    np.savez(path, **d)
    return path


@pytest.fixture(params=["virtual", "npz", "xdf", "lsl", "brainflow"])
def source(request, tmp_path) -> Iterator[tuple[EEGSource, object]]:
    kind = request.param
    feeder = None
    if kind == "virtual":
        src = open_source(EEGConfig(source="virtual"))
    elif kind == "npz":
        cfg = EEGConfig(source="npz", replay={"path": _npz(tmp_path), "realtime": False})
        src = open_source(cfg)
    elif kind == "xdf":
        pytest.importorskip("pyxdf")
        from test_eeg_xdf import write_xdf

        ts = 10.0 + np.arange(400) / 100.0
        rng = np.random.default_rng(0)
        write_xdf(tmp_path / "r.xdf", rng.standard_normal((2, 400)).astype(np.float32), ts,
                  [(11.0, "onset")])
        src = open_source(EEGConfig(source="xdf", replay={"path": tmp_path / "r.xdf",
                                                          "realtime": False}))
    elif kind == "brainflow":
        pytest.importorskip("brainflow")
        src = open_source(EEGConfig(source="brainflow"))
    else:
        pytest.importorskip("pylsl")
        from telegrasp.commander.eeg.base import make_chunk
        from telegrasp.commander.eeg.lsl import LSLOutlet, LSLSource, local_clock
        from telegrasp.commander.eeg.virtual import VirtualSource

        name = f"test-{uuid.uuid4().hex[:8]}"
        virt = VirtualSource.from_config(EEGConfig().model_copy())
        outlet = LSLOutlet(virt.info.__class__(name, virt.info.ch_names, virt.info.rate),
                           source_id=name)
        src = LSLSource(name=name, resolve_timeout_s=10.0)

        offset = local_clock() - 0.5  # simulated time -> the LSL clock

        def feeder() -> None:
            for _ in range(5):
                c = virt.read()
                outlet.push(make_chunk(c.data, c.timestamps + offset))

        feeder.outlet = outlet  # type: ignore[attr-defined]
    src.open()
    try:
        yield src, feeder
    finally:
        src.close()


def _collect(src: EEGSource, feeder, n_min: int = 20, deadline_s: float = 10.0):
    chunks = []
    end = time.monotonic() + deadline_s
    while sum(c.n_samples for c in chunks) < n_min and time.monotonic() < end:
        if feeder is not None:
            feeder()
        c = src.read(timeout=0.5)
        if c is not None:
            chunks.append(c)
    return chunks


def test_contract_chunks(source) -> None:
    src, feeder = source
    info = src.info
    assert info.n_channels >= 1 and info.rate > 0
    assert len(set(info.ch_names)) == info.n_channels
    chunks = _collect(src, feeder)
    assert chunks, f"{src.kind} delivered nothing"
    for c in chunks:
        assert c.data.dtype == np.float32 and c.data.shape[0] == info.n_channels
        assert c.timestamps.dtype == np.float64 and c.timestamps.shape == (c.n_samples,)
        assert np.all(np.isfinite(c.data))
    ts = np.concatenate([c.timestamps for c in chunks])
    assert np.all(np.diff(ts) > 0), f"{src.kind}: timestamps must increase on one clock"
    # every source's timestamps are exact here (LSL: the sender stamps them exactly and the
    # inlet only time-corrects and smooths; BrainFlow's are rebuilt from its package counter)
    gaps = find_gaps(ts, info.rate, tolerance=1.5)
    assert not gaps, f"{src.kind}: gaps in a healthy stream: {gaps[:3]}"
    # volts, not microvolts: EEG is well under 1 V
    assert np.abs(np.concatenate([c.data for c in chunks], 1)).max() < 1.0


def test_registry_lists_all_backends_and_names_unknown() -> None:
    assert set(SOURCES) == {"virtual", "lsl", "brainflow", "npz", "xdf"}
    with pytest.raises(SourceError, match="unknown EEG source 'nope'"):
        source_class("nope")


def test_gap_detector_finds_loss_across_chunks() -> None:
    g = GapDetector(250.0)
    assert g.feed(np.arange(10) / 250) == []
    found = g.feed(np.arange(20, 30) / 250)
    assert len(found) == 1 and found[0][0] == 0 and found[0][1].missing == 10
    assert find_gaps(np.array([0, 0.004, 0.008, 0.1]), 250.0)[0][0] == 3


def test_timestamp_smoother_removes_push_jitter_and_keeps_a_loss_as_a_step() -> None:
    from telegrasp.commander.eeg.base import TimestampSmoother

    rng = np.random.default_rng(0)
    rate, size = 250.0, 25
    true = np.arange(5000) / rate + 100.0
    true[2500:] += 50 / rate  # 50 samples (0.2 s) lost at 110 s
    # each chunk stamped from its push time: 0..8 ms late
    raw = true + np.repeat(rng.uniform(0, 0.008, true.size // size), size)
    assert find_gaps(raw, rate), "the jitter alone must be enough to fake gaps"
    sm = TimestampSmoother(rate, half_life_s=5.0, jump_s=0.05)
    out = np.concatenate([sm(raw[i:i + size]) for i in range(0, raw.size, size)])
    gaps = find_gaps(out, rate)
    assert len(gaps) == 1 and gaps[0][0] == 2500 and abs(gaps[0][1].missing - 50) <= 2
    err = np.abs(out - true - 0.004)  # the mean push delay stays (a constant latency)
    assert err[250:2500].max() < 0.002 and err[2750:].max() < 0.002
    assert sm.restarts == 1


def test_lsl_inlet_passes_a_sample_loss_as_a_step() -> None:
    # liblsl's own dejitter (90 s half-time fit) absorbed a 0.2 s loss slowly: no gap was
    # found and the timestamps after it were wrong by up to 0.2 s for many seconds.
    pytest.importorskip("pylsl")
    from telegrasp.commander.eeg.base import SourceInfo, make_chunk
    from telegrasp.commander.eeg.lsl import LSLOutlet, LSLSource, local_clock

    name = f"test-{uuid.uuid4().hex[:8]}"
    info = SourceInfo(name, ("Oz", "O1"), 250.0)
    outlet = LSLOutlet(info, source_id=name)
    src = LSLSource(name=name, resolve_timeout_s=10.0)
    src.open()
    try:
        t0 = local_clock() - 10.0
        sent = t0 + np.arange(2000) / 250.0
        sent[1000:] += 50 / 250.0  # 50 samples lost after 4 s
        got: list[np.ndarray] = []
        for i in range(0, 2000, 25):
            outlet.push(make_chunk(np.zeros((2, 25)), sent[i:i + 25]))
        deadline = time.monotonic() + 10.0
        while sum(g.size for g in got) < 2000 and time.monotonic() < deadline:
            c = src.read(timeout=0.2)
            if c is not None:
                got.append(c.timestamps)
        ts = np.concatenate(got)
        assert ts.size == 2000
        gaps = find_gaps(ts, 250.0)
        assert len(gaps) == 1 and gaps[0][0] == 1000 and abs(gaps[0][1].missing - 50) <= 1
        assert np.abs(ts - sent).max() < 0.002
    finally:
        src.close()
        outlet.close()


def test_npz_replay_marks_cues_and_leaves_gaps_between_epochs(tmp_path) -> None:
    from telegrasp.commander.eeg.replay import NpzReplay

    src = NpzReplay(_npz(tmp_path), chunk_s=0.5, epoch_gap_s=1.0)
    chunks = list(src.chunks())
    ts = np.concatenate([c.timestamps for c in chunks])
    markers = [m for c in chunks for m in c.markers]
    n_ep = np.load(tmp_path / "subject01.npz")["X"].shape[0]
    assert len(markers) == n_ep and {m.label for m in markers} == {"cue"}
    assert len(find_gaps(ts, src.info.rate)) == n_ep - 1
    assert src.exhausted


def test_npz_replay_refuses_wrong_layout(tmp_path) -> None:
    from telegrasp.commander.eeg.replay import NpzReplay

    bad = tmp_path / "bad.npz"
    np.savez(bad, X=np.zeros((2, 3, 10)))
    with pytest.raises(SourceError, match="lacks keys"):
        NpzReplay(bad)


def _push_lsl(outlet, n: int = 10) -> None:
    """Push ``n`` samples of two channels at 100 Hz, stamped up to now."""
    from telegrasp.commander.eeg.base import make_chunk
    from telegrasp.commander.eeg.lsl import local_clock

    t = local_clock()
    outlet.push(make_chunk(np.ones((2, n)) * 1e-6, t - np.arange(n)[::-1] / 100.0))


def _read_pushed(src, outlet, tries: int) -> object:
    """Push and read until the source delivers a chunk (None if it never does)."""
    got = None
    for _ in range(tries):
        _push_lsl(outlet)
        got = src.read(timeout=0.2) or got
        if got is not None:
            break
    return got


def test_lsl_watchdog_reconnects_to_restarted_sender() -> None:
    pytest.importorskip("pylsl")
    from telegrasp.commander.eeg.base import SourceInfo
    from telegrasp.commander.eeg.lsl import LSLOutlet, LSLSource

    name = f"test-{uuid.uuid4().hex[:8]}"
    info = SourceInfo(name, ("Oz", "O1"), 100.0)

    first = LSLOutlet(info, source_id=name + "-a")
    src = LSLSource(name=name, resolve_timeout_s=10.0, no_data_timeout_s=0.3)
    src.open()
    try:
        assert _read_pushed(src, first, 20) is not None
        first.close()
        del first
        second = LSLOutlet(info, source_id=name + "-b")  # restarted with a new id
        deadline = time.monotonic() + 15.0
        while src.reconnects == 0 and time.monotonic() < deadline:
            src.read(timeout=0.2)
        assert src.reconnects >= 1 and src.info.source_id == name + "-b"
        assert _read_pushed(src, second, 30) is not None
        second.close()
    finally:
        src.close()


def test_lsl_reconnect_to_a_reordered_montage_is_refused() -> None:
    # Only the channel count and rate were compared after a reconnect, so a sender that came
    # back with O1 and Oz swapped was decoded through the filters calibrated for Oz, O1.
    pytest.importorskip("pylsl")
    from telegrasp.commander.eeg.base import SourceInfo
    from telegrasp.commander.eeg.lsl import LSLOutlet, LSLSource

    name = f"test-{uuid.uuid4().hex[:8]}"

    first = LSLOutlet(SourceInfo(name, ("Oz", "O1"), 100.0), source_id=name + "-a")
    src = LSLSource(name=name, resolve_timeout_s=10.0, no_data_timeout_s=0.3)
    src.open()
    second = None
    try:
        assert _read_pushed(src, first, 20) is not None
        first.close()
        del first
        second = LSLOutlet(SourceInfo(name, ("O1", "Oz"), 100.0), source_id=name + "-b")
        deadline = time.monotonic() + 15.0
        with pytest.raises(SourceError, match=r"channels \['O1', 'Oz'\], was \['Oz', 'O1'\]"):
            while time.monotonic() < deadline:
                src.read(timeout=0.2)
        assert src.reconnects == 0 and src.info.ch_names == ("Oz", "O1")
    finally:
        if second is not None:
            second.close()
        src.close()


def test_brainflow_missing_package_message(monkeypatch) -> None:
    import builtins
    import sys

    real_import = builtins.__import__

    def fake(name, *a, **k):
        if name.startswith("brainflow"):
            raise ImportError("No module named 'brainflow'")
        return real_import(name, *a, **k)

    monkeypatch.delitem(sys.modules, "telegrasp.commander.eeg.brainflow_source", raising=False)
    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(SourceError, match="brainflow.*pip install brainflow"):
        source_class("brainflow")


def test_virtual_source_paper_preset_is_default() -> None:
    src = open_source(EEGConfig())
    assert src.info.ch_names == PAPER.ch_names and src.info.rate == 250.0


def test_brainflow_counter_turns_drops_into_gaps_and_bursts_into_regular_stamps() -> None:
    pytest.importorskip("brainflow")
    from telegrasp.commander.eeg.brainflow_source import BrainFlowSource

    src = BrainFlowSource()  # synthetic board; not started, only the timestamp logic
    rows = max(src.pkg_row, src.ts_row, *src.rows) + 1

    def block(pkgs, t_burst):
        d = np.zeros((rows, len(pkgs)))
        d[src.pkg_row] = np.asarray(pkgs) % 256
        d[src.ts_row] = t_burst  # the whole burst stamped at one instant
        return d

    t1 = src._timestamps(block(np.arange(250, 260), 100.0))
    t2 = src._timestamps(block(np.arange(260, 270), 100.04))  # wraps at 256
    t3 = src._timestamps(block(np.arange(275, 280), 100.1))  # 5 packages lost
    ts = np.concatenate([t1, t2, t3])
    assert np.allclose(np.diff(ts)[:19], 1 / 250.0)
    gaps = find_gaps(ts, 250.0)
    assert len(gaps) == 1 and gaps[0][0] == 20 and gaps[0][1].missing == 5


def test_npz_replay_in_real_time_is_paced(tmp_path) -> None:
    from telegrasp.commander.eeg.replay import NpzReplay

    path = tmp_path / "tiny.npz"
    np.savez(path, X=np.zeros((1, 2, 64), np.float32), y=np.array([1], np.int8),
             freqs=np.array([np.nan, 10.0], np.float32), ch_names=np.array(["Oz", "O1"]),
             sfreq=np.array(128), tmin=np.array(0.0), session=np.array([0], np.int8))
    t0 = time.monotonic()
    n = sum(c.n_samples for c in NpzReplay(path, chunk_s=0.1, realtime=True).chunks())
    elapsed = time.monotonic() - t0
    assert n == 64
    assert elapsed >= 0.35  # 0.5 s of samples, the first chunk is due at once
    t0 = time.monotonic()
    list(NpzReplay(path, chunk_s=0.1, realtime=False).chunks())
    assert time.monotonic() - t0 < 0.3
