"""The calibration session on the virtual subject (simulated time), the per-user file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from telegrasp.commander import calibration as cal
from telegrasp.commander.eeg.base import SourceError
from telegrasp.commander.eeg.virtual import VirtualSource
from telegrasp.commander.virtual.config import PAPER, PopulationConfig
from telegrasp.commander.virtual.stimulus import StimulusGenerator
from telegrasp.commander.virtual.subject import make_subject
from typer.testing import CliRunner


def test_schedule_is_balanced_and_shuffled() -> None:
    s = cal.schedule(60, 6, seed=1)
    assert np.all(np.bincount(s) == 10)
    assert not np.array_equal(s, np.sort(s))
    with pytest.raises(ValueError, match="multiple of the 6 blocks"):
        cal.schedule(61, 6, 0)
    r = cal.schedule(12, 6, seed=2, rest_trials=4)
    assert np.sum(r == -1) == 4 and np.all(np.bincount(r[r >= 0]) == 2)


def _run(n_trials: int = 12, pop: PopulationConfig | None = None):
    vs = make_subject(PAPER, pop or PopulationConfig(ssvep_uv=12.0, ssvep_sd_db=0.0), 0, 0)
    stim = StimulusGenerator(PAPER.freqs, PAPER.refresh_hz)
    src = VirtualSource(vs, stim, chunk_s=0.1)
    events = []

    def cue(k, t):
        events.append(("cue", k, t))
        vs.look_at(k, t + 0.5)

    def onset(k, t):
        events.append(("onset", k, t))
        stim.onset(t, k)

    def end(k, t):
        vs.look_at(None, t)

    cfg = cal.CalibrationConfig(n_trials=n_trials, windows_s=(1.0, 4.0))
    res = cal.run_session(src, np.array(PAPER.freqs), cfg, on_cue=cue, on_onset=onset,
                          on_gaze_end=end)
    return res, events, stim


def test_session_follows_the_protocol_and_learns_weights() -> None:
    res, events, stim = _run()
    cues = [e for e in events if e[0] == "cue"]
    onsets = [e for e in events if e[0] == "onset"]
    assert len(cues) == len(onsets) == 12
    for c, o in zip(cues, onsets, strict=True):
        assert o[2] - c[2] == pytest.approx(2.0)  # 2 s cue before the gaze
    starts = np.array([o[2] for o in onsets])
    assert np.allclose(np.diff(starts), 8.0, atol=0.15)  # 1 + 2 + 4 + 1 s per trial
    assert [m.time for m in stim.markers] == pytest.approx(list(res.onsets))
    assert res.X.shape == (12, 9, 1000) and res.rate == 250.0
    assert res.counts_before.sum() == 12 and res.counts_after.sum() == 12
    assert np.linalg.norm(res.weights) == pytest.approx(np.sqrt(6))
    assert res.accuracy["cca"]["4.0"] > 0.8
    assert "after weighting" in res.report()


def test_file_round_trip_and_refusal(tmp_path: Path) -> None:
    res, _, _ = _run()
    path = cal.save(res, tmp_path / "user.npz")
    back = cal.load(path, PAPER.ch_names, PAPER.freqs, 250.0)
    np.testing.assert_allclose(back.weights, res.weights)
    np.testing.assert_array_equal(back.y, res.y)
    assert back.accuracy == res.accuracy
    with pytest.raises(cal.CalibrationMismatch, match="channels"):
        cal.load(path, PAPER.ch_names[:8], PAPER.freqs)
    with pytest.raises(cal.CalibrationMismatch, match="frequencies"):
        cal.load(path, PAPER.ch_names, (13.0, 17.0, 21.0))
    png = cal.plot(res, tmp_path / "user.png")
    assert png.stat().st_size > 10_000


def test_stalled_source_aborts_with_a_reason() -> None:
    class Dead(VirtualSource):
        def read(self, timeout: float = 1.0):
            return None

    vs = make_subject(PAPER, PopulationConfig(), 0, 0)
    with pytest.raises(SourceError, match="delivered nothing"):
        cal.run_session(Dead(vs), np.array(PAPER.freqs), cal.CalibrationConfig(n_trials=6),
                        max_stall_s=0.5)


def test_cli_calibrate(tmp_path: Path) -> None:
    from telegrasp.lab.cli import app

    out = tmp_path / "u.npz"
    res = CliRunner().invoke(app, ["calibrate", "--out", str(out), "--trials", "6",
                                   "--rest-trials", "2"])
    assert res.exit_code == 0, res.output
    assert out.exists() and out.with_suffix(".png").exists()
    assert "after weighting" in res.stdout and "rest trials (no block): 2" in res.stdout
    assert cal.load(out).X_rest.shape[0] == 2


def test_dsf_accuracy_scores_only_the_folds_it_could_train() -> None:
    # Block 6 is looked at only in trials 0 and 25, both in fold 0 (folds are trial % 5), so
    # fold 0 cannot be trained. Its trials were left as np.empty garbage and scored.
    rate, freqs = 250.0, np.array([8.0, 9.0, 10.0, 11.0, 12.0, 13.0])
    y = np.array([(i // 5) % 5 for i in range(30)])
    y[[0, 25]] = 5
    rng = np.random.default_rng(0)
    t = np.arange(250) / rate
    X = np.stack([np.sin(2 * np.pi * freqs[k] * t + np.arange(3)[:, None])
                  + 0.3 * rng.standard_normal((3, t.size)) for k in y]).astype(np.float32)
    # fold 0's trials carry no response, so whatever is left in an unscored slot (often the
    # last int64 array freed: plain CCA's predictions) cannot pass for a right answer
    X[::5] = rng.standard_normal((6, 3, t.size))
    out = cal.analyse(X, y, freqs, rate, (1.0,))
    assert out["accuracy"]["dsf"]["1.0"] == 1.0  # the 24 trials of folds 1-4, all right
