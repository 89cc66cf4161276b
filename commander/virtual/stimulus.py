"""Stimulus generator: per-block luminance of each presented frame (DESIGN §4).

Each block's luminance is ``½(1 + sin(2π f (t_flip - t_onset) + φ))``,
computed from the flip time (never a frame counter), so a frequency that does
not divide the refresh rate is exact and a dropped frame does not shift the
phase.  Phase-locked mode restarts the phase at each gaze onset; free-running
mode (LEDs driven on their own, as in SSVEP-Exo) keeps one random phase per
block from time zero.  This generator stands in for the GUI's probe presenter
and calls the same :meth:`VirtualSubject.present` interface.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from telegrasp.commander.eeg.base import Marker


class Presenter(Protocol):
    """Anything that consumes presented frames (the virtual subject does)."""

    def present_frames(self, t_flips: np.ndarray, luminance: np.ndarray) -> None: ...


class StimulusGenerator:
    """Flicker luminance at a configured refresh rate.

    Parameters
    ----------
    freqs : (n_blocks,) Hz
    refresh_hz : display refresh rate (64 Hz as in the paper)
    phases : (n_blocks,) radians added to each block (default zeros)
    phase_locked : restart the phase at each :meth:`onset` (else free-running from t = 0)
    seed : for the random phases of free-running mode
    """

    def __init__(self, freqs, refresh_hz: float = 64.0, phases=None, phase_locked: bool = True,
                 seed: int = 0) -> None:
        self.freqs = np.asarray(freqs, dtype=np.float64)
        self.refresh_hz = float(refresh_hz)
        if phases is None:
            phases = (np.zeros(self.freqs.size) if phase_locked
                      else np.random.default_rng([seed, 7]).uniform(0, 2 * np.pi, self.freqs.size))
        self.phases = np.asarray(phases, dtype=np.float64)
        self.phase_locked = phase_locked
        self.t_onset = 0.0
        self._next_flip = 0  # frame index of the next flip to present
        self.markers: list[Marker] = []
        self.on = True

    def onset(self, t: float, target: int = -1) -> Marker:
        """A gaze onset at ``t``: restarts the phase (phase-locked) and logs a marker."""
        if self.phase_locked:
            self.t_onset = float(t)
        m = Marker(float(t), "onset", int(target))
        self.markers.append(m)
        return m

    def start_at(self, t: float) -> None:
        """Produce no frame flipped before ``t``: the screen comes on at ``t``.

        A source on a real-time clock starts at its ``now`` (``perf_counter``: the
        machine's uptime, days of frames), not at zero.
        """
        self._next_flip = max(self._next_flip, int(np.ceil(t * self.refresh_hz - 1e-9)))

    def luminance(self, t_flips: np.ndarray) -> np.ndarray:
        """``(n, n_blocks)`` luminance in [0, 1] of frames flipped at ``t_flips (n,)``."""
        t = np.asarray(t_flips, dtype=np.float64)[:, None] - self.t_onset
        lum = 0.5 * (1.0 + np.sin(2 * np.pi * self.freqs[None, :] * t + self.phases[None, :]))
        return lum if self.on else np.zeros_like(lum)

    def frames_until(self, t_end: float) -> tuple[np.ndarray, np.ndarray]:
        """Flip times ``k / refresh`` not yet produced and ``<= t_end``, with their luminance.

        Frames are produced in order; a phase restart applies to frames after it.
        """
        k_end = int(np.floor(t_end * self.refresh_hz + 1e-9))
        k = np.arange(self._next_flip, k_end + 1)
        self._next_flip = max(self._next_flip, k_end + 1)
        t = k / self.refresh_hz
        return t, self.luminance(t)

    def drive(self, presenter: Presenter, t_end: float) -> int:
        """Present every frame up to ``t_end`` to ``presenter``; returns how many."""
        t, lum = self.frames_until(t_end)
        if t.size:
            presenter.present_frames(t, lum)
        return int(t.size)
