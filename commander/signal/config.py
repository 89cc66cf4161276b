"""Settings of the preprocessing chain and of the signal-quality checks."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator


class FilterConfig(BaseModel):
    """Causal preprocessing as in Kim et al. 2023 §2.1."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    target_rate_hz: float = Field(250.0, gt=0, description="Rate after resampling, Hz.")
    resample_taps: int = Field(
        24, ge=4, le=128, description="FIR taps per polyphase branch of the resampler (count)."
    )
    highpass_hz: float = Field(0.5, ge=0, description="High-pass cut-off, Hz (0 = none).")
    highpass_order: int = Field(2, ge=1, le=8, description="Butterworth order of the high-pass.")
    lowpass_hz: float | None = Field(
        80.0, gt=0, description="Low-pass cut-off, Hz (None = none); must be below Nyquist."
    )
    lowpass_order: int = Field(4, ge=1, le=8, description="Butterworth order of the low-pass.")
    notch_hz: float | None = Field(
        50.0, gt=0, description="Mains frequency to notch out, Hz: 50 or 60 (None = no notch)."
    )
    notch_harmonics: int = Field(
        1, ge=1, le=4, description="How many mains harmonics to notch (count, 1 = fundamental)."
    )
    notch_quality: float = Field(30.0, gt=0, description="Notch quality factor Q (f0/bandwidth).")

    @model_validator(mode="after")
    def _check(self) -> FilterConfig:
        nyq = self.target_rate_hz / 2
        if self.lowpass_hz is not None and self.lowpass_hz >= nyq:
            raise ValueError(f"lowpass_hz={self.lowpass_hz} must be below Nyquist {nyq} Hz")
        if self.lowpass_hz is not None and self.highpass_hz >= self.lowpass_hz:
            raise ValueError(
                f"highpass_hz={self.highpass_hz} must be below lowpass_hz={self.lowpass_hz}"
            )
        return self


class QualityConfig(BaseModel):
    """Thresholds that mark a window of raw EEG as bad (no decision from it)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    flat_ptp_v: float = Field(
        1e-7, ge=0, description="A channel whose peak-to-peak is below this is flat, volts."
    )
    flat_run_s: float = Field(
        0.1, gt=0, description="A channel that stays within flat_ptp_v for this long anywhere "
        "in a window (a dropout, a lead off and back) makes the window bad; where such a stretch "
        "ends, the filters restart, seconds."
    )
    saturation_v: float = Field(
        0.4, gt=0, description="A sample at or beyond this magnitude is saturated, volts."
    )
    clip_fraction: float = Field(
        0.05,
        gt=0,
        le=1,
        description="Fraction of samples stuck at the channel's extreme value that marks it "
        "clipped (0..1).",
    )
    rate_tolerance: float = Field(
        0.05, gt=0, lt=1, description="Allowed relative deviation of the measured rate (0..1)."
    )
    rate_span_s: float = Field(
        2.0, gt=0, description="A window's rate is measured over at least this much of the "
        "gap-free stream up to its end where there is that much (else over the window), "
        "seconds (chunk timestamps jitter; a short span would raise false alarms)."
    )
    settle_s: float = Field(
        2.0, ge=0, description="After the filters restart (a gap, a bad sample, the end of a "
        "flat stretch), windows that overlap this much of the stream are refused while the "
        "0.5 Hz high-pass settles, seconds."
    )
