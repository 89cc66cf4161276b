"""A virtual subject's EEG as a real LSL outlet (``telegrasp simulate-eeg``).

The stimulus is generated here, on the outlet's clock, so any LSL client (the
commander with ``--eeg lsl``, a calibration with ``--source lsl``, LabRecorder)
sees a subject whose EEG follows the block it looks at.
"""

from __future__ import annotations

from typing import Callable

from telegrasp.commander.blocks import to_index
from telegrasp.commander.virtual.config import PopulationConfig, PresetConfig


def publish_lsl(preset: PresetConfig, subject: int, seed: int, name: str, target: int | None,
                duration: float, say: Callable[[str], None]) -> None:
    """Publish until ``duration`` s have passed (0: until Ctrl-C).

    Parameters
    ----------
    target : int, optional
        The block the subject looks at, 1-based (None: no block).
    say : callable
        Gets the line announcing the stream.
    """
    from telegrasp.commander.eeg.lsl import LSLOutlet, local_clock
    from telegrasp.commander.eeg.virtual import VirtualSource
    from telegrasp.commander.virtual.stimulus import StimulusGenerator
    from telegrasp.commander.virtual.subject import make_subject

    p = preset
    t0 = local_clock()
    vs = make_subject(p, PopulationConfig(), seed, subject, t0=t0)
    stim = StimulusGenerator(p.freqs, p.refresh_hz, phase_locked=p.phase_locked, seed=seed)
    if target is not None:
        vs.look_at(to_index(target), t0)
    src = VirtualSource(vs, stim, chunk_s=0.02, realtime=True, clock=local_clock, name=name)
    outlet = LSLOutlet(src.info, source_id=f"{name}-{seed}-{subject}")
    say(f"publishing LSL stream {name!r}: {len(p.ch_names)} channels at {p.rate} Hz "
        f"({', '.join(p.ch_names)}); Ctrl-C to stop")
    try:
        while duration <= 0 or local_clock() - t0 < duration:
            chunk = src.read(timeout=0.1)
            if chunk is not None:
                outlet.push(chunk)
    except KeyboardInterrupt:
        pass
    finally:
        outlet.close()
