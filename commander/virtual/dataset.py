"""Simulated recordings in the SSVEP-Exo npz layout (one dict per subject).

Each trial: the subject looks at nothing for a rest period, then at the
target (or still at nothing for a rest trial).  In the ``exo`` preset t = 0
of an epoch is the cue and the gaze lands ``gaze_shift_s`` later, while the
LEDs run freely; in the ``paper`` preset the target is cued 2 s before t = 0,
and t = 0 is the gaze onset, where the flicker phase restarts.  Epochs span
-0.5 s to ``gaze_s + 0.5`` s, like the real files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from telegrasp.commander.blocks import to_block
from telegrasp.commander.virtual.config import PopulationConfig, PresetConfig
from telegrasp.commander.virtual.stimulus import StimulusGenerator
from telegrasp.commander.virtual.subject import make_subject

TMIN = -0.5


def trial_order(n_classes: int, per_class: int, rng: np.random.Generator) -> np.ndarray:
    """Balanced, shuffled targets: each of ``n_classes`` exactly ``per_class`` times."""
    order = np.repeat(np.arange(n_classes), per_class)
    rng.shuffle(order)
    return order


def simulate_subject(preset: PresetConfig, pop: PopulationConfig, seed: int,
                     subject: int) -> dict[str, np.ndarray]:
    """Simulate one subject's sessions.

    Returns
    -------
    dict with the keys of the SSVEP-Exo layout: ``X (n_trials, C, S)`` float32 volts,
    ``y (n_trials,)`` int8 (0 rest, k = freqs[k]), ``freqs`` float32 (nan first),
    ``session`` int8, ``ch_names``, ``sfreq``, ``tmin``; plus ``window_start`` (default
    decoding window start, s) and ``phase_locked``.
    """
    rng = np.random.default_rng([seed, subject, 5])
    vs = make_subject(preset, pop, seed, subject)
    stim = StimulusGenerator(preset.freqs, preset.refresh_hz, phase_locked=preset.phase_locked,
                             seed=seed * 1000 + subject)
    n_cls = len(preset.freqs) + (1 if preset.rest_class else 0)
    rate = preset.rate
    n_ep = int(round((preset.gaze_s + 0.5 - TMIN) * rate))
    epochs, labels, sessions = [], [], []
    chunks, stamps = [], []
    t = 1.0
    onsets = []
    for sess in range(preset.sessions):
        for lab in trial_order(n_cls, preset.trials_per_class, rng):
            block = None if preset.rest_class and lab == 0 else int(lab) - preset.rest_class
            rest_s = 1.0 + rng.uniform(0, 1.0)
            if preset.phase_locked:
                t_zero = t + rest_s + 2.0  # 2 s cue, then the onset
                vs.look_at(None, t)
                vs.look_at(block, t + rest_s + rng.uniform(0.3, 0.8))
            else:
                t_zero = t + rest_s  # cue
                vs.look_at(None, t)
                vs.look_at(block, t_zero + preset.gaze_shift_s
                          + rng.uniform(-preset.gaze_shift_jitter_s, preset.gaze_shift_jitter_s))
            t_end = t_zero + preset.gaze_s + 0.5
            stim.drive(vs, t_zero - 1e-9)
            stim.onset(t_zero, -1 if block is None else block)
            stim.drive(vs, t_end)
            x, ts = vs.generate(t_end)
            chunks.append(x)
            stamps.append(ts)
            onsets.append(t_zero)
            labels.append(lab)
            sessions.append(sess)
            t = t_end
        t += 5.0  # pause between sessions
        vs.look_at(None, t - 5.0)
        stim.drive(vs, t)
        x, ts = vs.generate(t)
        chunks.append(x)
        stamps.append(ts)
    data = np.concatenate(chunks, axis=1)
    times = np.concatenate(stamps)
    for t_zero in onsets:
        i0 = int(np.searchsorted(times, t_zero + TMIN - 0.5 / rate))
        epochs.append(data[:, i0:i0 + n_ep])
    freqs = np.array(([np.nan] if preset.rest_class else []) + list(preset.freqs), np.float32)
    if not preset.rest_class:
        labels = [to_block(lab) for lab in labels]
        freqs = np.concatenate([[np.nan], freqs]).astype(np.float32)
    return {
        "X": np.stack(epochs).astype(np.float32),
        "y": np.array(labels, np.int8),
        "freqs": freqs,
        "session": np.array(sessions, np.int8),
        "ch_names": np.array(preset.ch_names),
        "sfreq": np.array(int(rate) if float(rate).is_integer() else rate),
        "tmin": np.array(TMIN),
        "window_start": np.array(preset.window_start_s),
        "phase_locked": np.array(preset.phase_locked),
    }


def write_dataset(out: Path, preset: PresetConfig, subjects: int, seed: int) -> list[Path]:
    """Simulate ``subjects`` subjects into ``out``/subjectNN.npz (progress on stderr)."""
    from telegrasp.shared.progress import progress

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in progress(range(subjects), desc="subjects"):
        d = simulate_subject(preset, PopulationConfig(), seed, i)
        paths.append(out / f"subject{i + 1:02d}.npz")
        np.savez_compressed(paths[-1], **d)  # type: ignore[arg-type]
    return paths
