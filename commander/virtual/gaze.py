"""Where a virtual subject looks, from the session's marker stream.

A virtual subject that watches the real screen (``telegrasp simulate-eeg
--watch-screen``) knows nothing of the session but what a person in the chair
would: the cue on screen, and, for the commander's simulated operator, the
block it intends.  Both reach it as markers of the ``telegrasp-markers``
stream (:mod:`telegrasp.commander.markers`).  :class:`GazeFollower` turns
those markers into :meth:`~telegrasp.commander.virtual.subject.VirtualSubject.look_at`
calls; it is pure (text and time in, :class:`Look` values out) and reads no
clock.

The rules (blocks in markers are numbered from 1, looks from 0):

``cue trial=N target=K``
    look at block K from the cue's time plus ``cue_shift_s`` (0.5 s: the eyes
    reach the cued block during the cue, as in the simulated calibration);
    ``target=none`` looks at no block from then.
``cue trial=N target=free``
    free selection: the calibration asks the operator to report the chosen
    block with a key press, which a subject that only sees the screen cannot
    give.  The follower logs this once and looks at a block of its own
    choosing (each block equally often, in a shuffled order); the report has
    to come from elsewhere, so a free-selection calibration does not finish
    with this subject alone.
``gaze_end trial=N``
    look away (no block) from the marker's time.
``intent trial=N block=K`` (``block=none``)
    the commander's simulated operator intends block K (or none) from the
    marker's time.
``end ...``
    the session ended: look away.

Every other marker leaves the gaze where it is.  Looks come out in time
order: one stamped before the previous look is moved to the previous look's
time, because the subject's gaze record must not go back in time.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from telegrasp.commander.markers import fields_of

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Look:
    """One gaze change: from ``t`` on, look at ``block`` (0-based; None: no block)."""

    block: int | None
    t: float


class GazeFollower:
    """Marker text and time in, gaze changes out.

    Parameters
    ----------
    n_blocks : int
        Blocks the subject can look at; marker blocks beyond them are looked past.
    cue_shift_s : float
        Delay from a cue to the gaze on the cued block, s.
    seed : int
        Seed of the order of the blocks chosen in free selection.
    """

    def __init__(self, n_blocks: int, cue_shift_s: float = 0.5, seed: int = 0) -> None:
        if n_blocks < 1:
            raise ValueError(f"n_blocks must be >= 1, got {n_blocks}")
        self.n_blocks = int(n_blocks)
        self.cue_shift_s = float(cue_shift_s)
        self._rng = np.random.default_rng([seed, 23])
        self._choices: list[int] = []
        self._last_t = -np.inf
        self._told_free = False
        self._told_range: set[int] = set()

    def feed(self, text: str, t: float) -> list[Look]:
        """The gaze changes that the marker ``text`` at ``t`` (subject's clock, s) causes."""
        words = text.split(maxsplit=1)
        if not words:
            return []
        code, fields = words[0], fields_of(text)
        if code == "cue":
            target = fields.get("target")
            if target is None:
                log.warning("cue marker without a target: %r", text)
                return []
            if target == "free":
                return self._look(self._free_choice(), t + self.cue_shift_s)
            return self._look(self._block(target, text), t + self.cue_shift_s)
        if code == "intent":
            block = fields.get("block")
            if block is None:
                log.warning("intent marker without a block: %r", text)
                return []
            return self._look(self._block(block, text), t)
        if code in ("gaze_end", "end"):
            return self._look(None, t)
        return []

    def reset(self, t: float) -> list[Look]:
        """A new marker stream (a new session): look away from ``t``."""
        return self._look(None, t)

    def _look(self, block: int | None, t: float) -> list[Look]:
        t = max(float(t), self._last_t)
        self._last_t = t
        return [Look(block, t)]

    def _block(self, word: str, text: str) -> int | None:
        """A marker's 1-based block word as a 0-based block (None: none or out of range)."""
        if word.lower() == "none":
            return None
        try:
            number = int(word)
        except ValueError:
            log.warning("marker %r: block %r is not a number or none; looking at no block",
                        text, word)
            return None
        if not 1 <= number <= self.n_blocks:
            if number not in self._told_range:
                self._told_range.add(number)
                log.warning("marker %r names block %d, the subject has blocks 1..%d; "
                            "looking at no block", text, number, self.n_blocks)
            return None
        return number - 1

    def _free_choice(self) -> int:
        if not self._told_free:
            self._told_free = True
            log.warning("free selection: a subject that only sees the screen cannot report "
                        "its choice (a key press); it looks at blocks of its own choosing, "
                        "and the report must come from elsewhere")
        if not self._choices:
            self._choices = [int(b) for b in self._rng.permutation(self.n_blocks)]
        return self._choices.pop(0)
