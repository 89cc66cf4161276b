"""Causal streaming preprocessing: resampling, band limits and line-noise notch.

Every stage keeps its state between calls, so feeding a recording chunk by
chunk gives the same samples as feeding it in one piece (up to float64
rounding).  Nothing looks ahead: the output at time t depends only on input up
to t, as it must in a live system.  The price is the filters' group delay
(a few tens of ms), which is constant and therefore harmless to the decoders.

Arrays are ``(n_channels, n_samples)``; timestamps ``(n_samples,)`` in seconds
on the source clock.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np
from scipy import signal
from telegrasp.commander.signal.config import FilterConfig


class PolyphaseResampler:
    """Streaming rational-ratio resampler (causal polyphase FIR).

    Output sample ``n`` is ``sum_j H[p_n, j] x[q_n - j]`` with ``q_n = floor(n M / L)``
    and ``p_n = n M mod L`` (up by L, anti-alias FIR, down by M), so each output
    needs only inputs already seen.  The history is primed with the first
    sample, so a DC offset does not ring at start-up.

    Parameters
    ----------
    rate_in, rate_out
        Sampling rates in Hz.
    taps_per_phase
        FIR length per polyphase branch (longer = sharper anti-alias edge, more delay).
    """

    def __init__(self, rate_in: float, rate_out: float, taps_per_phase: int = 24) -> None:
        ratio = Fraction(rate_out / rate_in).limit_denominator(1000)
        if abs(float(ratio) * rate_in - rate_out) > 1e-6 * rate_out:
            raise ValueError(
                f"cannot resample {rate_in} Hz to {rate_out} Hz with a rational ratio "
                "whose terms are at most 1000"
            )
        self.rate_in = float(rate_in)
        self.rate_out = float(rate_out)
        self.up, self.down = ratio.numerator, ratio.denominator
        self.identity = self.up == self.down
        k = int(taps_per_phase)
        if not self.identity:
            n_taps = self.up * k
            cutoff = 0.45 * min(rate_in, rate_out)  # Hz, below both Nyquists
            h = signal.firwin(n_taps, cutoff, window=("kaiser", 6.0), fs=rate_in * self.up)
            h *= self.up / h.sum()
            # H[p, j] = h[p + j L]
            self._h = h.reshape(k, self.up).T.copy()
            # unit DC gain in every branch, so an electrode offset carries no ripple
            self._h /= self._h.sum(axis=1, keepdims=True)
        self._k = k
        self._hist: np.ndarray | None = None  # (C, K - 1) last inputs
        self._n_in = 0  # inputs consumed so far
        self._n_out = 0  # next output index

    @property
    def delay_s(self) -> float:
        """Group delay of the anti-alias FIR in seconds (0 when passing through)."""
        return 0.0 if self.identity else (self._k * self.up - 1) / 2 / (self.rate_in * self.up)

    def reset(self) -> None:
        """Forget the history (after a gap)."""
        self._hist = None
        self._n_in = 0
        self._n_out = 0

    def process(self, x: np.ndarray, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Resample one chunk.

        Parameters
        ----------
        x : (n_channels, n_samples) float
        ts : (n_samples,) float timestamps of ``x``

        Returns
        -------
        y : (n_channels, n_out) float64
        ts_out : (n_out,) timestamps of the output samples
        """
        if self.identity:
            return np.asarray(x, dtype=np.float64), np.asarray(ts, dtype=np.float64)
        x = np.asarray(x, dtype=np.float64)
        n_ch, n_new = x.shape
        if n_new == 0:
            return np.zeros((n_ch, 0)), np.zeros(0)
        if self._hist is None:
            self._hist = np.repeat(x[:, :1], self._k - 1, axis=1)
        buf = np.concatenate([self._hist, x], axis=1)  # buf[:, K-1] is input n_in
        total = self._n_in + n_new
        # outputs n with floor(n M / L) <= total - 1
        n_last = (total * self.up - 1) // self.down
        n = np.arange(self._n_out, n_last + 1, dtype=np.int64)
        q = (n * self.down) // self.up
        p = (n * self.down) % self.up
        idx = (q - self._n_in + self._k - 1)[:, None] - np.arange(self._k)[None, :]
        y = np.einsum("cnk,nk->cn", buf[:, idx], self._h[p])
        local = q - self._n_in
        frac = (n * self.down / self.up) - q
        ts_out = np.asarray(ts, dtype=np.float64)[local] + frac / self.rate_in
        self._hist = buf[:, -(self._k - 1) :] if self._k > 1 else buf[:, :0]
        self._n_in = total
        self._n_out = int(n_last + 1)
        return y, ts_out


class SosStage:
    """A cascade of second-order sections with state kept across chunks.

    The state is initialised to the steady state of the first sample, so a
    large electrode offset (volts of DC are common on unfiltered amplifiers)
    does not produce a start-up transient through the high-pass.
    """

    def __init__(self, sos: np.ndarray) -> None:
        self.sos = np.asarray(sos, dtype=np.float64)
        self._zi: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the state (after a gap)."""
        self._zi = None

    def process(self, x: np.ndarray) -> np.ndarray:
        """Filter one chunk ``(n_channels, n_samples)``; returns float64 of the same shape."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape[1] == 0:
            return x
        if self._zi is None:
            zi0 = signal.sosfilt_zi(self.sos)  # (n_sections, 2)
            self._zi = zi0[:, None, :] * x[None, :, 0, None]
        y, self._zi = signal.sosfilt(self.sos, x, axis=1, zi=self._zi)
        return y


def design_band(config: FilterConfig, rate: float) -> np.ndarray:
    """Second-order sections of the high-pass, low-pass and notch chain at ``rate`` Hz."""
    parts = []
    nyq = rate / 2
    if config.highpass_hz > 0:
        parts.append(signal.butter(config.highpass_order, config.highpass_hz, "highpass",
                                   fs=rate, output="sos"))
    if config.lowpass_hz is not None:
        if config.lowpass_hz >= nyq:
            raise ValueError(
                f"low-pass {config.lowpass_hz} Hz is not below the Nyquist rate {nyq} Hz"
            )
        parts.append(signal.butter(config.lowpass_order, config.lowpass_hz, "lowpass",
                                   fs=rate, output="sos"))
    if config.notch_hz is not None:
        f0 = config.notch_hz
        h = 1
        while h * f0 < nyq - 1.0 and h <= config.notch_harmonics:
            b, a = signal.iirnotch(h * f0, config.notch_quality, fs=rate)
            parts.append(signal.tf2sos(b, a))
            h += 1
    if not parts:
        return np.array([[1.0, 0, 0, 1.0, 0, 0]])
    return np.concatenate(parts, axis=0)


@dataclass(frozen=True)
class Filtered:
    """Output of :meth:`Preprocessor.process`.

    Attributes
    ----------
    data : (n_channels, n_samples) float32 at the target rate
    timestamps : (n_samples,) float64 seconds
    """

    data: np.ndarray
    timestamps: np.ndarray


class Preprocessor:
    """The paper's chain, causal and streaming: resample, 0.5–80 Hz band, notch.

    Parameters
    ----------
    config
        Cut-offs, orders, notch frequency and target rate.
    rate_in
        Nominal rate of the source in Hz.
    """

    def __init__(self, config: FilterConfig, rate_in: float) -> None:
        self.config = config
        self.rate_in = float(rate_in)
        self.rate_out = float(config.target_rate_hz)
        self._resampler = PolyphaseResampler(rate_in, self.rate_out, config.resample_taps)
        self._band = SosStage(design_band(config, self.rate_out))

    @property
    def delay_s(self) -> float:
        """Approximate group delay of the resampler in seconds (IIR delay not included)."""
        return self._resampler.delay_s

    def reset(self) -> None:
        """Restart all stages, e.g. after a gap in the samples."""
        self._resampler.reset()
        self._band.reset()

    def process(self, x: np.ndarray, ts: np.ndarray) -> Filtered:
        """Filter one chunk.

        Parameters
        ----------
        x : (n_channels, n_samples) raw samples at ``rate_in``
        ts : (n_samples,) timestamps

        Returns
        -------
        Filtered
            Samples at ``target_rate_hz`` (float32) and their timestamps.
        """
        y, t = self._resampler.process(x, ts)
        y = self._band.process(y)
        return Filtered(y.astype(np.float32), t)


def filter_epochs(x: np.ndarray, config: FilterConfig, rate_in: float) -> tuple[np.ndarray, float]:
    """Run the streaming chain over each epoch of ``x`` (offline use, same result as live).

    Parameters
    ----------
    x : (n_trials, n_channels, n_samples)
    config, rate_in
        As for :class:`Preprocessor`.

    Returns
    -------
    y : (n_trials, n_channels, n_out) float32
    rate_out : float
    """
    n_tr, n_ch, n_s = x.shape
    # All epochs at once: stack trials as channels (filters act per channel).
    pre = Preprocessor(config, rate_in)
    flat = np.asarray(x, dtype=np.float64).reshape(n_tr * n_ch, n_s)
    out = pre.process(flat, np.arange(n_s) / rate_in)
    return out.data.reshape(n_tr, n_ch, -1), pre.rate_out
