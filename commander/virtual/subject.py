"""The virtual subject (DESIGN §8): presented frames in, EEG out, on one clock.

Model, per sample time ``t``:

- **Stimulus response.** The luminance ``L_b`` each block showed at
  ``t - latency`` (the last frame flipped before then: a screen holds its
  image between flips) drives harmonic responses through Chebyshev
  polynomials, ``T_h(2 L_b - 1)``: for a sinusoidal luminance
  ``½(1 + sin θ)`` this is exactly ``cos(h θ - h π/2)``, so the response
  carries the stimulus phase as it was presented (phase restarts, dropped
  frames and all) and harmonic ``h`` has amplitude ``decay^(h-1)``.  The
  attended block has gain 1, its neighbours ``neighbour_gain``, other blocks
  ``unattended_gain``; each block's gain also has the subject's own
  per-frequency factor.  Each harmonic has its own spatial pattern over the
  channels (occipital strongest).  A causal low-pass stands for the visual
  system's temporal smoothing of the frame steps.
- **Background.** 1/f^x noise (fractional-integration FIR), partly common to
  all channels, an alpha resonance, mains interference, rare artefacts
  (blinks, muscle bursts) and electrode DC offsets.

All filters keep state, so EEG is generated chunk by chunk in simulated or
real time with the same result.  Units are volts.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
from scipy import signal
from telegrasp.commander.virtual.config import PopulationConfig, PresetConfig

#: Relative SSVEP amplitude by 10-20 channel name (occipital strongest); unknown names: 0.3.
CHANNEL_WEIGHT = {
    "Oz": 1.0, "O1": 0.9, "O2": 0.9, "POz": 0.75, "PO3": 0.65, "PO4": 0.65,
    "PO7": 0.6, "PO8": 0.6, "Pz": 0.45, "P3": 0.35, "P4": 0.35, "Iz": 0.9,
}


@dataclass(frozen=True)
class SubjectParams:
    """One subject's parameters (drawn by :func:`draw_subject`).

    Attributes
    ----------
    amplitude_v : fundamental response amplitude at 15 Hz on the best channel, volts
    freq_gain : (n_blocks,) per-frequency gain factors
    latency_s : visual latency, seconds
    background_v : RMS of the aperiodic background per channel, volts
    patterns : (n_harmonics, n_channels) spatial pattern of each harmonic
    offsets_v : (n_channels,) electrode DC offsets, volts
    """

    amplitude_v: float
    freq_gain: np.ndarray
    latency_s: float
    background_v: float
    patterns: np.ndarray
    offsets_v: np.ndarray


def draw_subject(preset: PresetConfig, pop: PopulationConfig, seed: int,
                 subject: int) -> SubjectParams:
    """Draw subject ``subject`` of the population with ``seed`` for ``preset``'s montage.

    Per-frequency gains are drawn from a stream keyed by the frequency itself, so a
    subject keeps its gain for e.g. 9 Hz whatever other frequencies a preset has.
    """
    rng = np.random.default_rng([seed, subject, 0])
    level_db = rng.normal(0.0, pop.ssvep_sd_db)
    bg_db = rng.normal(0.0, pop.background_sd_db)
    latency = max(0.05, rng.normal(pop.latency_s, pop.latency_sd_s))
    base = np.array([CHANNEL_WEIGHT.get(c, 0.3) for c in preset.ch_names])
    pats = base[None, :] * np.clip(1 + 0.25 * rng.standard_normal((pop.n_harmonics,
                                                                   len(base))), 0.1, None)
    pats /= pats.max(axis=1, keepdims=True)
    offsets = rng.normal(0.0, pop.offset_mv * 1e-3, len(base))
    gains = []
    for f in preset.freqs:
        frng = np.random.default_rng([seed, subject, 2, int(round(f * 1000))])
        # amplitude follows the background's 1/f slope, so SNR does not trend with f
        slope = (f / 15.0) ** (-pop.aperiodic_exponent / 2)
        gains.append(slope * 10 ** (frng.normal(0.0, pop.freq_gain_sd_db) / 20))
    return SubjectParams(
        amplitude_v=pop.ssvep_uv * 1e-6 * 10 ** (level_db / 20),
        freq_gain=np.array(gains),
        latency_s=float(latency),
        background_v=pop.background_uv * 1e-6 * 10 ** (bg_db / 20),
        patterns=pats,
        offsets_v=offsets,
    )


def _fractional_fir(exponent: float, n_taps: int = 1024) -> np.ndarray:
    """FIR of ``(1 - z^-1)^(-d)``, ``d = exponent / 2``: white in, 1/f^exponent power out."""
    d = exponent / 2
    h = np.empty(n_taps)
    h[0] = 1.0
    k = np.arange(1, n_taps)
    h[1:] = np.cumprod((k - 1 + d) / k)
    return h


class VirtualSubject:
    """A simulated person watching the blocks.

    Parameters
    ----------
    preset : montage, rate and block frequencies
    params : the subject's parameters
    pop : population settings (noise model)
    seed : noise stream seed
    t0 : time of the first sample, seconds on the shared clock
    neighbours : for each block, the blocks next to it (default: index ± 1)

    Notes
    -----
    The GUI (or :class:`~telegrasp.commander.virtual.stimulus.StimulusGenerator`) calls
    :meth:`present` for every presented frame and :meth:`look_at` when the
    simulated operator moves the gaze; :meth:`generate` produces the EEG up to a
    time.  Frames must be presented before the EEG for ``t - latency`` is
    generated; samples whose frame is not there yet see a blank screen.
    """

    def __init__(self, preset: PresetConfig, params: SubjectParams, pop: PopulationConfig,
                 seed: int = 0, t0: float = 0.0,
                 neighbours: dict[int, tuple[int, ...]] | None = None) -> None:
        self.preset = preset
        self.params = params
        self.pop = pop
        self.rate = float(preset.rate)
        self.n_blocks = len(preset.freqs)
        self.n_channels = len(preset.ch_names)
        # one stream per process, each drawn sample-major, so the EEG is the same whatever
        # the chunking
        # the GUI presents frames from its thread while a source thread generates EEG
        self._lock = threading.Lock()
        self._rng = np.random.default_rng([seed, 1])
        self._rng_ap = np.random.default_rng([seed, 2])
        self._rng_al = np.random.default_rng([seed, 3])
        self._rng_art = np.random.default_rng([seed, 4])
        self._rng_att = np.random.default_rng([seed, 5])
        self._rng_fl = np.random.default_rng([seed, 6])
        a = float(np.exp(-1.0 / (pop.fluctuation_s * self.rate)))
        self._fl_ab = (np.array([np.sqrt(1 - a * a) * pop.fluctuation_db]), np.array([1.0, -a]))
        self._fl_zi = np.array([self._rng_fl.normal(0.0, pop.fluctuation_db) * a])
        self._n_next = 0  # index of the next sample
        self.t0 = float(t0)
        nb = neighbours or {b: tuple(x for x in (b - 1, b + 1) if 0 <= x < self.n_blocks)
                            for b in range(self.n_blocks)}
        # gain[att + 1, b]: row 0 = attending nothing
        g = np.full((self.n_blocks + 1, self.n_blocks), pop.unattended_gain)
        for b in range(self.n_blocks):
            g[b + 1, list(nb.get(b, ()))] = pop.neighbour_gain
            g[b + 1, b] = 1.0
        self._gain = g * params.freq_gain[None, :] * params.amplitude_v
        self._harm = pop.harmonic_decay ** np.arange(pop.n_harmonics)
        # frames and gaze events
        self._ft = np.zeros(0)
        self._fl = np.zeros((0, self.n_blocks))
        self._gt = [-np.inf]
        self._gb = [-1]
        self._gg = [1.0]  # attention gain of each gaze period
        # filters with state
        self._vis_sos = signal.butter(2, min(60.0, 0.4 * self.rate), fs=self.rate, output="sos")
        self._vis_zi = np.zeros((self._vis_sos.shape[0], pop.n_harmonics, 2))
        self._fir = _fractional_fir(pop.aperiodic_exponent)
        self._fir_zi = np.zeros((self.n_channels + 1, len(self._fir) - 1))
        b_a, a_a = signal.iirpeak(pop.alpha_hz, 3.0, fs=self.rate)
        self._alpha = (b_a, a_a)
        self._alpha_zi = np.zeros((self.n_channels + 1, max(len(a_a), len(b_a)) - 1))
        self._bg_scale, self._alpha_scale = self._noise_scales()
        self._line_phase = self._rng.uniform(0, 2 * np.pi)
        self._line_ch = 1 + 0.3 * self._rng.standard_normal(self.n_channels)
        self._carry = np.zeros((self.n_channels, 0))  # artefact tails for later samples
        self._next_art = (int(self._rng_art.exponential(self.rate / pop.artefact_rate_hz))
                          if pop.artefact_rate_hz > 0 else 0)
        # warm the FIR state so the first second is stationary
        self._warm()

    # -- the agreed presenter interface -------------------------------------------------
    def present(self, t_flip: float, luminance: np.ndarray) -> None:
        """One presented frame: ``luminance (n_blocks,)`` in [0, 1] from ``t_flip`` on."""
        lum = np.asarray(luminance, dtype=np.float64).reshape(1, -1)
        self.present_frames(np.array([float(t_flip)]), lum)

    def present_frames(self, t_flips: np.ndarray, luminance: np.ndarray) -> None:
        """Many frames: ``t_flips (n,)`` increasing, ``luminance (n, n_blocks)`` in [0, 1]."""
        t_flips = np.asarray(t_flips, dtype=np.float64)
        luminance = np.asarray(luminance, dtype=np.float64)
        if luminance.shape != (t_flips.size, self.n_blocks):
            raise ValueError(f"luminance must be ({t_flips.size}, {self.n_blocks}), got "
                             f"{luminance.shape}")
        with self._lock:
            if t_flips.size and self._ft.size and t_flips[0] < self._ft[-1]:
                raise ValueError(f"frame at {t_flips[0]} s is before the last one at "
                                 f"{self._ft[-1]} s")
            self._ft = np.concatenate([self._ft, t_flips])
            self._fl = np.concatenate([self._fl, np.clip(luminance, 0.0, 1.0)])

    def look_at(self, block: int | None, now: float) -> None:
        """From ``now`` on, attend ``block`` (None: no block, e.g. looking at the video)."""
        if block is not None and not 0 <= block < self.n_blocks:
            raise ValueError(f"block {block} is not 0..{self.n_blocks - 1}")
        with self._lock:
            self._append_gaze(float(now), -1 if block is None else int(block))

    def _append_gaze(self, now: float, block: int) -> None:
        self._gt.append(now)
        self._gb.append(block)
        self._gg.append(10 ** (self._rng_att.normal(0.0, self.pop.trial_gain_sd_db) / 20))

    # -- EEG ------------------------------------------------------------------------------
    @property
    def next_time(self) -> float:
        """Timestamp of the next sample to be generated."""
        return self.t0 + self._n_next / self.rate

    def generate(self, until: float) -> tuple[np.ndarray, np.ndarray]:
        """All samples with timestamp ``<= until`` not generated yet.

        Returns
        -------
        data : (n_channels, n) float64 volts
        timestamps : (n,) float64 seconds
        """
        with self._lock:
            return self._generate(until)

    def _generate(self, until: float) -> tuple[np.ndarray, np.ndarray]:
        n_end = int(np.floor((until - self.t0) * self.rate + 1e-9)) + 1
        n = max(0, n_end - self._n_next)
        idx = self._n_next + np.arange(n)
        ts = self.t0 + idx / self.rate
        self._n_next += n
        if n == 0:
            return np.zeros((self.n_channels, 0)), ts
        out = self._response(ts) + self._background(ts)
        self._prune(ts[-1])
        return out, ts

    def _response(self, ts: np.ndarray) -> np.ndarray:
        tv = ts - self.params.latency_s
        fi = np.searchsorted(self._ft, tv, side="right") - 1
        seen = fi >= 0
        lum = np.where(seen[:, None], self._fl[np.maximum(fi, 0)] if self._ft.size else 0.5, 0.5)
        u = 2.0 * lum - 1.0  # (n, B)
        gi = np.searchsorted(np.asarray(self._gt), tv, side="right") - 1
        att = np.asarray(self._gb)[gi] + 1  # (n,) row of the gain table
        ramp = np.asarray(self._gg)[gi]
        if self.pop.buildup_s > 0:
            since = tv - np.asarray(self._gt)[gi]
            ramp = ramp * -np.expm1(-np.maximum(since, 0.0) / self.pop.buildup_s)
        if self.pop.fluctuation_db > 0:
            e = self._rng_fl.standard_normal(len(ts))
            log_g, self._fl_zi = signal.lfilter(*self._fl_ab, e, zi=self._fl_zi)
            ramp = ramp * 10 ** (log_g / 20)
        g = self._gain[att] * (seen * ramp)[:, None]  # (n, B)
        # Chebyshev recurrence T_{h+1} = 2 u T_h - T_{h-1}
        H = self.pop.n_harmonics
        s = np.empty((H, len(ts)))
        t_prev, t_cur = np.ones_like(u), u
        for h in range(H):
            s[h] = self._harm[h] * np.sum(g * t_cur, axis=1)
            t_prev, t_cur = t_cur, 2 * u * t_cur - t_prev
        s, self._vis_zi = signal.sosfilt(self._vis_sos, s, axis=1, zi=self._vis_zi)
        return self.params.patterns.T @ s

    def _noise_scales(self) -> tuple[float, float]:
        """Scale of the white drive for the wanted background RMS and alpha peak."""
        f = np.linspace(1, self.rate / 2 * 0.8, 2048)
        _, h_fir = signal.freqz(self._fir, 1, worN=f, fs=self.rate)
        _, h_a = signal.freqz(*self._alpha, worN=f, fs=self.rate)
        # RMS of the FIR output for unit white input, over 1 Hz .. 0.8 Nyquist
        var_bg = np.trapezoid(np.abs(h_fir) ** 2, f) * 2 / self.rate
        bg = self.params.background_v / np.sqrt(var_bg)
        i = int(np.argmin(np.abs(f - self.pop.alpha_hz)))
        peak_excess = 10 ** (self.pop.alpha_db / 10) - 1
        alpha = bg * np.abs(h_fir[i]) * np.sqrt(peak_excess) / np.abs(h_a[i])
        return float(bg), float(alpha)

    def _warm(self) -> None:
        w = self._rng.standard_normal((len(self._fir), self.n_channels + 1)).T
        _, self._fir_zi = signal.lfilter(self._fir, [1.0], w, axis=1, zi=self._fir_zi)

    def _background(self, ts: np.ndarray) -> np.ndarray:
        n = len(ts)
        C = self.n_channels
        rho = self.pop.spatial_correlation
        w = self._rng_ap.standard_normal((n, C + 1)).T
        ap, self._fir_zi = signal.lfilter(self._fir, [1.0], w, axis=1, zi=self._fir_zi)
        wa = self._rng_al.standard_normal((n, C + 1)).T
        al, self._alpha_zi = signal.lfilter(*self._alpha, wa, axis=1, zi=self._alpha_zi)
        x = self._bg_scale * (np.sqrt(rho) * ap[:1] + np.sqrt(1 - rho) * ap[1:])
        # alpha is occipital and largely common
        occ = np.array([CHANNEL_WEIGHT.get(c, 0.3) for c in self.preset.ch_names])[:, None]
        x += self._alpha_scale * occ * (0.8 * al[:1] + 0.6 * al[1:])
        line = np.sin(2 * np.pi * self.pop.line_hz * ts + self._line_phase)
        x += self.pop.line_uv * 1e-6 * self._line_ch[:, None] * line[None]
        x += self._artefacts(n)
        return x + self.params.offsets_v[:, None]

    def _artefacts(self, n: int) -> np.ndarray:
        """Artefacts as a Poisson process in sample time (events drawn in order, so the
        result does not depend on the chunking)."""
        C = self.n_channels
        out = np.zeros((C, n))
        m = min(n, self._carry.shape[1])
        out[:, :m] += self._carry[:, :m]
        self._carry = self._carry[:, m:]
        if self.pop.artefact_rate_hz <= 0:
            return out
        first = self._n_next - n  # absolute index of out[:, 0]
        rng = self._rng_art
        while self._next_art < first + n:
            start = self._next_art - first
            if rng.random() < 0.5:  # blink: slow, large frontally, small here
                length = int(0.4 * self.rate)
                shape = np.hanning(length) * rng.uniform(10, 30) * 1e-6
                art = shape[None, :] * np.linspace(1.0, 0.4, C)[:, None]
            else:  # muscle burst: broadband high-frequency noise
                length = int(rng.uniform(0.2, 0.8) * self.rate)
                burst = rng.standard_normal((length, C)).T * rng.uniform(5, 20) * 1e-6
                art = burst * np.hanning(length)[None, :]
            keep = min(start + length, n) - start
            out[:, start:start + keep] += art[:, :keep]
            tail = art[:, keep:]
            if tail.shape[1]:
                if self._carry.shape[1] < tail.shape[1]:
                    self._carry = np.pad(self._carry, ((0, 0), (0, tail.shape[1]
                                                                - self._carry.shape[1])))
                self._carry[:, :tail.shape[1]] += tail
            gap = rng.exponential(self.rate / self.pop.artefact_rate_hz)
            self._next_art += max(1, int(gap))
        return out

    def _prune(self, t_last: float) -> None:
        """Forget frames and gaze events that no future sample can see."""
        horizon = t_last - self.params.latency_s
        i = int(np.searchsorted(self._ft, horizon, side="right")) - 2
        if i > 0:
            self._ft = self._ft[i:]
            self._fl = self._fl[i:]
        j = int(np.searchsorted(np.asarray(self._gt), horizon, side="right")) - 2
        if j > 0:
            self._gt = self._gt[j:]
            self._gb = self._gb[j:]
            self._gg = self._gg[j:]


def make_subject(preset: PresetConfig, pop: PopulationConfig, seed: int, subject: int,
                 t0: float = 0.0) -> VirtualSubject:
    """Draw subject ``subject`` of population ``seed`` and build it (noise seeded from both)."""
    params = draw_subject(preset, pop, seed, subject)
    return VirtualSubject(preset, params, pop, seed=seed * 100003 + subject, t0=t0)
