"""Live decoder settings and building the decoder from a per-user calibration file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError
from telegrasp.commander import calibration as cal
from telegrasp.commander.decoding.config import DecoderConfig, build_stopper
from telegrasp.commander.eeg.virtual import VirtualSource
from telegrasp.commander.virtual.config import PAPER, PopulationConfig
from telegrasp.commander.virtual.stimulus import StimulusGenerator
from telegrasp.commander.virtual.subject import make_subject


def test_config_validation_names_the_problem() -> None:
    with pytest.raises(ValidationError, match="unknown decoder 'nope'"):
        DecoderConfig(method="nope")
    with pytest.raises(ValidationError, match="increasing"):
        DecoderConfig(steps_s=(2.0, 1.0))
    for name, field in DecoderConfig.model_fields.items():
        assert field.description, name


@pytest.fixture(scope="module")
def calibration_file(tmp_path_factory) -> Path:
    vs = make_subject(PAPER, PopulationConfig(ssvep_uv=12.0, ssvep_sd_db=0.0), 0, 0)
    stim = StimulusGenerator(PAPER.freqs, PAPER.refresh_hz)
    src = VirtualSource(vs, stim, chunk_s=0.1)
    res = cal.run_session(src, np.array(PAPER.freqs),
                          cal.CalibrationConfig(n_trials=30, rest_trials=12),
                          on_cue=lambda k, t: vs.look_at(k if k >= 0 else None, t + 0.5),
                          on_onset=lambda k, t: stim.onset(t, k),
                          on_gaze_end=lambda k, t: vs.look_at(None, t))
    return cal.save(res, tmp_path_factory.mktemp("cal") / "user.npz")


@pytest.mark.parametrize("method", ["cca", "cca_weighted", "tdca"])
def test_build_from_calibration(calibration_file: Path, method: str) -> None:
    cfg = DecoderConfig(method=method, calibration=calibration_file, steps_s=(1.0, 2.0, 4.0))
    stopper = build_stopper(cfg, np.array(PAPER.freqs), 250.0, PAPER.ch_names)
    c = cal.load(calibration_file)
    choice, when = stopper.simulate(c.X.astype(np.float64))
    assert np.mean(choice == c.y) > 0.7
    assert np.all(when <= 4.0)


def test_build_refuses_other_montage_and_missing_file(calibration_file: Path) -> None:
    cfg = DecoderConfig(method="tdca", calibration=calibration_file)
    with pytest.raises(cal.CalibrationMismatch, match="channels"):
        build_stopper(cfg, np.array(PAPER.freqs), 250.0, PAPER.ch_names[:-1])
    with pytest.raises(ValueError, match="needs a calibration file"):
        build_stopper(DecoderConfig(method="dsf"), np.array(PAPER.freqs), 250.0, PAPER.ch_names)


def test_a_final_accuracy_learns_the_longest_windows_margin(calibration_file: Path) -> None:
    base = dict(method="cca", calibration=calibration_file, steps_s=(1.0, 2.0), dynamic=True)
    plain = build_stopper(DecoderConfig(**base), np.array(PAPER.freqs), 250.0, PAPER.ch_names)
    assert plain.rule.final_margin is None
    sure = build_stopper(DecoderConfig(**base, final_accuracy=0.8), np.array(PAPER.freqs),
                         250.0, PAPER.ch_names)
    assert sure.rule.final_margin is not None and sure.rule.final_margin >= 0


def test_no_control_from_rest_trials(calibration_file: Path) -> None:
    from telegrasp.commander.decoding.base import Outcome

    c = cal.load(calibration_file)
    assert c.X_rest.shape == (12, 9, 1000) and len(c.y) == 30
    cfg = DecoderConfig(method="cca", calibration=calibration_file, steps_s=(4.0,),
                        rest_pass=0.1)
    stopper = build_stopper(cfg, np.array(PAPER.freqs), 250.0, PAPER.ch_names)
    assert stopper.rule.no_control is not None
    rest = [stopper.decide(x.astype(float)).outcome for x in c.X_rest]
    targets = [stopper.decide(x.astype(float)).outcome for x in c.X]
    assert rest.count(Outcome.NO_CONTROL) >= 9
    assert targets.count(Outcome.BLOCK) >= 24
    with pytest.raises(ValueError, match="rest trials"):
        build_stopper(DecoderConfig(method="cca", rest_pass=0.1), np.array(PAPER.freqs), 250.0,
                      PAPER.ch_names)


def _session_file(path: Path, ssvep_uv: float) -> Path:
    vs = make_subject(PAPER, PopulationConfig(ssvep_uv=ssvep_uv, ssvep_sd_db=0.0), 0, 0)
    stim = StimulusGenerator(PAPER.freqs, PAPER.refresh_hz)
    src = VirtualSource(vs, stim, chunk_s=0.1)
    res = cal.run_session(src, np.array(PAPER.freqs), cal.CalibrationConfig(n_trials=30),
                          on_cue=lambda k, t: vs.look_at(k if k >= 0 else None, t + 0.5),
                          on_onset=lambda k, t: stim.onset(t, k),
                          on_gaze_end=lambda k, t: vs.look_at(None, t))
    return cal.save(res, path)


def test_a_calibration_near_chance_is_refused_for_a_live_session(
        calibration_file: Path, tmp_path: Path) -> None:
    """A person (or a virtual subject) whose calibration decides near chance would drive
    the robot at random: in the demo, subject 0 of population seed 8 (held-out TDCA 27 %
    at 2 s) sent 80 trials' worth of commands, 64 of them wrong.  The live commander now
    refuses such a calibration before anything is sent."""
    from telegrasp.commander.decoding.config import check_calibration

    freqs = np.array(PAPER.freqs)
    good = DecoderConfig(method="tdca", calibration=calibration_file, steps_s=(0.5, 1.0, 2.0))
    stopper = build_stopper(good, freqs, 250.0, PAPER.ch_names)
    assert stopper.rule.held_out_accuracy is not None
    assert stopper.rule.held_out_accuracy > 0.9
    check_calibration(stopper, good)
    weak = _session_file(tmp_path / "weak.npz", ssvep_uv=0.05)  # no SSVEP to speak of
    for dynamic in (True, False):
        cfg = good.model_copy(update={"calibration": weak, "dynamic": dynamic})
        stopper = build_stopper(cfg, freqs, 250.0, PAPER.ch_names)
        assert stopper.rule.held_out_accuracy < 0.6
        with pytest.raises(ValueError, match=r"held-out trials right at 2 s \(chance 17%\)"):
            check_calibration(stopper, cfg)
    check_calibration(stopper, cfg.model_copy(update={"min_calibration_accuracy": None}))
    # no calibration file (standard CCA), nothing to check
    check_calibration(build_stopper(DecoderConfig(), freqs, 250.0, PAPER.ch_names),
                      DecoderConfig())
