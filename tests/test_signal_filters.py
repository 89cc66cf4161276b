"""Causal streaming preprocessing: chunk-invariance, band behaviour, quality checks."""

from __future__ import annotations

import numpy as np
import pytest
from telegrasp.commander.signal.config import FilterConfig, QualityConfig
from telegrasp.commander.signal.filters import PolyphaseResampler, Preprocessor
from telegrasp.commander.signal.quality import check_stream, check_window


def _run(pre: Preprocessor, x: np.ndarray, rate: float, cuts: list[int]):
    ts = np.arange(x.shape[1]) / rate
    outs, times = [], []
    for a, b in zip([0, *cuts], [*cuts, x.shape[1]], strict=True):
        o = pre.process(x[:, a:b], ts[a:b])
        outs.append(o.data)
        times.append(o.timestamps)
    return np.concatenate(outs, 1), np.concatenate(times)


@pytest.mark.parametrize("rate", [250.0, 256.0, 500.0])
def test_chunked_equals_one_piece(rate: float) -> None:
    rng = np.random.default_rng(1)
    x = rng.standard_normal((3, int(4 * rate))) * 1e-5 + 0.02  # 20 mV offset, like raw EEG
    whole, tw = _run(Preprocessor(FilterConfig(), rate), x, rate, [])
    cuts = sorted(rng.choice(np.arange(1, x.shape[1]), 25, replace=False).tolist())
    parts, tp = _run(Preprocessor(FilterConfig(), rate), x, rate, cuts)
    assert whole.shape == parts.shape
    assert whole.shape[1] == pytest.approx(4 * 250, abs=2)
    np.testing.assert_allclose(parts, whole, rtol=0, atol=1e-9)
    np.testing.assert_allclose(tp, tw, atol=1e-12)


def test_passband_and_stopbands() -> None:
    rate = 500.0
    t = np.arange(int(6 * rate)) / rate
    pre = Preprocessor(FilterConfig(), rate)

    def gain(f: float) -> float:
        x = np.sin(2 * np.pi * f * t)[None]
        y, _ = _run(Preprocessor(FilterConfig(), rate), x, rate, [])
        return float(np.std(y[0, -500:]) / np.std(x[0, -1000:]))

    assert pre.rate_out == 250.0
    assert gain(10.0) == pytest.approx(1.0, abs=0.05)
    assert gain(50.0) < 0.05  # notch
    assert gain(0.05) < 0.05  # high-pass
    assert gain(110.0) < 0.1  # low-pass / anti-alias
    g60 = FilterConfig(notch_hz=60.0)
    x = np.sin(2 * np.pi * 60 * t)[None]
    y, _ = _run(Preprocessor(g60, rate), x, rate, [])
    assert np.std(y[0, -500:]) < 0.05


def test_resampler_rate_and_timestamps() -> None:
    r = PolyphaseResampler(256.0, 250.0)
    ts = 100.0 + np.arange(2560) / 256.0
    y, t = r.process(np.ones((2, 2560)), ts)
    assert y.shape[1] == pytest.approx(2500, abs=2)
    assert np.allclose(np.diff(t), 1 / 250.0)
    np.testing.assert_allclose(y, 1.0, atol=1e-6)  # DC passes, no start-up transient


def test_filter_config_rejects_bad_cutoffs() -> None:
    with pytest.raises(ValueError, match="Nyquist"):
        FilterConfig(lowpass_hz=130.0)
    with pytest.raises(ValueError, match="highpass_hz"):
        FilterConfig(highpass_hz=90.0, lowpass_hz=80.0)


def _window(rng: np.random.Generator) -> np.ndarray:
    return rng.standard_normal((4, 250)) * 1e-5


NAMES = ("Oz", "O1", "O2", "POz")


@pytest.mark.parametrize("damage, words", [
    (lambda x: x.__setitem__((1, 10), np.nan), "NaN"),
    (lambda x: x.__setitem__(2, 0.001), "flat"),
    (lambda x: x.__setitem__((0, slice(0, 50)), 0.5), "saturated"),
    (lambda x: np.clip(x, -2e-6, 2e-6, out=x), "clipped"),
])
def test_quality_flags_bad_channels(damage, words) -> None:
    x = _window(np.random.default_rng(0))
    assert check_window(x, np.arange(250) / 250, NAMES, 250.0, QualityConfig()).ok
    damage(x)
    rep = check_window(x, np.arange(250) / 250, NAMES, 250.0, QualityConfig())
    assert not rep.ok
    assert words in str(rep)
    assert rep.bad_channels


def test_quality_flags_wrong_rate_and_montage() -> None:
    x = _window(np.random.default_rng(0))
    rep = check_window(x, np.arange(250) / 200, NAMES, 250.0, QualityConfig(rate_span_s=1.0))
    assert not rep.ok and "rate" in str(rep)
    assert "channel count" in str(check_stream(NAMES[:3], 250.0, NAMES, None))
    assert "wrong rate" in str(check_stream(NAMES, 500.0, NAMES, 250.0))
    assert check_stream(NAMES, 250.0, NAMES, 250.0).ok
