"""What the calibration session's screen shows, phase by phase, and its static layer.

The calibration session (:mod:`telegrasp.commander.calibration`) shows the
six blocks through the same compositor as the commander; this module is the
part that differs: instead of command symbols, the block numbers, the cue and
the feedback.

=========  ===========================================================  =========
phase      on screen                                                    blocks
=========  ===========================================================  =========
ready      "calibration: get ready"                                     steady
rest       "rest"                                                       steady
cue        the target ringed in yellow, "look at block N"               steady
gaze       the same (the flicker phase restarts at its first frame)    flicker
hold       the same, after the gaze, until the feedback                 steady
report     free selection: "which block? press 1-6, 0 = none"           steady
feedback   the chosen block ringed in green, "chosen: block C"          steady
done       "calibration complete"                                       steady
=========  ===========================================================  =========

Cue, gaze and hold draw the same pixels (:meth:`CalibrationState.drawing`),
so the onset frame and the end of the gaze reuse the cached layer and cost no
more than any other frame.  Steady blocks show the flicker's mean luminance
(0.5), so the onset changes nothing but the flicker.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Final

from telegrasp.commander.gui.layout import CanvasLayout
from telegrasp.commander.gui.symbols import BLACK, GREEN, RGB, WHITE, Layer

#: The cue's colour: the target's ring and the caption's block number.
CUE: Final[RGB] = (255, 215, 0)
#: The indicator box of the calibration screen and its text.
PANEL: Final[RGB] = (60, 60, 60)


class CalibrationPhase(enum.Enum):
    """Where a calibration trial is (the screen's phase)."""

    READY = "ready"
    REST = "rest"
    CUE = "cue"
    GAZE = "gaze"
    HOLD = "hold"
    REPORT = "report"
    FEEDBACK = "feedback"
    DONE = "done"


#: The phases that show the cue (the same pixels in each).
_CUED = (CalibrationPhase.CUE, CalibrationPhase.GAZE, CalibrationPhase.HOLD)


@dataclass(frozen=True, slots=True)
class CalibrationState:
    """The calibration screen at one moment.

    Attributes
    ----------
    phase : CalibrationPhase
    trial : int
        The trial, 1-based (0 before the first).
    n_trials : int
        Trials in the session.
    target : int or None
        The cued block, 1-based; None for a rest trial ("look at no block") or a
        free-selection trial.
    free : bool
        A free-selection trial: the operator chooses the block.
    chosen : int or None
        Standard CCA's choice, 1-based (feedback).
    label : int or None
        The trial's label in the feedback (the cued target, or the reported block).
    n_blocks : int
        Blocks on screen (the report's key range).
    notice : str or None
        A line in red at the lower left (a failing recording, a stale video).
    """

    phase: CalibrationPhase = CalibrationPhase.READY
    trial: int = 0
    n_trials: int = 0
    target: int | None = None
    free: bool = False
    chosen: int | None = None
    label: int | None = None
    n_blocks: int = 6
    notice: str | None = None

    @property
    def flickers(self) -> bool:
        """True in the gaze phase only: every other phase shows the blocks steady."""
        return self.phase is CalibrationPhase.GAZE

    def caption(self) -> str:
        """The line at the top of the screen."""
        p = self.phase
        if p is CalibrationPhase.READY:
            return "calibration: get ready"
        if p is CalibrationPhase.REST:
            return "rest"
        if p in _CUED:
            if self.free:
                return "choose any block and look at it"
            if self.target is None:
                return "look at no block"
            return f"look at block {self.target}"
        if p is CalibrationPhase.REPORT:
            return f"which block? press 1-{self.n_blocks}, 0 = none"
        if p is CalibrationPhase.FEEDBACK:
            if self.chosen is None:
                return "no block chosen"
            if self.label is None:
                return f"chosen: block {self.chosen} (rest trial)"
            if self.label == self.chosen:
                return f"chosen: block {self.chosen} (correct)"
            return f"chosen: block {self.chosen} (target {self.label})"
        return "calibration complete"

    def drawing(self) -> tuple[object, ...]:
        """What the static layer depends on (equal for cue, gaze and hold)."""
        look = "cued" if self.phase in _CUED else self.phase.value
        rings: tuple[object, ...] = ()
        if self.phase in _CUED:
            rings = (self.target,)
        elif self.phase is CalibrationPhase.FEEDBACK:
            rings = (self.chosen, self.label)
        return (look, self.caption(), rings, self.trial, self.n_trials, self.notice)


def state_name(state: CalibrationState) -> str:
    """The phase as frame logs name it (``calibration_cue``, ...)."""
    return f"calibration_{state.phase.value}"


def calibration_layer(state: CalibrationState, layout: CanvasLayout) -> Layer:
    """The static layer of ``state``: block numbers, the cue or feedback rings, the
    caption and the indicator (trial n of N).  The discs are drawn over it."""
    layer = Layer(layout.height, layout.width, layout.scale)
    u = layout.symbol_size
    for b in layout.blocks:
        # at the upper left, clear of the cue and feedback rings
        off = b.radius * 0.95 + 0.3 * u
        layer.text(str(b.number), (b.cx - off, b.cy - off), 0.28 * u, WHITE)
    if state.phase in _CUED and state.target is not None:
        b = layout.blocks[state.target - 1]
        # a wide ring with a black edge on both sides: reads over any video
        width = max(3, int(round(0.16 * u)))
        layer.circle((b.cx, b.cy), b.radius + 0.08 * u + width / 2, CUE, width)
    if state.phase is CalibrationPhase.FEEDBACK:
        if state.label is not None and state.label != state.chosen:
            b = layout.blocks[state.label - 1]
            layer.circle((b.cx, b.cy), b.radius + 0.1 * u, CUE, layer.th(5))
        if state.chosen is not None:
            b = layout.blocks[state.chosen - 1]
            width = max(3, int(round(0.14 * u)))
            layer.circle((b.cx, b.cy), b.radius + 0.08 * u + width / 2, GREEN, width)
    colour = CUE if state.phase in _CUED and not state.free and state.target is not None \
        else WHITE
    layer.text(state.caption(), (layout.width / 2, 0.065 * layout.height),
               0.042 * layout.height, colour)
    x, y, w, h = layout.indicator
    layer.rect(x, y, x + w, y + h, PANEL, -1)
    layer.rect(x, y, x + w, y + h, BLACK, layer.th(3))
    layer.text("calibration", (x + w / 2, y + 0.28 * h), 0.17 * h, WHITE, outline=False)
    if state.trial:
        layer.text(f"{state.trial}/{state.n_trials}", (x + w / 2, y + 0.68 * h), 0.26 * h,
                   WHITE, outline=False)
    return layer
