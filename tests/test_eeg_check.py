"""`telegrasp eeg-check`: the measures on known signals, and the command over real LSL."""

from __future__ import annotations

import json
import struct
import threading
import uuid
from pathlib import Path

import numpy as np
import pytest
from telegrasp.commander.eeg.base import SourceInfo, make_chunk
from telegrasp.commander.eeg.check import (
    Capture,
    format_table,
    line_noise_uv,
    measured_rate,
    spectra,
    summarise,
)
from telegrasp.commander.signal.config import QualityConfig
from typer.testing import CliRunner

RATE = 250.0
NAMES = ("O1", "Oz", "O2", "Pz")
# per channel: (amplitude uV, frequency Hz) of the "EEG" sine, and the mains amplitude, uV
SIGNAL = {"O1": (20.0, 10.0, 5.0), "Oz": (30.0, 13.0, 2.0), "O2": (0.0, 0.0, 0.0),
          "Pz": (10.0, 7.0, 0.0)}
NOISE_UV = 1.0


def _expected_rms(name: str) -> float:
    a, _, m = SIGNAL[name]
    if name == "O2":
        return 0.0
    return float(np.sqrt(a ** 2 / 2 + m ** 2 / 2 + NOISE_UV ** 2))


def _signal_uv(k: np.ndarray, rng: np.random.Generator, mains_hz: float = 50.0) -> np.ndarray:
    """The four channels at sample indices ``k``, µV; O2 is flat (a constant)."""
    t = k / RATE
    rows = []
    for name in NAMES:
        a, f, m = SIGNAL[name]
        if name == "O2":
            rows.append(np.full(t.size, 12.5))
            continue
        rows.append(a * np.sin(2 * np.pi * f * t) + m * np.sin(2 * np.pi * mains_hz * t + 0.3)
                    + rng.normal(0, NOISE_UV, t.size))
    return np.stack(rows)


def _capture(seconds: float = 8.0, mains_hz: float = 50.0, chunk: int = 10) -> Capture:
    rng = np.random.default_rng(1)
    n = int(seconds * RATE)
    k = np.arange(n)
    data = _signal_uv(k, rng, mains_hz) * 1e-6
    ts = 100.0 + k / RATE
    chunks = [make_chunk(data[:, i:i + chunk], ts[i:i + chunk]) for i in range(0, n, chunk)]
    receipts = [float(c.timestamps[-1]) + 0.002 for c in chunks]
    info = SourceInfo("amp", NAMES, RATE, unit_in="microvolts")
    return Capture.from_chunks(info, chunks, receipts)


@pytest.mark.parametrize("mains_hz", [50.0, 50.2, 49.8])
def test_measures_of_known_sines(mains_hz: float) -> None:
    res = summarise(_capture(mains_hz=mains_hz), 50.0, QualityConfig(), source="test")
    ch = {c["name"]: c for c in res["channels"]}
    for name in NAMES:
        assert set(ch[name]) == {"name", "rms_uv", "line_noise_uv", "flat", "saturated"}
        assert not ch[name]["saturated"]
        if name != "O2":
            assert ch[name]["rms_uv"] == pytest.approx(_expected_rms(name), rel=0.05)
            assert not ch[name]["flat"]
    assert ch["O1"]["line_noise_uv"] == pytest.approx(5.0, rel=0.1)
    assert ch["Oz"]["line_noise_uv"] == pytest.approx(2.0, rel=0.1)
    assert ch["Pz"]["line_noise_uv"] < 0.3
    assert ch["O2"]["flat"] and ch["O2"]["rms_uv"] == 0.0
    assert res["ok"] is False
    assert res["rate_hz"] == pytest.approx(RATE, rel=1e-3)
    assert res["clock_offset_s"] == pytest.approx(0.002, abs=1e-6)
    assert res["unit_in"] == "microvolts" and res["gaps"] == {"count": 0, "missing_samples": 0}
    text = format_table(res)
    assert "O2" in text and "FLAT" in text and "signal bad" in text


def test_line_noise_is_the_peak_amplitude_at_60_hz() -> None:
    t = np.arange(int(10 * RATE)) / RATE
    x = np.stack([8e-6 * np.sin(2 * np.pi * 60 * t), 8e-6 * np.sin(2 * np.pi * 50 * t)])
    f, p = spectra(x, RATE)
    got = line_noise_uv(f, p, 60.0)
    assert got[0] == pytest.approx(8.0, rel=0.02) and got[1] < 0.1


def test_saturation_clipping_and_non_finite_are_flagged() -> None:
    cap = _capture(seconds=4.0)
    data = cap.data.copy()
    data[0, 100] = 0.5  # one sample beyond the 0.4 V rail
    data[1] = np.clip(data[1], -10e-6, 10e-6)  # clipped at +-10 uV: a third of the samples
    data[3, 5] = np.nan
    res = summarise(Capture(cap.info, data, cap.timestamps, cap.receipts, cap.counts,
                            cap.newest), 50.0)
    sat = {c["name"]: c["saturated"] for c in res["channels"]}
    assert sat == {"O1": True, "Oz": True, "O2": False, "Pz": True}


def test_gaps_and_rate_from_arrival() -> None:
    cap = _capture(seconds=6.0)
    keep = np.ones(cap.n_samples, bool)
    keep[500:550] = False  # 50 samples lost
    res = summarise(Capture(cap.info, cap.data[:, keep], cap.timestamps[keep], cap.receipts,
                            cap.counts, cap.newest), 50.0)
    assert res["gaps"] == {"count": 1, "missing_samples": 50}
    # a sender that stamps nominal times but delivers 2 % slow: the arrival rate says so
    r = np.arange(100) * 0.04 / 0.98
    assert measured_rate(r, np.full(100, 10), np.arange(1000) / RATE) == pytest.approx(
        RATE * 0.98, rel=1e-6)


def test_nothing_received_is_an_error() -> None:
    info = SourceInfo("amp", NAMES, RATE)
    with pytest.raises(ValueError, match="0 sample.s. from 'amp'"):
        summarise(Capture.from_chunks(info, [], []), 50.0)
    with pytest.raises(ValueError, match="below Nyquist"):
        summarise(_capture(seconds=1.0), 130.0)


# -- the command -------------------------------------------------------------------------


class _Sender:
    """An amplifier app on this host: publishes :data:`SIGNAL` in microvolts in real time."""

    def __init__(self, name: str) -> None:
        from telegrasp.commander.eeg.lsl import LSLOutlet

        self.outlet = LSLOutlet(SourceInfo(name, NAMES, RATE), source_id=name,
                                unit="microvolts")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="eeg-sender")

    def _run(self) -> None:
        from telegrasp.commander.eeg.lsl import local_clock

        rng = np.random.default_rng(2)
        t0, sent = local_clock(), 0
        while not self._stop.wait(0.01):
            due = int((local_clock() - t0) * RATE) + 1
            if due > sent:
                k = np.arange(sent, due)
                self.outlet.push(make_chunk(_signal_uv(k, rng) * 1e-6, t0 + k / RATE))
                sent = due

    def __enter__(self) -> _Sender:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.outlet.close()


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


@pytest.mark.realtime
def test_eeg_check_over_lsl_reports_the_known_signal(tmp_path: Path) -> None:
    pytest.importorskip("pylsl")
    from telegrasp.lab.cli import app

    name = f"check-{uuid.uuid4().hex[:8]}"
    js, png = tmp_path / "check.json", tmp_path / "check.png"
    with _Sender(name):
        res = CliRunner().invoke(app, ["eeg-check", "--source", "lsl", "--lsl-name", name,
                                       "--seconds", "3", "--json", str(js), "--png", str(png)])
    assert res.exit_code == 1, res.output  # O2 is flat
    out = json.loads(js.read_text())
    assert {"rate_hz", "unit_in", "clock_offset_s", "gaps", "channels"} <= set(out)
    assert out["unit_in"] == "microvolts" and out["source"] == "lsl"
    assert out["rate_hz"] == pytest.approx(RATE, rel=0.01)
    assert 0 <= out["clock_offset_s"] < 0.05
    assert out["gaps"]["count"] == 0
    assert abs(out["lsl_time_correction_s"]) < 1e-3
    ch = {c["name"]: c for c in out["channels"]}
    assert list(ch) == list(NAMES)
    for n in ("O1", "Oz", "Pz"):
        assert ch[n]["rms_uv"] == pytest.approx(_expected_rms(n), rel=0.05)
        assert not ch[n]["flat"] and not ch[n]["saturated"]
    assert ch["O1"]["line_noise_uv"] == pytest.approx(5.0, rel=0.1)
    assert ch["Oz"]["line_noise_uv"] == pytest.approx(2.0, rel=0.1)
    assert ch["O2"]["flat"] and not out["ok"]
    assert "O2" in res.stdout and "FLAT" in res.stdout
    w, h = _png_size(png)
    assert 800 <= w <= 2000 and 400 <= h <= 1500


def test_eeg_check_json_to_stdout(tmp_path: Path) -> None:
    from telegrasp.lab.cli import app

    res = CliRunner().invoke(app, ["eeg-check", "--source", "virtual", "--seconds", "1.5",
                                   "--json", "-"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["source"] == "virtual" and out["ok"] and out["unit_in"] == "volts"
    assert "signal ok" in res.stderr


def test_eeg_check_without_a_stream_is_a_one_line_error(monkeypatch) -> None:
    pytest.importorskip("pylsl")
    from telegrasp.lab.cli import app

    monkeypatch.setenv("TELEGRASP_COMMANDER__EEG__LSL__RESOLVE_TIMEOUT_S", "0.3")
    res = CliRunner().invoke(app, ["eeg-check", "--source", "lsl", "--lsl-name",
                                   f"absent-{uuid.uuid4().hex[:8]}"])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: no LSL stream matching name='absent-")
    assert res.exception is None or isinstance(res.exception, SystemExit)


@pytest.mark.parametrize(("args", "msg"), [
    (["--source", "eeg-cap"], "'eeg-cap' is not one of lsl, brainflow, virtual"),
    (["--source", "virtual", "--seconds", "0"], "error: --seconds and --line-hz must be above"),
    (["--source", "virtual", "--line-hz", "200"], "error: --line-hz 200 must be below Nyquist"),
    (["--source", "lsl", "--unit", "furlongs"], "error: invalid commander configuration:; "
                                                "commander.eeg.lsl.unit = 'furlongs'"),
])
def test_eeg_check_usage_errors(args: list[str], msg: str) -> None:
    from telegrasp.lab.cli import app

    res = CliRunner().invoke(app, ["eeg-check", *args])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    if msg.startswith("error:"):
        assert len(lines) == 1 and lines[0].startswith(msg), lines
    else:  # a choice refused by the option itself: the usage line, then the error
        assert lines[-1] == f"Error: Invalid value for '--source': {msg}", lines
