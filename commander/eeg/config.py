"""Settings of the EEG acquisition (which source, and its options)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator
from telegrasp.commander.eeg.units import canonical_unit
from telegrasp.commander.signal.config import FilterConfig, QualityConfig
from telegrasp.commander.virtual.config import VirtualSubjectConfig


class LSLConfig(BaseModel):
    """How to find and watch a Lab Streaming Layer stream."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str | None = Field(None, description="Stream name to pick (None = any).")
    type: str | None = Field("EEG", description="Stream type to pick (None = any).")
    source_id: str | None = Field(
        None, description="Source id to pick (None = any); pinning it means a restarted "
        "sender with a new id is not picked up again."
    )
    resolve_timeout_s: float = Field(5.0, gt=0, description="How long to look for it, seconds.")
    no_data_timeout_s: float = Field(
        2.0, gt=0, description="Watchdog: no samples for this long means the sender is gone and "
        "the stream is resolved again, seconds."
    )
    max_buffer_s: int = Field(30, ge=1, description="Inlet buffer length, seconds.")
    dejitter_half_life_s: float = Field(
        5.0, ge=0, description="Half-time of the timestamp smoothing (chunk-push jitter), "
        "seconds; 0 = use the time-corrected timestamps as they come."
    )
    dejitter_jump_s: float = Field(
        0.05, gt=0, description="A timestamp this far from the smoothed prediction (lost "
        "samples, a clock step) restarts the smoothing, so it shows up as a gap, seconds."
    )
    unit: str | None = Field(
        None, description="Unit of the samples for channels whose stream description names "
        "none (volts, millivolts, microvolts, nanovolts; uV, \u00b5V and mV are read too); "
        "None = the stream must name every channel's unit. A stream that names a different "
        "unit is refused."
    )

    @field_validator("unit")
    @classmethod
    def _known_unit(cls, v: str | None) -> str | None:
        return None if v is None else canonical_unit(v)


class BrainFlowConfig(BaseModel):
    """A BrainFlow board."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    board_id: int = Field(-1, description="BrainFlow board id (-1 = synthetic board).")
    serial_port: str = Field("", description="Serial port of the board, if it needs one.")
    channels: tuple[str, ...] | None = Field(
        None, description="EEG channel names to keep (None = all EEG channels of the board)."
    )


class ReplayConfig(BaseModel):
    """Replay of a recorded file."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    path: Path | None = Field(None, description="npz (SSVEP-Exo layout) or .xdf file.")
    realtime: bool = Field(True, description="Pace chunks at the recording's rate (else ASAP).")
    chunk_s: float = Field(0.04, gt=0, le=1, description="Chunk length, seconds.")
    epoch_gap_s: float = Field(
        1.0, gt=0, description="Time left between replayed epochs of an npz file, seconds "
        "(epochs are not contiguous, so the boundary is made a detectable gap)."
    )
    stream: str | None = Field(None, description="XDF: name of the stream to replay (None = "
                               "the first of type EEG).")


class EEGConfig(BaseModel):
    """The commander's EEG input."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    source: Literal["virtual", "lsl", "brainflow", "npz", "xdf"] = Field(
        "virtual", description="Which acquisition adapter to use."
    )
    virtual: VirtualSubjectConfig = Field(default_factory=VirtualSubjectConfig,
                                          description="Virtual subject settings.")
    lsl: LSLConfig = Field(default_factory=LSLConfig, description="LSL inlet settings.")
    brainflow: BrainFlowConfig = Field(default_factory=BrainFlowConfig,
                                       description="BrainFlow board settings.")
    replay: ReplayConfig = Field(default_factory=ReplayConfig, description="File replay.")
    filters: FilterConfig = Field(default_factory=FilterConfig, description="Preprocessing.")
    quality: QualityConfig = Field(default_factory=QualityConfig,
                                   description="Signal-quality thresholds.")
    expected_channels: tuple[str, ...] | None = Field(
        None, description="Channel names the decoder was calibrated on (None = accept any)."
    )
    expected_rate_hz: float | None = Field(
        None, gt=0, description="Nominal rate the source must have, Hz (None = accept any)."
    )

    @field_validator("expected_channels")
    @classmethod
    def _unique(cls, v: tuple[str, ...] | None) -> tuple[str, ...] | None:
        if v is not None and len(set(v)) != len(v):
            raise ValueError(f"expected_channels has duplicates: {v}")
        return v
