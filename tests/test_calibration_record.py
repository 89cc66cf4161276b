"""Calibration sessions recorded to XDF, and free vs cued selection (virtual subject).

Every session runs in simulated time against the virtual subject (a second or
so each); the recordings are read back with pyxdf.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from telegrasp.commander import calibration as cal
from telegrasp.commander.eeg.virtual import VirtualSource
from telegrasp.commander.virtual.config import PAPER, PopulationConfig
from telegrasp.commander.virtual.stimulus import StimulusGenerator
from telegrasp.commander.virtual.subject import make_subject
from typer.testing import CliRunner

pyxdf = pytest.importorskip("pyxdf")
POP = PopulationConfig(ssvep_uv=12.0, ssvep_sd_db=0.0)  # a clear responder
RATE = PAPER.rate


def _read(path: Path) -> tuple[dict, list[tuple[float, str]]]:
    streams, _ = pyxdf.load_xdf(str(path), dejitter_timestamps=False)
    eeg = [s for s in streams if s["info"]["type"][0] == "EEG"]
    marks = [s for s in streams if s["info"]["name"][0] == "telegrasp-markers"]
    assert len(streams) == 2 and len(eeg) == 1 and len(marks) == 1
    markers = [(float(t), str(v[0])) for t, v in
               zip(marks[0]["time_stamps"], marks[0]["time_series"], strict=True)]
    return eeg[0], markers


def _session(path: Path, selection: str = "cued", n_trials: int = 6, rest: int = 1,
             progress=None) -> cal.CalibrationResult:
    cfg = cal.CalibrationConfig(n_trials=n_trials, rest_trials=rest, selection=selection,
                                windows_s=(1.0, 4.0), seed=3)
    with cal.CalibrationRecording(path, flush_s=0.5) as rec:
        res, _ = cal.run_virtual_session("paper", POP, 0, 0, cfg, progress=progress,
                                         recording=rec)
    return res


def _field(text: str, name: str) -> str:
    m = re.search(rf"\b{name}=(\S+)", text)
    assert m, (name, text)
    return m.group(1)


def test_a_cued_session_is_recorded_with_its_eeg_and_markers(tmp_path: Path) -> None:
    path = tmp_path / "cal.xdf"
    res = _session(path)
    eeg, markers = _read(path)
    ts = np.asarray(eeg["time_stamps"])
    x = np.asarray(eeg["time_series"])
    # every sample the session read, none lost, none doubled: 7 trials of 8 s + 1 s settling
    assert x.shape[1] == len(PAPER.ch_names) == int(eeg["info"]["channel_count"][0])
    assert float(eeg["info"]["nominal_srate"][0]) == RATE
    span = ts[-1] - ts[0]
    assert 7 * 8.0 + 1.0 <= span < 7 * 8.0 + 2.0
    assert len(ts) == round(span * RATE) + 1
    assert np.allclose(np.diff(ts), 1 / RATE)
    labels = [c["label"][0] for c in eeg["info"]["desc"][0]["channels"][0]["channel"]]
    assert labels == list(PAPER.ch_names)
    assert np.isfinite(x).all() and 0 < np.abs(x).max() < 1.0  # volts

    texts = [m for _, m in markers]
    assert texts[0].startswith("calibration selection=cued trials=6 rest_trials=1 blocks=6 "
                               "freqs=5,6,7,8,9,11")
    assert texts[-1] == "end trials=7"
    kinds = [t.split()[0] for t in texts[1:-1]]
    assert kinds == ["cue", "onset", "gaze_end", "feedback", "decision"] * 7
    times = [t for t, _ in markers]
    assert times == sorted(times)

    cues = [m for m in markers if m[1].startswith("cue ")]
    onsets = [m for m in markers if m[1].startswith("onset ")]
    ends = [m for m in markers if m[1].startswith("gaze_end ")]
    feedback = [m for m in markers if m[1].startswith("feedback ")]
    for c, o, e in zip(cues, onsets, ends, strict=True):
        assert o[0] - c[0] == pytest.approx(2.0) and e[0] - o[0] == pytest.approx(4.0)
    # onsets lie on the EEG clock, on a sample, and are the result's onsets
    for t, _ in onsets:
        assert ts[0] < t < ts[-1]
        assert np.min(np.abs(ts - t)) < 1e-6
    targets = [_field(m, "target") for _, m in cues]
    assert targets.count("none") == 1  # the rest trial
    block_onsets = [t for (t, _), k in zip(onsets, targets, strict=True) if k != "none"]
    assert block_onsets == pytest.approx(list(res.onsets))
    # feedback: the cued target and standard CCA's choice
    fb = [(_field(m, "target"), _field(m, "chosen")) for _, m in feedback]
    assert [k for k, _ in fb] == targets
    assert [int(k) - 1 for k, _ in fb if k != "none"] == res.y.tolist()
    assert all(1 <= int(c) <= 6 for _, c in fb)
    right = sum(k == c for k, c in fb if k != "none")
    assert right >= 5  # a clear responder at 4 s


def test_replay_decides_a_calibration_recording_again(tmp_path: Path) -> None:
    from telegrasp.commander.decoding.config import DecoderConfig
    from telegrasp.commander.replay import replay, summarise
    from telegrasp.lab.cli import app

    path = tmp_path / "cal.xdf"
    res = _session(path)
    trials = replay(path, DecoderConfig(method="cca", steps_s=(4.0,)), np.array(PAPER.freqs))
    s = summarise(trials)
    assert s["trials"] == 7 and s["with_intended_block"] == 6
    assert all(t.substep == "calibration" for t in trials)
    assert [t.intended - 1 for t in trials if t.intended is not None] == res.y.tolist()
    assert s["replayed_accuracy"] >= 5 / 6
    assert s["agreement"] >= 5 / 7  # same filters and window as the session's own CCA
    out = CliRunner().invoke(app, ["replay", str(path)])
    assert out.exit_code == 0, out.output
    assert "calibration" in out.stdout


def test_the_recording_is_on_disk_while_the_session_runs(tmp_path: Path) -> None:
    import time

    path = tmp_path / "cal.xdf"
    seen: dict[int, tuple[float, list[str]]] = {}

    def progress(done: int, total: int) -> None:
        if done == 3:
            time.sleep(0.8)  # > flush_s: the recorder has written what it had
            eeg, markers = _read(path)
            seen[done] = (float(eeg["time_stamps"][-1]), [m for _, m in markers])

    _session(path, progress=progress)
    last_t, texts = seen[3]
    # killed here, the file would hold the first three trials, EEG and markers
    assert sum(t.startswith("feedback ") for t in texts) == 3
    assert last_t >= 1.0 + 3 * 8.0 - 0.5


def test_free_selection_takes_its_labels_from_the_reports(tmp_path: Path) -> None:
    path = tmp_path / "free.xdf"
    res = _session(path, "free", n_trials=12, rest=1)
    assert res.selection == "free" and res.discarded == 0
    assert np.all(np.bincount(res.y, minlength=6) == 2)  # the virtual chooser is balanced
    assert res.accuracy["cca"]["4.0"] >= 0.8
    assert res.report().startswith("selection: free") and "chosen 2 2 2 2 2 2" in res.report()
    _, markers = _read(path)
    texts = [m for _, m in markers]
    cues = [_field(m, "target") for m in texts if m.startswith("cue ")]
    assert cues.count("free") == 12 and cues.count("none") == 1  # no block is ever cued
    onsets = [_field(m, "intended") for m in texts if m.startswith("onset ")]
    assert set(onsets) == {"None"}  # the choice is not known at the onset
    reports = [int(_field(m, "block")) - 1 for m in texts if m.startswith("report ")]
    assert reports == res.y.tolist()
    fb = [int(_field(m, "target")) - 1 for m in texts
          if m.startswith("feedback ") and "target=none" not in m]
    assert fb == reports
    # the same per-user file as a cued session, which says how it was made
    back = cal.load(cal.save(res, tmp_path / "free.npz"), PAPER.ch_names, PAPER.freqs, RATE)
    assert back.selection == "free"
    np.testing.assert_array_equal(back.y, res.y)
    cued = cal.load(cal.save(_session(tmp_path / "c.xdf"), tmp_path / "c.npz"))
    assert cued.selection == "cued" and cued.X.shape[1:] == back.X.shape[1:]


def _source() -> tuple[VirtualSource, StimulusGenerator]:
    vs = make_subject(PAPER, POP, 0, 0)
    stim = StimulusGenerator(PAPER.freqs, PAPER.refresh_hz)
    return VirtualSource(vs, stim, chunk_s=0.1), stim


def test_free_selection_refuses_bad_reports_and_unchosen_blocks() -> None:
    freqs = np.array(PAPER.freqs)
    cfg = cal.CalibrationConfig(n_trials=6, selection="free", windows_s=(1.0,))
    src, _ = _source()
    with pytest.raises(ValueError, match="needs on_report"):
        cal.run_session(src, freqs, cfg)
    with pytest.raises(cal.CalibrationError, match="trial 1: the report 6 is not a block"):
        cal.run_session(src, freqs, cfg, on_report=lambda i, t: 6)
    src, _ = _source()
    with pytest.raises(cal.CalibrationError, match=r"block\(s\) 2, 3, 4, 5, 6 never labelled"):
        cal.run_session(src, freqs, cfg, on_report=lambda i, t: 0)
    # "none" reports leave their trials out
    src, _ = _source()
    reports = iter([None, 0, 1, 2, 3, 4, 5])
    cfg7 = cal.CalibrationConfig(n_trials=7, selection="free", windows_s=(1.0,))
    res = cal.run_session(src, freqs, cfg7, on_report=lambda i, t: next(reports))
    assert res.discarded == 1 and res.y.tolist() == [0, 1, 2, 3, 4, 5]
    assert "1 trials reported as no block" in res.report()


def test_cli_records_beside_the_file_and_never_overwrites(tmp_path: Path) -> None:
    from telegrasp.lab.cli import app

    out = tmp_path / "u.npz"
    args = ["calibrate", "--out", str(out), "--trials", "6", "--selection", "free"]
    r1 = CliRunner().invoke(app, args)
    assert r1.exit_code == 0, r1.output
    assert "selection: free" in r1.stdout and out.exists()
    assert (tmp_path / "u.xdf").exists() and "recorded the session to" in r1.stdout
    r2 = CliRunner().invoke(app, args)
    assert r2.exit_code == 0, r2.output
    assert (tmp_path / "u-1.xdf").exists()  # the first recording is kept
    other = tmp_path / "other.npz"
    r3 = CliRunner().invoke(app, ["calibrate", "--out", str(other), "--trials", "6",
                                  "--xdf", str(tmp_path / "u.xdf")])
    assert r3.exit_code == 2 and "never overwritten" in r3.output
    assert not other.exists()  # refused before anything ran
    r4 = CliRunner().invoke(app, ["calibrate", "--out", str(other), "--trials", "6",
                                  "--no-xdf", "--selection", "sideways"])
    assert r4.exit_code == 2 and "'sideways' is not one of cued, free" in r4.output
    r5 = CliRunner().invoke(app, ["calibrate", "--out", str(other), "--trials", "6", "--no-xdf"])
    assert r5.exit_code == 0, r5.output
    assert other.exists() and not other.with_suffix(".xdf").exists()
    assert "selection: cued" in r5.stdout


def test_a_killed_calibration_leaves_a_readable_recording(tmp_path: Path) -> None:
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "u.npz"
    xdf = tmp_path / "u.xdf"
    proc = subprocess.Popen([sys.executable, "-m", "telegrasp.lab", "calibrate", "--out", str(out),
                             "--trials", "600"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60 and (not xdf.exists() or xdf.stat().st_size < 2e6):
            time.sleep(0.05)
        assert proc.poll() is None, "the session ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not out.exists()  # it never got to the end
    eeg, markers = _read(xdf)  # footers missing: still readable, whole chunks only
    ts = np.asarray(eeg["time_stamps"])
    assert len(ts) == round((ts[-1] - ts[0]) * RATE) + 1 and len(ts) > 10 * RATE
    texts = [m for _, m in markers]
    assert texts[0].startswith("calibration selection=cued trials=600")
    assert sum(t.startswith("cue ") for t in texts) >= 1


def test_the_terminal_report_asks_until_it_gets_a_block(monkeypatch: pytest.MonkeyPatch,
                                                        capsys: pytest.CaptureFixture) -> None:
    import io

    from telegrasp.commander.calibration_live import ask_block as _ask_block

    monkeypatch.setattr("sys.stdin", io.StringIO("left\n9\n 3 \n0\n"))
    assert _ask_block(6, 4) == 2
    err = capsys.readouterr().err
    assert "trial 5: which block did you look at? (1-6, 0 = none)" in err
    assert "'left' is not a block number 0-6" in err and "'9' is not" in err
    assert _ask_block(6, 5) is None  # 0: none, the trial is left out
    with pytest.raises(EOFError, match="no report"):
        _ask_block(6, 6)
