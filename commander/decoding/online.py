"""Decisions for gaze trials from the live signal buffer (pure: no threads, no clock).

:class:`GazeDecider` asks the :class:`~telegrasp.commander.signal.online.SignalBuffer`
for the samples since a gaze onset and hands them to a
:class:`~telegrasp.commander.decoding.stopping.DynamicStopper`.  Whatever is wrong with
the samples (a gap, NaNs, flat or saturated channels, a stalled source) comes
back as ``Outcome.SIGNAL_BAD`` with the reason; it never becomes a block.
"""

from __future__ import annotations

import numpy as np
from telegrasp.commander.decoding.base import Decision, Outcome
from telegrasp.commander.decoding.stopping import DynamicStopper
from telegrasp.commander.signal.online import BadWindow, SignalBuffer


class GazeDecider:
    """Decide one gaze trial at a time.

    Parameters
    ----------
    buffer : the live, filtered signal
    stopper : decoder plus stopping rule
    latency_s : skip this much after the onset (visual latency), seconds
    stall_s : no new samples for this long past the needed time means the source stopped
    """

    def __init__(self, buffer: SignalBuffer, stopper: DynamicStopper, latency_s: float = 0.14,
                 stall_s: float = 1.0) -> None:
        self.buffer = buffer
        self.stopper = stopper
        self.latency_s = float(latency_s)
        self.stall_s = float(stall_s)

    def decide(self, onset: float, now: float, costly: frozenset[int] = frozenset()) -> Decision:
        """Decision for the gaze that began at ``onset`` (EEG clock), asked at ``now``.

        Returns ``UNDECIDED`` until the stopper is sure or the maximum window has passed;
        ``SIGNAL_BAD`` (with the reason) when the samples cannot be used.
        """
        start = onset + self.latency_s
        have = self.buffer.latest - start
        if have < self.stopper.rule.steps_s[0]:
            if now - max(self.buffer.latest, start) > self.stall_s and \
                    now > start + self.stopper.rule.steps_s[0]:
                return Decision(Outcome.SIGNAL_BAD, None, np.zeros(0), 0.0, 0.0,
                                f"no samples for {now - self.buffer.latest:.1f} s: the "
                                "source has stopped")
            return Decision(Outcome.UNDECIDED, None, np.zeros(0), 0.0, 0.0, "waiting for samples")
        # exactly the samples the stopper decodes (its longest step that fits), so the
        # buffer judges those and nothing that happened to arrive in the same chunk
        length = max(s for s in self.stopper.rule.steps_s if s <= have)
        win = self.buffer.window(start, length)
        if isinstance(win, BadWindow):
            # samples still to come (e.g. a sender clock slightly slower than nominal) are
            # not bad signal: wait for them
            outcome = Outcome.UNDECIDED if win.pending else Outcome.SIGNAL_BAD
            return Decision(outcome, None, np.zeros(0), 0.0, length, win.reason)
        return self.stopper.decide(win.astype(np.float64), costly)
