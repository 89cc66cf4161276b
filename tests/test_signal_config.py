"""Every setting of the signal path is documented and validated."""

from __future__ import annotations

import pytest
from pydantic import BaseModel, ValidationError
from telegrasp.commander.calibration import CalibrationConfig
from telegrasp.commander.decoding.config import DecoderConfig
from telegrasp.commander.eeg.config import BrainFlowConfig, EEGConfig, LSLConfig, ReplayConfig
from telegrasp.commander.signal.config import FilterConfig, QualityConfig
from telegrasp.commander.virtual.config import PopulationConfig, PresetConfig, VirtualSubjectConfig

MODELS: list[type[BaseModel]] = [EEGConfig, LSLConfig, BrainFlowConfig, ReplayConfig,
                                 FilterConfig, QualityConfig, DecoderConfig, CalibrationConfig,
                                 PopulationConfig, PresetConfig, VirtualSubjectConfig]


@pytest.mark.parametrize("model", MODELS, ids=lambda m: m.__name__)
def test_every_field_is_described_and_models_are_strict(model: type[BaseModel]) -> None:
    for name, field in model.model_fields.items():
        assert field.description and len(field.description) > 8, f"{model.__name__}.{name}"
    assert model.model_config.get("extra") == "forbid"
    assert model.model_config.get("frozen") is True


def test_errors_name_the_field() -> None:
    with pytest.raises(ValidationError, match="source"):
        EEGConfig(source="usb")
    with pytest.raises(ValidationError, match="notch_hz"):
        FilterConfig(notch_hz=-50)
    with pytest.raises(ValidationError, match="extra"):
        EEGConfig(nope=1)
