"""Recordings a lab can file: clock offsets, per-channel types and units, the EEG source's header.

pyxdf (as MNE, EEGLAB and LabRecorder's readers) synchronises clocks by
default; without ClockOffset chunks it warned "Segments and clock-segments
differ" on every load of our files.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from telegrasp.commander.eeg.base import SourceInfo
from telegrasp.shared.recorder import SessionRecorder, StreamInfo, eeg_stream_info

pyxdf = pytest.importorskip("pyxdf", reason="pyxdf (extra: xdf) reads the recordings back")
LABELS = ("Oz", "O1", "O2")


class Clock:
    """A settable session clock."""

    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _write(path: Path, seconds: float = 12.0) -> None:
    """12 s of 3-channel EEG at 250 Hz and a few markers, flushed every second of its clock."""
    clock = Clock()
    rng = np.random.default_rng(1)
    with SessionRecorder(path, "lab", flush_s=60.0, clock=clock) as rec:
        e = rec.add_stream(StreamInfo("EEG", "EEG", 3, 250.0, "float32", LABELS,
                                      units=("volts",) * 3, types=("EEG", "EEG", "EOG")))
        m = rec.add_stream(StreamInfo("telegrasp-markers", "Markers", 1, 0.0, "string",
                                      ("event",), types=("Markers",)))
        for k in range(int(seconds)):
            t = clock.t + np.arange(250) / 250.0
            rec.push(e, rng.standard_normal((250, 3)) * 1e-5, t)
            rec.marker(m, f"onset trial={k + 1} substep=translate intended=3", clock.t + 0.5)
            clock.t += 1.0
            rec.flush()


def _load(path: Path, **kw: object) -> dict:
    streams, _ = pyxdf.load_xdf(str(path), **kw)
    return {s["info"]["name"][0]: s for s in streams}


def test_pyxdf_synchronises_and_dejitters_without_a_warning(tmp_path, caplog):
    path = tmp_path / "s.xdf"
    _write(path)
    raw = _load(path, synchronize_clocks=False, dejitter_timestamps=False)
    with caplog.at_level(logging.WARNING, logger="pyxdf"):
        synced = _load(path)  # pyxdf's defaults: synchronize_clocks and dejitter_timestamps
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING] == []
    for name in ("EEG", "telegrasp-markers"):
        s = synced[name]
        # LabRecorder's pattern: one offset with the header, every 5 s, one at close; all 0
        assert len(s["clock_times"]) >= 4, s["clock_times"]
        assert np.all(np.diff(s["clock_times"]) > 0) and set(s["clock_values"]) == {0.0}
        assert s["info"]["clock_segments"] == s["info"]["segments"]
        np.testing.assert_allclose(s["time_stamps"], raw[name]["time_stamps"], atol=1e-6)
    assert synced["EEG"]["info"]["effective_srate"] == pytest.approx(250.0, rel=1e-6)


def test_every_channel_has_its_label_type_and_unit(tmp_path):
    path = tmp_path / "s.xdf"
    _write(path, 2.0)
    s = _load(path, synchronize_clocks=False)
    chans = s["EEG"]["info"]["desc"][0]["channels"][0]["channel"]
    assert [(c["label"][0], c["type"][0], c["unit"][0]) for c in chans] == [
        ("Oz", "EEG", "volts"), ("O1", "EEG", "volts"), ("O2", "EOG", "volts")]
    (marker,) = s["telegrasp-markers"]["info"]["desc"][0]["channels"][0]["channel"]
    assert marker["type"] == ["Markers"]


def _lsl_header(unit: str) -> str:
    """A real LSL stream header (pylsl ``as_xml()``), with per-channel units."""
    pylsl = pytest.importorskip("pylsl")
    info = pylsl.StreamInfo("actiCHamp-123", "EEG", 3, 500.0, pylsl.cf_float32, "amp-123")
    chans = info.desc().append_child("channels")
    for label in LABELS:
        ch = chans.append_child("channel")
        ch.append_child_value("label", label)
        ch.append_child_value("unit", unit)
        ch.append_child_value("type", "EEG")
    info.desc().append_child("acquisition").append_child_value("manufacturer", "Brain <&> Co")
    return info.as_xml()


def test_the_eeg_stream_stores_volts_and_keeps_the_sources_own_header(tmp_path):
    src = SourceInfo("actiCHamp-123", LABELS, 500.0, "amp-123", unit_in="microvolts",
                     header_xml=_lsl_header("microvolts"), ch_types=("EEG", "EEG", "EOG"))
    path = tmp_path / "s.xdf"
    with SessionRecorder(path, "lab") as rec:
        e = rec.add_stream(eeg_stream_info(src))
        rec.push(e, np.full((10, 3), 5e-5), 1.0 + np.arange(10) / 500.0)
    s = _load(path)["actiCHamp-123"]
    info = s["info"]
    assert info["source_id"] == ["amp-123"] and info["nominal_srate"] == ["500.0"]
    desc = info["desc"][0]
    chans = desc["channels"][0]["channel"]
    assert [(c["label"][0], c["type"][0], c["unit"][0]) for c in chans] == [
        ("Oz", "EEG", "volts"), ("O1", "EEG", "volts"), ("O2", "EOG", "volts")]
    assert desc["unit_in"] == ["microvolts"]
    header = desc["source_header"][0]["info"][0]  # nested: its fields are readable
    assert header["name"] == ["actiCHamp-123"] and header["source_id"] == ["amp-123"]
    amp_units = [c["unit"][0] for c in header["desc"][0]["channels"][0]["channel"]]
    assert amp_units == ["microvolts"] * 3
    assert header["desc"][0]["acquisition"][0]["manufacturer"] == ["Brain <&> Co"]
    np.testing.assert_allclose(s["time_series"], 5e-5, rtol=1e-6)


def test_a_source_header_that_is_not_xml_is_kept_as_text(tmp_path):
    src = SourceInfo("amp", LABELS, 250.0, header_xml="board 0 <synthetic> & more")
    path = tmp_path / "s.xdf"
    with SessionRecorder(path, "lab") as rec:
        rec.add_stream(eeg_stream_info(src))
    desc = _load(path)["amp"]["info"]["desc"][0]
    assert desc["source_header"] == ["board 0 <synthetic> & more"]
    assert desc["unit_in"] == ["volts"]
    assert [c["type"][0] for c in desc["channels"][0]["channel"]] == ["EEG"] * 3


def test_bad_stream_descriptions_are_refused(tmp_path):
    with SessionRecorder(tmp_path / "s.xdf") as rec:
        with pytest.raises(ValueError, match="2 units for 3 channels"):
            rec.add_stream(StreamInfo("EEG", "EEG", 3, 250.0, "float32", units=("V", "V")))
        with pytest.raises(ValueError, match="1 types for 3 channels"):
            rec.add_stream(StreamInfo("EEG", "EEG", 3, 250.0, "float32", types=("EEG",)))
        with pytest.raises(ValueError, match="desc_xml is not well-formed"):
            rec.add_stream(StreamInfo("EEG", "EEG", 3, 250.0, "float32", desc_xml="<a>"))
