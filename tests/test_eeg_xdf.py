"""XDF replay through pyxdf, on a file written here byte by byte (the XDF 1.0 layout)."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from telegrasp.commander.eeg.base import SourceError, find_gaps

pytest.importorskip("pyxdf")


def _chunk(tag: int, content: bytes) -> bytes:
    body = struct.pack("<H", tag) + content
    return struct.pack("<BI", 4, len(body)) + body


def _varlen(n: int) -> bytes:
    return struct.pack("<BI", 4, n)


def _header(sid: int, name: str, typ: str, chans: list[str], rate: float, fmt: str,
            units: tuple[str, ...] = ()) -> bytes:
    units = units or ("microvolts",) * len(chans)
    ch = "".join(f"<channel><label>{c}</label>" + (f"<unit>{u}</unit>" if u else "")
                 + "</channel>" for c, u in zip(chans, units, strict=True))
    xml = (f"<?xml version=\"1.0\"?><info><name>{name}</name><type>{typ}</type>"
           f"<channel_count>{len(chans)}</channel_count><nominal_srate>{rate}</nominal_srate>"
           f"<channel_format>{fmt}</channel_format><source_id>{name}-id</source_id>"
           f"<desc><channels>{ch}</channels></desc></info>")
    return _chunk(2, struct.pack("<I", sid) + xml.encode())


def write_xdf(path: Path, data_uv: np.ndarray, ts: np.ndarray, markers: list[tuple[float, str]],
              units: tuple[str, ...] = ()):
    out = b"XDF:" + _chunk(1, b"<?xml version=\"1.0\"?><info><version>1.0</version></info>")
    out += _header(1, "amp", "EEG", ["Oz", "O1"], 100.0, "float32", units)
    out += _header(2, "events", "Markers", ["m"], 0.0, "string")
    samples = b"".join(struct.pack("<Bd", 8, t) + struct.pack("<2f", *col)
                       for t, col in zip(ts, data_uv.T, strict=True))
    out += _chunk(3, struct.pack("<I", 1) + _varlen(len(ts)) + samples)
    msamples = b"".join(struct.pack("<Bd", 8, t) + _varlen(len(m)) + m.encode()
                        for t, m in markers)
    out += _chunk(3, struct.pack("<I", 2) + _varlen(len(markers)) + msamples)
    for sid, first, last, n in ((1, ts[0], ts[-1], len(ts)),
                                (2, markers[0][0], markers[-1][0], len(markers))):
        xml = (f"<?xml version=\"1.0\"?><info><first_timestamp>{first}</first_timestamp>"
               f"<last_timestamp>{last}</last_timestamp><sample_count>{n}</sample_count></info>")
        out += _chunk(6, struct.pack("<I", sid) + xml.encode())
    path.write_bytes(out)


def test_xdf_replay_delivers_eeg_in_volts_with_markers(tmp_path: Path) -> None:
    from telegrasp.commander.eeg.replay import XdfReplay

    ts = 50.0 + np.arange(300) / 100.0
    data = np.vstack([np.arange(300), -np.arange(300)]).astype(np.float32)  # sample counter
    path = tmp_path / "rec.xdf"
    write_xdf(path, data, ts, [(51.0, "onset"), (52.5, "end")])
    src = XdfReplay(path, chunk_s=0.25)
    assert src.info.ch_names == ("Oz", "O1") and src.info.rate == 100.0
    chunks = list(src.chunks())
    x = np.concatenate([c.data for c in chunks], axis=1)
    t = np.concatenate([c.timestamps for c in chunks])
    np.testing.assert_allclose(x[0], np.arange(300) * 1e-6, rtol=1e-6)  # µV -> V, no drops
    assert not find_gaps(t, 100.0)
    labels = [m.label for c in chunks for m in c.markers]
    assert labels == ["onset", "end"]
    with pytest.raises(SourceError, match="no stream 'nope'"):
        XdfReplay(path, stream="nope")


def test_xdf_replay_keeps_a_short_loss_as_a_gap(tmp_path: Path) -> None:
    # pyxdf's default dejitter fits one line across any gap under max(1 s, 500 samples), so a
    # 20-sample loss was smeared over the whole recording and no gap was found.
    from telegrasp.commander.eeg.replay import XdfReplay

    ts = 50.0 + np.arange(400) / 100.0
    ts[200:] += 0.2  # 20 samples lost at 52 s
    data = np.vstack([np.arange(400), -np.arange(400)]).astype(np.float32)
    path = tmp_path / "loss.xdf"
    write_xdf(path, data, ts, [(51.0, "onset")])
    chunks = list(XdfReplay(path, chunk_s=0.25).chunks())
    t = np.concatenate([c.timestamps for c in chunks])
    gaps = find_gaps(t, 100.0)
    assert len(gaps) == 1 and gaps[0][0] == 200 and gaps[0][1].missing == 20
    np.testing.assert_allclose(t, ts, atol=1e-9)


@pytest.mark.parametrize(("units", "factors"), [
    (("uV", "mV"), (1e-6, 1e-3)),  # each channel its own unit
    (("µV", ""), (1e-6, 1.0)),  # a channel without a unit is in volts
    (("microvolt", "nV"), (1e-6, 1e-9)),
])
def test_xdf_replay_scales_each_channel_by_its_own_unit(tmp_path: Path, units: tuple[str, ...],
                                                         factors: tuple[float, ...]) -> None:
    from telegrasp.commander.eeg.replay import XdfReplay

    ts = 50.0 + np.arange(100) / 100.0
    data = np.vstack([np.arange(100), np.arange(100)]).astype(np.float32)
    path = tmp_path / "rec.xdf"
    write_xdf(path, data, ts, [(51.0, "onset")], units)
    x = np.concatenate([c.data for c in XdfReplay(path).chunks()], axis=1)
    for row, factor in zip(x, factors, strict=True):
        np.testing.assert_allclose(row, np.arange(100) * factor, rtol=1e-6)


def test_xdf_replay_refuses_an_unknown_unit_naming_the_channel(tmp_path: Path) -> None:
    from telegrasp.commander.eeg.replay import XdfReplay

    path = tmp_path / "rec.xdf"
    write_xdf(path, np.zeros((2, 10), np.float32), 50.0 + np.arange(10) / 100.0,
              [(50.0, "onset")], ("uV", "furlongs"))
    with pytest.raises(SourceError, match="channel O1: unknown voltage unit 'furlongs'"):
        XdfReplay(path)
