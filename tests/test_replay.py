"""``telegrasp replay``: the recorded trials decided again from the recorded EEG."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from telegrasp.commander.decoding.config import DecoderConfig
from telegrasp.commander.replay import ReplayError, replay, summarise
from telegrasp.shared.recorder import SessionRecorder, StreamInfo

pytest.importorskip("pyxdf", reason="pyxdf reads the recordings")
ROOT = Path(__file__).resolve().parents[1]
FREQS = np.array([5.0, 6.0, 7.0, 8.0, 9.0, 11.0])
CH = ("PO3", "POz", "PO4", "PO7", "PO8", "O1", "Oz", "O2", "Iz")
RATE = 250.0


def _session(path: Path, targets: list[int], snr: float = 1.0, seed: int = 0) -> None:
    """A recording with known ground truth: a sinusoid at the target block's frequency
    (and its second harmonic) after each onset, over white noise; decisions recorded as truth."""
    rng = np.random.default_rng(seed)
    trial_s, t0 = 5.0, 100.0
    n = int((len(targets) * trial_s + 2.0) * RATE)
    t = t0 + np.arange(n) / RATE
    eeg = rng.standard_normal((n, len(CH))) * 10e-6
    with SessionRecorder(path) as rec:
        e = rec.add_stream(StreamInfo("EEG", "EEG", len(CH), RATE, "float32", CH, "volts"))
        m = rec.add_stream(StreamInfo("telegrasp-markers", "Markers", 1, 0.0, "string"))
        for i, block in enumerate(targets, 1):
            onset = t0 + 1.0 + (i - 1) * trial_s
            seg = (t >= onset) & (t < onset + 4.5)
            f = FREQS[block - 1]
            tt = t[seg] - onset
            sig = snr * 10e-6 * (np.sin(2 * np.pi * f * tt) + 0.5 * np.sin(4 * np.pi * f * tt))
            eeg[seg] += sig[:, None] * np.linspace(0.5, 1.0, len(CH))
            rec.marker(m, f"onset trial={i} substep=translate intended={block}", onset)
            rec.marker(
                m,
                f"decision trial={i} outcome=block block={block} intended={block} gaze_s=4.000",
                onset + 4.0,
            )
        rec.push(e, eeg.astype(np.float32), t)


def test_replay_recovers_known_targets(tmp_path):
    path = tmp_path / "s.xdf"
    targets = [1, 2, 3, 4, 5, 6, 3, 1]
    _session(path, targets)
    trials = replay(path, DecoderConfig(method="cca", steps_s=(4.0,)), FREQS)
    assert [t.trial for t in trials] == list(range(1, 9))
    assert [t.intended for t in trials] == targets
    result = summarise(trials)
    assert result["replayed_accuracy"] >= 0.875  # one miss allowed at this SNR
    assert result["recorded_accuracy"] == 1.0
    assert all(t.replayed_window_s == pytest.approx(4.0, abs=0.05) for t in trials)


def test_replay_without_signal_is_at_chance(tmp_path):
    """The same file with the stimulus response removed: the decoder cannot know the targets."""
    path = tmp_path / "noise.xdf"
    targets = [1, 2, 3, 4, 5, 6] * 2
    _session(path, targets, snr=0.0)
    result = summarise(replay(path, DecoderConfig(method="cca", steps_s=(4.0,)), FREQS))
    assert result["replayed_accuracy"] <= 0.5


def test_bad_files_are_refused(tmp_path):
    junk = tmp_path / "junk.xdf"
    junk.write_bytes(b"not an xdf file at all")
    with pytest.raises(ReplayError):
        replay(junk, DecoderConfig(), FREQS)
    only_eeg = tmp_path / "only.xdf"
    with SessionRecorder(only_eeg) as rec:
        e = rec.add_stream(StreamInfo("EEG", "EEG", 1, RATE, "float32"))
        rec.push(e, np.zeros((10, 1)), np.arange(10) / RATE)
    with pytest.raises(ReplayError, match="telegrasp-markers"):
        replay(only_eeg, DecoderConfig(), FREQS)


def test_cli_prints_json_last(tmp_path):
    path = tmp_path / "s.xdf"
    _session(path, [2, 5, 6])
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "telegrasp.lab.cli",
            "replay",
            str(path),
            "--json",
            str(tmp_path / "r.json"),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["trials"] == 3 and result == json.loads((tmp_path / "r.json").read_text())
    bad = subprocess.run(
        [sys.executable, "-m", "telegrasp.lab", "replay", str(tmp_path / "missing.xdf")],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert bad.returncode == 2 and "error:" in bad.stderr
