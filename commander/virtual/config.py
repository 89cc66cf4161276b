"""Settings of the virtual subject population and of the two presets.

The population defaults were calibrated against the SSVEP-Exo recordings
present in ``data/ssvep-exo`` (subjects 01–06 only): under that data set's
conditions (3 classes at 13/17/21 Hz, 8 channels, 256 Hz, free-running
phase, windows from 1 s after the cue) standard CCA on simulated trials scores
within a few points of what it scores on the real trials at 0.5, 1, 2 and 4 s,
with a similar spread across subjects.  Re-run the comparison with::

    telegrasp simulate-dataset --preset exo --subjects 24 --seed 0 --out sim-exo
    telegrasp bench decode --dataset sim-exo --json sim.json --decoders cca
    telegrasp bench decode --dataset ../shared/data/ssvep-exo --json real.json --decoders cca

(24 simulated subjects: with the between-subject spread of real people, the mean
of 6 subjects moves by several points from one draw to the next.)
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class PopulationConfig(BaseModel):
    """How virtual subjects differ; each subject is drawn from these with a seed."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    ssvep_uv: float = Field(
        5.0, gt=0, description="Median amplitude of the fundamental response at 15 Hz on the "
        "best channel, microvolts (amplitude scales with f^-exponent/2, like the background)."
    )
    ssvep_sd_db: float = Field(
        13.0, ge=0, description="Between-subject spread of the response amplitude, dB (1 SD)."
    )
    trial_gain_sd_db: float = Field(
        5.0, ge=0, description="Attention fluctuation: response gain spread between gaze "
        "periods, dB (1 SD), drawn at each look_at."
    )
    buildup_s: float = Field(
        0.25, ge=0, description="Time constant of the response build-up after the gaze lands "
        "on a block, seconds (attention and the steady state take time to settle)."
    )
    fluctuation_db: float = Field(
        0.0, ge=0, description="Slow within-trial fluctuation of the response gain (attention, "
        "alpha), dB (1 SD of an AR(1) process on the log gain)."
    )
    fluctuation_s: float = Field(
        0.5, gt=0, description="Time constant of that fluctuation, seconds."
    )
    freq_gain_sd_db: float = Field(
        2.0, ge=0, description="Per-subject, per-frequency gain spread, dB (1 SD)."
    )
    harmonic_decay: float = Field(
        0.55, gt=0, le=1, description="Amplitude ratio of harmonic h+1 to harmonic h (0..1]."
    )
    n_harmonics: int = Field(4, ge=1, le=8, description="Harmonics the response contains (count).")
    latency_s: float = Field(0.135, gt=0, description="Median visual latency, seconds.")
    latency_sd_s: float = Field(0.006, ge=0, description="Between-subject latency spread, s.")
    neighbour_gain: float = Field(
        0.15, ge=0, le=1, description="Response to a neighbouring block relative to the attended."
    )
    unattended_gain: float = Field(
        0.03, ge=0, le=1, description="Response to any other visible block relative to attended."
    )
    background_uv: float = Field(
        10.0, gt=0, description="RMS of the aperiodic background on one channel, microvolts."
    )
    background_sd_db: float = Field(
        1.5, ge=0, description="Between-subject spread of the background level, dB."
    )
    aperiodic_exponent: float = Field(
        1.15, gt=0, lt=3, description="Exponent of the 1/f^x power spectrum (unitless)."
    )
    spatial_correlation: float = Field(
        0.6, ge=0, lt=1, description="Share of background power common to all channels (0..1)."
    )
    alpha_hz: float = Field(9.5, gt=0, description="Alpha peak frequency, Hz.")
    alpha_db: float = Field(6.7, ge=0, description="Alpha peak above the aperiodic fit, dB.")
    line_hz: float = Field(50.0, gt=0, description="Mains frequency, Hz (50 or 60).")
    line_uv: float = Field(3.0, ge=0, description="Mains interference amplitude, microvolts.")
    artefact_rate_hz: float = Field(
        0.05, ge=0, description="Mean rate of artefacts (blinks, muscle bursts), per second."
    )
    offset_mv: float = Field(
        5.0, ge=0, description="Spread of electrode DC offsets, millivolts (raw data has them)."
    )


class PresetConfig(BaseModel):
    """Recording conditions of a simulated set-up."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(description="Preset name.")
    freqs: tuple[float, ...] = Field(description="Block flicker frequencies, Hz.")
    ch_names: tuple[str, ...] = Field(description="Channel labels (10-20 names).")
    rate: float = Field(gt=0, description="EEG sampling rate, Hz.")
    refresh_hz: float = Field(gt=0, description="Stimulus refresh rate, Hz (LEDs: their PWM rate).")
    phase_locked: bool = Field(description="True: flicker phase restarts at each gaze onset.")
    gaze_s: float = Field(gt=0, description="Gaze duration per simulated trial, seconds.")
    gaze_shift_s: float = Field(
        ge=0, description="Delay from cue to the gaze actually on the target, seconds."
    )
    gaze_shift_jitter_s: float = Field(
        0.2, ge=0, description="Half-width of the uniform spread of that delay, seconds."
    )
    window_start_s: float = Field(
        ge=0, description="Default decoding window start relative to t=0 of an epoch, seconds."
    )
    trials_per_class: int = Field(ge=1, description="Trials per class per session (count).")
    sessions: int = Field(ge=1, description="Sessions per subject (count).")
    rest_class: bool = Field(True, description="Include rest trials (looking at no block).")

    @model_validator(mode="after")
    def _check(self) -> PresetConfig:
        if any(f >= self.rate / 2 for f in self.freqs):
            raise ValueError(f"freqs {self.freqs} must be below Nyquist {self.rate / 2} Hz")
        return self


PAPER = PresetConfig(
    name="paper",
    freqs=(5.0, 6.0, 7.0, 8.0, 9.0, 11.0),
    ch_names=("Pz", "PO3", "PO4", "PO7", "PO8", "POz", "O1", "Oz", "O2"),
    rate=250.0,
    refresh_hz=64.0,
    phase_locked=True,
    gaze_s=5.0,
    gaze_shift_s=0.0,  # the cue shows the target before the gaze onset
    window_start_s=0.15,  # onset + visual latency: the response to the restarted phase
    trials_per_class=2,
    sessions=6,  # 72 gaze trials: leave-one-block-out trains on 60, one calibration session
)

EXO = PresetConfig(
    name="exo",
    freqs=(13.0, 17.0, 21.0),
    ch_names=("Oz", "O1", "O2", "PO3", "POz", "PO7", "PO8", "PO4"),
    rate=256.0,
    refresh_hz=1024.0,
    phase_locked=False,
    gaze_s=5.0,
    gaze_shift_s=0.9,  # audio cue, then the eyes and attention move to one of three LEDs
    gaze_shift_jitter_s=0.4,
    window_start_s=1.0,
    trials_per_class=8,
    sessions=2,
)

PRESETS: dict[str, PresetConfig] = {"paper": PAPER, "exo": EXO}
PresetName = Literal["paper", "exo"]


class VirtualSubjectConfig(BaseModel):
    """One virtual subject: which preset's montage and which member of the population."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    preset: PresetName = Field("paper", description="Montage, rate and frequencies: paper or exo.")
    seed: int = Field(0, ge=0, description="Population seed (integer).")
    subject: int = Field(0, ge=0, description="Index of the subject within the population.")
    population: PopulationConfig = Field(
        default_factory=PopulationConfig, description="Population parameters."
    )
    chunk_s: float = Field(0.04, gt=0, le=1, description="Chunk length delivered, seconds.")
