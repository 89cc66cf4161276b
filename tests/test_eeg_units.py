"""Channel units: spellings, the LSL inlet's scaling to volts, the outlet's unit."""

from __future__ import annotations

import time
import uuid

import numpy as np
import pytest
from pydantic import ValidationError
from telegrasp.commander.eeg.base import SourceError, SourceInfo
from telegrasp.commander.eeg.config import LSLConfig
from telegrasp.commander.eeg.units import canonical_unit, scale_to_volts

RATE = 250.0


@pytest.mark.parametrize(("text", "canon", "scale"), [
    ("volts", "volts", 1.0), ("Volt", "volts", 1.0), ("V", "volts", 1.0), ("v", "volts", 1.0),
    ("millivolts", "millivolts", 1e-3), ("mV", "millivolts", 1e-3),
    ("microvolts", "microvolts", 1e-6), ("MICROVOLTS", "microvolts", 1e-6),
    ("microvolt", "microvolts", 1e-6), ("uV", "microvolts", 1e-6),
    ("\u00b5V", "microvolts", 1e-6), ("\u03bcV", "microvolts", 1e-6),
    (" uv ", "microvolts", 1e-6), ("nanovolts", "nanovolts", 1e-9), ("nV", "nanovolts", 1e-9),
])
def test_unit_spellings(text: str, canon: str, scale: float) -> None:
    assert canonical_unit(text) == canon
    assert scale_to_volts(text) == scale


@pytest.mark.parametrize("text", ["MV", "UV", "NV", "kV", "furlongs", "", "uVolts"])
def test_unknown_unit_is_refused_naming_it_and_the_accepted(text: str) -> None:
    with pytest.raises(ValueError, match=f"unknown voltage unit {text!r}.*microvolts/"):
        canonical_unit(text)


def test_lsl_unit_setting_is_canonical_and_checked() -> None:
    assert LSLConfig(unit="\u00b5V").unit == "microvolts"
    assert LSLConfig().unit is None
    with pytest.raises(ValidationError, match="unknown voltage unit 'parsecs'"):
        LSLConfig(unit="parsecs")


def test_unit_setting_by_environment_variable_named_in_the_error() -> None:
    from telegrasp.commander.config import CommanderConfig
    from telegrasp.commander.eeg.lsl import UNIT_SETTING
    from telegrasp.shared.config import load_config

    env = "TELEGRASP_COMMANDER__EEG__LSL__UNIT"
    assert env in UNIT_SETTING
    cfg = load_config(CommanderConfig, "commander", environ={env: "uV"})
    assert cfg.eeg.lsl.unit == "microvolts"


# -- the inlet, on loopback ----------------------------------------------------------------


def _raw_outlet(name: str, units: list[str | None]):
    """A plain pylsl outlet whose channels name ``units`` (None: no ``<unit>``)."""
    import pylsl

    si = pylsl.StreamInfo(name, "EEG", len(units), RATE, pylsl.cf_float32, name)
    chans = si.desc().append_child("channels")
    for i, u in enumerate(units):
        ch = chans.append_child("channel")
        ch.append_child_value("label", f"E{i + 1}")
        if u is not None:
            ch.append_child_value("unit", u)
    return pylsl.StreamOutlet(si, chunk_size=0, max_buffered=60)


def _bare_outlet(name: str, n: int):
    """A pylsl outlet with no channel description at all."""
    import pylsl

    return pylsl.StreamOutlet(pylsl.StreamInfo(name, "EEG", n, RATE, pylsl.cf_float32, name))


def _sines(n_ch: int, n: int, amp: float) -> np.ndarray:
    t = np.arange(n) / RATE
    return np.stack([amp * np.sin(2 * np.pi * (7 + i) * t) for i in range(n_ch)])


def _send_and_read(outlet, src, sent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Push ``sent (C, n)`` (in the outlet's units) in 25-sample chunks; read it all back."""
    from telegrasp.commander.eeg.lsl import local_clock

    n = sent.shape[1]
    ts = local_clock() - 10.0 + np.arange(n) / RATE
    for i in range(0, n, 25):
        outlet.push_chunk(np.ascontiguousarray(sent[:, i:i + 25].T, dtype=np.float32),
                          float(ts[min(i + 25, n) - 1]))
    data, stamps = [], []
    deadline = time.monotonic() + 10.0
    while sum(d.shape[1] for d in data) < n and time.monotonic() < deadline:
        c = src.read(timeout=0.2)
        if c is not None:
            data.append(c.data)
            stamps.append(c.timestamps)
    assert data, "nothing arrived"
    return np.concatenate(data, axis=1), np.concatenate(stamps)


@pytest.fixture
def name() -> str:
    pytest.importorskip("pylsl")
    return f"test-{uuid.uuid4().hex[:8]}"


@pytest.mark.parametrize(("unit", "factor", "unit_in"), [
    ("microvolts", 1e-6, "microvolts"), ("uV", 1e-6, "microvolts"),
    ("\u00b5V", 1e-6, "microvolts"), ("mV", 1e-3, "millivolts"),
    ("nanovolts", 1e-9, "nanovolts"), ("volts", 1.0, "volts"),
])
def test_lsl_inlet_scales_the_named_unit_to_volts(name, unit, factor, unit_in) -> None:
    from telegrasp.commander.eeg.lsl import LSLSource

    outlet = _raw_outlet(name, [unit, unit])
    src = LSLSource(name=name, resolve_timeout_s=10.0)
    src.open()
    try:
        assert src.info.unit_in == unit_in
        assert src.info.ch_types == ("EEG", "EEG")
        assert f"<unit>{unit}</unit>" in src.info.header_xml
        volts = _sines(2, 500, 40e-6)
        got, _ = _send_and_read(outlet, src, volts / factor)
        assert got.dtype == np.float32 and got.shape == (2, 500)
        np.testing.assert_allclose(got, volts, rtol=1e-5, atol=1e-12)
    finally:
        src.close()


def test_lsl_inlet_scales_each_channel_by_its_own_unit(name) -> None:
    from telegrasp.commander.eeg.lsl import LSLSource

    units = ["microvolts", "mV", "V", "nV"]
    factors = np.array([1e-6, 1e-3, 1.0, 1e-9])
    outlet = _raw_outlet(name, units)
    src = LSLSource(name=name, resolve_timeout_s=10.0)
    src.open()
    try:
        assert src.info.unit_in == "mixed:microvolts,millivolts,volts,nanovolts"
        volts = _sines(4, 500, 30e-6)
        got, _ = _send_and_read(outlet, src, volts / factors[:, None])
        np.testing.assert_allclose(got, volts, rtol=1e-5, atol=1e-12)
    finally:
        src.close()


def test_lsl_stream_without_units_needs_the_setting(name) -> None:
    from telegrasp.commander.eeg.lsl import LSLSource

    outlet = _raw_outlet(name, ["microvolts", None])
    src = LSLSource(name=name, resolve_timeout_s=10.0)
    with pytest.raises(SourceError) as err:
        src.open()
    msg = str(err.value)
    assert "names no unit for channel(s) E2" in msg
    assert "eeg.lsl.unit" in msg and "[commander.eeg.lsl]" in msg
    assert "TELEGRASP_COMMANDER__EEG__LSL__UNIT" in msg
    del outlet


def test_lsl_stream_without_description_is_read_with_the_setting(name) -> None:
    from telegrasp.commander.eeg.lsl import LSLSource

    outlet = _bare_outlet(name, 2)
    with pytest.raises(SourceError, match="names no unit for channel.s. ch1, ch2"):
        LSLSource(name=name, resolve_timeout_s=10.0).open()
    src = LSLSource(name=name, resolve_timeout_s=10.0, unit="uV")
    src.open()
    try:
        assert src.info.unit_in == "microvolts" and src.info.ch_names == ("ch1", "ch2")
        volts = _sines(2, 250, 20e-6)
        got, _ = _send_and_read(outlet, src, volts * 1e6)
        np.testing.assert_allclose(got, volts, rtol=1e-5, atol=1e-12)
    finally:
        src.close()


def test_lsl_setting_fills_missing_units_and_must_agree_with_named_ones(name) -> None:
    from telegrasp.commander.config import CommanderConfig
    from telegrasp.commander.eeg.lsl import LSLSource
    from telegrasp.shared.config import load_config

    outlet = _raw_outlet(name, ["mV", None])
    cfg = load_config(CommanderConfig, "commander",
                      overrides={"eeg": {"lsl": {"name": name, "unit": "millivolts",
                                                 "resolve_timeout_s": 10.0}}})
    src = LSLSource.from_config(cfg.eeg)
    src.open()
    try:
        assert src.info.unit_in == "millivolts"
        volts = _sines(2, 250, 20e-6)
        got, _ = _send_and_read(outlet, src, volts * 1e3)
        np.testing.assert_allclose(got, volts, rtol=1e-5, atol=1e-12)
    finally:
        src.close()
    with pytest.raises(SourceError, match=r"channel 'E1' is in millivolts \(unit 'mV'\) but "
                                          r"eeg.lsl.unit is 'microvolts'"):
        LSLSource(name=name, resolve_timeout_s=10.0, unit="microvolts").open()


def test_lsl_unit_that_is_no_voltage_is_refused_naming_channel_and_unit(name) -> None:
    from telegrasp.commander.eeg.lsl import LSLSource

    outlet = _raw_outlet(name, ["microvolts", "furlongs"])
    with pytest.raises(SourceError, match="channel 'E2' has unit 'furlongs', which is not a "
                                          "voltage unit; accepted: volts"):
        LSLSource(name=name, resolve_timeout_s=10.0).open()
    with pytest.raises(SourceError, match="eeg.lsl.unit: unknown voltage unit 'kV'"):
        LSLSource(name=name, unit="kV")
    del outlet


def test_lsl_outlet_publishes_in_its_unit(name) -> None:
    import pylsl
    from telegrasp.commander.eeg.base import make_chunk
    from telegrasp.commander.eeg.lsl import LSLOutlet, LSLSource, local_clock

    outlet = LSLOutlet(SourceInfo(name, ("Oz", "O1"), RATE, ch_types=("EEG", "EOG")),
                       source_id=name, unit="uV")
    assert outlet.unit == "microvolts"
    src = LSLSource(name=name, resolve_timeout_s=10.0)
    src.open()
    try:
        assert src.info.unit_in == "microvolts" and src.info.ch_types == ("EEG", "EOG")
        volts = _sines(2, 250, 50e-6).astype(np.float32)
        ts = local_clock() - 5.0 + np.arange(250) / RATE
        outlet.push(make_chunk(volts, ts))
        got: list[np.ndarray] = []
        deadline = time.monotonic() + 10.0
        while sum(g.shape[1] for g in got) < 250 and time.monotonic() < deadline:
            c = src.read(timeout=0.2)
            if c is not None:
                got.append(c.data)
        np.testing.assert_allclose(np.concatenate(got, 1), volts, rtol=1e-5, atol=1e-12)
        # what goes over the wire is in microvolts (what other LSL clients read)
        raw = pylsl.StreamInlet(pylsl.resolve_byprop("name", name, 1, 5.0)[0])
        raw.open_stream(timeout=5.0)
        outlet.push(make_chunk(volts[:, :25], ts[:25] + 2.0))
        samples, _ = raw.pull_chunk(timeout=5.0, max_samples=25)
        deadline = time.monotonic() + 5.0
        while len(samples) < 25 and time.monotonic() < deadline:
            more, _ = raw.pull_chunk(timeout=0.5, max_samples=25 - len(samples))
            samples += more
        np.testing.assert_allclose(np.asarray(samples).T, volts[:, :25] * 1e6, rtol=1e-5)
        raw.close_stream()
    finally:
        src.close()
        outlet.close()
    with pytest.raises(ValueError, match="unknown voltage unit 'MV'"):
        LSLOutlet(SourceInfo(name, ("Oz",), RATE), unit="MV")


def test_microvolt_stream_of_50_uv_is_not_refused_as_saturated(name) -> None:
    # The inlet ignored the sender's unit: a BrainVision-style stream in microvolts was read
    # as volts, so +-50 uV arrived as +-50 V and every window was refused as saturated.
    from telegrasp.commander.eeg.lsl import LSLSource
    from telegrasp.commander.signal.config import FilterConfig, QualityConfig
    from telegrasp.commander.signal.online import SignalBuffer

    outlet = _raw_outlet(name, ["microvolts"] * 3)
    src = LSLSource(name=name, resolve_timeout_s=10.0)
    src.open()
    try:
        uv = _sines(3, 1500, 50.0)  # 6 s of +-50 uV
        got, ts = _send_and_read(outlet, src, uv)
    finally:
        src.close()
    assert np.abs(got).max() == pytest.approx(50e-6, rel=1e-3)
    from telegrasp.commander.eeg.base import make_chunk

    buf = SignalBuffer(src.info, FilterConfig(), QualityConfig())
    for i in range(0, got.shape[1], 10):
        buf.feed(make_chunk(got[:, i:i + 10], ts[i:i + 10]))
    win = buf.window(float(ts[0]) + 3.0, 2.0)
    assert isinstance(win, np.ndarray), win
    assert buf.judge(float(ts[0]) + 3.0, float(ts[0]) + 5.0) is None
    # the same samples as volts (the old reading) are refused
    bad = SignalBuffer(src.info, FilterConfig(), QualityConfig())
    bad.feed(make_chunk(got * 1e6, ts))
    assert "saturated" in bad.judge(float(ts[0]) + 3.0, float(ts[0]) + 5.0)
