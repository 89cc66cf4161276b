"""Live decoder settings and building the decoder from a per-user calibration file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from commander import calibration as cal
from commander.decoding.config import DecoderConfig, build_stopper
from commander.eeg.virtual import VirtualSource
from commander.virtual.config import PAPER, PopulationConfig
from commander.virtual.stimulus import StimulusGenerator
from commander.virtual.subject import make_subject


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
    res = cal.run_session(src, np.array(PAPER.freqs), cal.CalibrationConfig(n_trials=30),
                          on_cue=lambda k, t: vs.look_at(k, t + 0.5),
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
