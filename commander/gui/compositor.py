"""The compositor: the frame the screen shows at a given flip time.

Pure in the sense that matters: :meth:`Compositor.compose` returns a new
``(H, W, 3)`` uint8 RGB array that depends only on its arguments and the
configuration.  It memoises the parts that change slowly (the scaled video,
one symbol layer per substep, the indicator and ring overlays), which never
changes what it returns.

Layers, bottom to top:

1. the newest video frame, scaled to the canvas (letterboxed by default) and
   multiplied by ``video_alpha`` over the stimulus window's black background —
   the paper's two windows superimposed by transparency (Kim et al. §2.2);
2. the substep's symbols (opaque, outlined), the dotted rings of unassigned
   blocks and the block numbers; in the selection mode (:mod:`telegrasp.commander.select`)
   the screen's symbols and a mark beside every candidate in the video: the
   badge (colour and number) of the block that selects it, placed at the
   marker's ``(u, v)`` mapped through the video's scaling
   (:meth:`Compositor._marker_geometry`);
3. the green ring around the decided block, the lower-right indicator (the
   substep's colour and caption, the trial phase), any notice;
4. six opaque discs whose value comes from the flip time alone (DESIGN §4):
   ``L = ½(1 + sin(2π f (t_flip − t_onset) + φ))``, written as
   ``round(255 · L^(1/γ))`` in all three channels; a *steady* trial view
   (:attr:`TrialView.steady`) shows the flicker's mean, ``L = ½``, instead.

The calibration session's screen (a ``CalibrationState`` in place of the
mode's state) replaces layers 2 and 3 by the block numbers, the cue and the
feedback (:mod:`telegrasp.commander.gui.calibration_view`).

Because the discs are painted last and opaque, the video under them cannot
change their luminance: every pixel of a disc has exactly the value the
formula gives (the bound the tests check is zero code values).  Only the discs
change from one display frame to the next, so a frame costs one copy of the
cached background plus six filled circles; the background is rebuilt only
when the video frame, the substep, the trial phase, the decided block, the
notice or the status changes.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np
from telegrasp.commander import select
from telegrasp.commander.blocks import to_index
from telegrasp.commander.fsm import FsmState, PreShape, Substep, assignments, block_table
from telegrasp.commander.gui.calibration_view import (
    CalibrationState,
    calibration_layer,
    state_name,
)
from telegrasp.commander.gui.config import GuiConfig
from telegrasp.commander.gui.layout import CanvasLayout, luminance_to_value, resolve_layout
from telegrasp.commander.gui.symbols import (
    BLACK,
    FONT,
    GREEN,
    INDICATOR,
    ORANGE,
    RED,
    RGB,
    SELECT_INDICATOR,
    Layer,
    select_symbol_layer,
    symbol_layer,
)

#: What the GUI draws: the substep FSM's state or the selection mode's (or the
#: calibration session's screen).
ModeState = FsmState | select.SelectState | CalibrationState

#: The luminance of a steady block (:attr:`TrialView.steady`): the flicker's mean.
STEADY_LUMINANCE = 0.5

#: The executor's video frame size that marker pixel positions refer to when no
#: frame has been shown yet (PROTOCOL.md §4.1).
NOMINAL_VIDEO_SIZE = (640, 480)


def state_label(state: ModeState) -> str:
    """The substep's or selection screen's name (frame logs, markers)."""
    if isinstance(state, select.SelectState):
        return f"select_{state.screen.value}"
    if isinstance(state, CalibrationState):
        return state_name(state)
    return state.substep.value


class TrialPhase(enum.Enum):
    """Where a gaze trial is; the indicator shows it (Kim et al. §2.2)."""

    IDLE = ""  # between trials (the robot moves); no caption
    ONSET = "on"  # the trial has begun; the flicker phase restarts here
    GAZE = "ing"  # gazing
    RESULT = "result"  # the decided block's number (or "-" for no control)


@dataclass(frozen=True, slots=True)
class TrialView:
    """The trial as the GUI shows it.

    Attributes
    ----------
    onset : float
        The trial's onset on the flip clock, s; the flicker phase is zero here.
    phase : TrialPhase
        What the indicator says.
    decided : int or None
        The decided block (1..6) while ``phase`` is ``RESULT``; ``None`` there
        means "no control".
    steady : bool
        Show the blocks steady at the flicker's mean luminance (no flicker), as the
        calibration session does outside its gaze periods.
    """

    onset: float = 0.0
    phase: TrialPhase = TrialPhase.IDLE
    decided: int | None = None
    steady: bool = False

    def caption(self) -> str:
        """The indicator's trial text: "on", "ing", "3", "-" or ""."""
        if self.phase is TrialPhase.RESULT:
            return "-" if self.decided is None else str(self.decided)
        return str(self.phase.value)


#: How long the indicator says "on" after a trial's onset, s.
ONSET_CAPTION_S = 0.5


def trial_phase(into_s: float, gaze_s: float, onset_caption_s: float = ONSET_CAPTION_S
                ) -> TrialPhase:
    """The indicator's phase ``into_s`` seconds after a trial's onset.

    "on" for ``onset_caption_s``, "ing" until the gaze of ``gaze_s`` ends,
    then the result (the decided block) — Kim et al. §2.2.
    """
    if into_s < 0:
        return TrialPhase.IDLE
    if into_s < min(onset_caption_s, gaze_s):
        return TrialPhase.ONSET
    if into_s < gaze_s:
        return TrialPhase.GAZE
    return TrialPhase.RESULT


class VideoFrameError(ValueError):
    """A video frame the compositor cannot show (shape or dtype named in the message)."""


def as_rgb(frame: np.ndarray) -> np.ndarray:
    """``frame`` as ``(h, w, 3)`` uint8 RGB: grey ``(h, w)`` is expanded, RGBA loses alpha.

    Raises
    ------
    VideoFrameError
        For any other shape or a dtype other than uint8.
    """
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8:
        raise VideoFrameError(f"video frame must be a uint8 array, got "
                              f"{getattr(frame, 'dtype', type(frame).__name__)}")
    if frame.ndim == 2 and min(frame.shape) > 0:
        return cv2.cvtColor(frame, cv2.COLOR_GRAY2RGB)
    if frame.ndim == 3 and frame.shape[2] in (3, 4) and min(frame.shape[:2]) > 0:
        return frame if frame.shape[2] == 3 else np.ascontiguousarray(frame[..., :3])
    raise VideoFrameError(f"video frame must be (H, W, 3) RGB, (H, W, 4) RGBA or (H, W) grey, "
                          f"got shape {frame.shape}")


def block_luminance(layout: CanvasLayout, t_flip: float, onset: float) -> np.ndarray:
    """``½(1 + sin(2π f (t_flip − onset) + φ))`` per block, shape ``(n_blocks,)``."""
    tau = t_flip - onset
    return 0.5 * (1.0 + np.sin(2.0 * np.pi * layout.freqs_hz * tau + layout.phases_rad))


class Compositor:
    """Builds presented frames for one canvas configuration.

    Parameters
    ----------
    config : GuiConfig
        Canvas size, video opacity and fit, gamma, block layout.
    placeholder : str or None
        Written on the background while there is no video frame (None: a plain
        neutral background, as the calibration session shows without video).
    """

    def __init__(self, config: GuiConfig, placeholder: str | None = "no video") -> None:
        self.config = config
        self.placeholder = placeholder
        self.layout = resolve_layout(config)
        #: The block table for the configured camera view (what the symbols show).
        self.table = block_table(config.screen_axes())
        self._symbols: dict[Substep, Layer] = {}
        self._video_key: object = None
        self._video_ref: np.ndarray | None = None
        self._video_canvas: np.ndarray | None = None
        # scene key -> (rgb, mask, row bands, serial); the serial (never an
        # id(), which a freed array's successor may reuse) keys the background.
        self._static: dict[object, tuple[np.ndarray, np.ndarray, tuple[slice, ...], int]] = {}
        self._serial = 0
        self._video_rect: tuple[int, int, int, int] | None = None
        self._video_size: tuple[int, int] | None = None
        self._select_symbols: dict[object, Layer] = {}
        self._bg_key: object = None
        self._bg: np.ndarray | None = None

    # -- cached layers -----------------------------------------------------

    def prepare(self) -> None:
        """Build every substep's symbol layer now (tens of ms each at 1080p), so
        no display frame pays for it when the substep changes."""
        for substep in Substep:
            self.symbols(substep)

    def symbols(self, substep: Substep) -> Layer:
        """The static symbol layer of ``substep`` (built once)."""
        layer = self._symbols.get(substep)
        if layer is None:
            layer = self._symbols[substep] = symbol_layer(substep, self.layout, self.table)
        return layer

    def _marker_geometry(self) -> tuple[tuple[int, int], tuple[int, int, int, int]]:
        """(frame size, canvas rect) that marker pixel positions map through.

        The shown video's; before the first frame, the nominal 640 x 480 frame
        fitted as the configured ``video_fit`` would."""
        if self._video_size is not None and self._video_rect is not None:
            return self._video_size, self._video_rect
        fw, fh = NOMINAL_VIDEO_SIZE
        w, h = self.layout.width, self.layout.height
        if self.config.video_fit == "stretch":
            return (fw, fh), (0, 0, w, h)
        sc = min(w / fw, h / fh)
        tw, th = max(1, int(round(fw * sc))), max(1, int(round(fh * sc)))
        return (fw, fh), ((w - tw) // 2, (h - th) // 2, tw, th)

    def select_symbols(self, state: select.SelectState) -> Layer:
        """The symbol layer of a selection screen, with the marks beside the objects
        (built when the screen, page, markers or video geometry change)."""
        size, rect = self._marker_geometry()
        key = (state.screen, state.page, state.objects, state.boxes, state.object_slots,
               state.box_slots, state.awaiting, size, rect)
        layer = self._select_symbols.get(key)
        if layer is None:
            if len(self._select_symbols) >= 8:
                self._select_symbols.pop(next(iter(self._select_symbols)))
            layer = self._select_symbols[key] = select_symbol_layer(
                state, self.layout, size, rect)
        return layer

    def _video(self, frame: np.ndarray | None) -> np.ndarray:
        """The video layer: ``frame`` scaled into the canvas, times ``video_alpha``.

        Written in place into one buffer (fresh 6 MB allocations cost page
        faults every frame).
        """
        # Identity of the frame object: receivers hand over a new array per
        # decoded frame; we hold a reference so the id cannot be reused.
        key = None if frame is None else (id(frame), frame.shape)
        if self._video_canvas is not None and key == self._video_key:
            return self._video_canvas
        cfg, h, w = self.config, self.layout.height, self.layout.width
        if self._video_canvas is None:
            self._video_canvas = np.zeros((h, w, 3), np.uint8)
        canvas = self._video_canvas
        if frame is None:
            canvas[:] = 24
            if self.placeholder:
                put_text(canvas, self.placeholder, (w / 2, h / 2), 0.05 * h, (150, 150, 150))
            self._video_rect = None
            self._video_size = None
        else:
            rgb = as_rgb(frame)
            # Scale the opacity at the source size: it is the cheaper one.
            src = cv2.convertScaleAbs(rgb, alpha=cfg.video_alpha) if cfg.video_alpha < 1 \
                else rgb
            fh, fw = rgb.shape[:2]
            if cfg.video_fit == "stretch":
                tw, th = w, h
            else:
                s = min(w / fw, h / fh)
                tw, th = max(1, int(round(fw * s))), max(1, int(round(fh * s)))
            x0, y0 = (w - tw) // 2, (h - th) // 2
            rect = (x0, y0, tw, th)
            self._video_size = (fw, fh)
            if rect != self._video_rect:  # new geometry: clear the bars once
                canvas[:] = 0
                self._video_rect = rect
            interp = cv2.INTER_AREA if tw < fw else cv2.INTER_LINEAR
            canvas[y0:y0 + th, x0:x0 + tw] = cv2.resize(src, (tw, th), interpolation=interp)
        self._video_key, self._video_ref = key, frame
        return canvas

    def static_layer(self, state: ModeState, trial: TrialView,
                     status: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Symbols plus overlays (ring, indicator, notices) as ``(rgb, mask)``.

        ``rgb`` is ``(H, W, 3)`` uint8, ``mask`` ``(H, W)`` uint8 (255 where
        drawn).  Cached per scene: it changes only with the substep, the
        trial phase, the decided block, the notice or the status.
        """
        rgb, mask, _, _ = self._static_entry(state, trial, status)
        return rgb, mask

    def _static_entry(self, state: ModeState, trial: TrialView, status: str | None
                      ) -> tuple[np.ndarray, np.ndarray, tuple[slice, ...], int]:
        if isinstance(state, CalibrationState):
            return self._calibration_entry(state, status)
        if isinstance(state, select.SelectState):
            geometry = self._marker_geometry()
            key: object = ("select", state, trial.phase, trial.decided, status, geometry)
        else:
            key = (state.substep, state.posture, state.notice, trial.phase, trial.decided,
                   status)
        hit = self._static.get(key)
        if hit is not None:
            return hit
        sym = self.select_symbols(state) if isinstance(state, select.SelectState) \
            else self.symbols(state.substep)
        rgb, mask = sym.rgb.copy(), sym.mask.copy()
        self._draw_overlay(rgb, state, trial, status, lambda c: c)
        self._draw_overlay(mask, state, trial, status, lambda c: (255, 255, 255))
        return self._store(key, rgb, mask)

    def _calibration_entry(self, state: CalibrationState, status: str | None
                           ) -> tuple[np.ndarray, np.ndarray, tuple[slice, ...], int]:
        """The calibration screen's layer (cached by what it draws, so cue, gaze and
        hold share one entry: the onset frame builds nothing)."""
        key = ("calibration", state.drawing(), status)
        hit = self._static.get(key)
        if hit is not None:
            return hit
        layer = calibration_layer(state, self.layout)
        rgb, mask = layer.rgb, layer.mask
        lines = [ln for s in (status, state.notice) if s for ln in s.splitlines()]
        self._draw_notices(rgb, lines, lambda c: c)
        self._draw_notices(mask, lines, lambda c: (255, 255, 255))
        return self._store(key, rgb, mask)

    def _store(self, key: object, rgb: np.ndarray, mask: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, tuple[slice, ...], int]:
        """Cache one static layer under ``key`` with its row bands and a new serial."""
        # Row bands that hold drawn pixels: the masked copy skips empty rows.
        rows = np.flatnonzero(np.diff(np.r_[0, mask.any(axis=1).astype(np.int8), 0]))
        bands = tuple(slice(int(a), int(b)) for a, b in zip(rows[::2], rows[1::2], strict=True))
        if len(self._static) >= 8:  # a few scenes alternate; bound the memory
            self._static.pop(next(iter(self._static)))
        self._serial += 1
        entry = self._static[key] = (rgb, mask, bands, self._serial)
        return entry

    def background(self, video_frame: np.ndarray | None, state: ModeState, trial: TrialView,
                   status: str | None = None) -> np.ndarray:
        """Everything but the discs (cached; do not modify the returned array)."""
        video = self._video(video_frame)
        rgb, mask, bands, serial = self._static_entry(state, trial, status)
        key = (self._video_key, serial)
        if self._bg is not None and key == self._bg_key:
            return self._bg
        if self._bg is None:
            self._bg = np.empty_like(video)
        bg = self._bg
        np.copyto(bg, video)
        for band in bands:
            cv2.copyTo(rgb[band], mask[band], bg[band])  # in place: row bands are contiguous
        self._bg_key = key
        return bg

    def _draw_overlay(self, img: np.ndarray, state: FsmState | select.SelectState,
                      trial: TrialView, status: str | None, ink: Callable[[RGB], RGB]) -> None:
        # Drawn twice: into the layer's image with ``ink`` = identity, and into
        # its mask with every colour mapped to 255.
        lay = self.layout
        u = lay.symbol_size
        # The chosen posture, marked while postures are on show.
        if isinstance(state, FsmState):
            shown = assignments(state.substep, self.table)
        else:
            shown = ()
        for b, action in zip(lay.blocks, shown, strict=False):
            if isinstance(action, PreShape) and isinstance(state, FsmState) and \
                    action.posture is state.posture:
                cx, cy = b.symbol_centre
                cv2.rectangle(img, (int(cx - 0.62 * u), int(cy - 0.62 * u)),
                              (int(cx + 0.62 * u), int(cy + 0.62 * u)), ink(ORANGE),
                              max(1, int(4 * lay.scale)), cv2.LINE_AA)
        # The decided block: a green ring (Fig. 4F).
        if trial.phase is TrialPhase.RESULT and trial.decided is not None:
            b = lay.blocks[to_index(trial.decided)]
            ring = int(round(b.radius + 0.1 * u))
            cv2.circle(img, (b.cx, b.cy), ring, ink(GREEN), max(2, int(round(10 * lay.scale))),
                       cv2.LINE_AA)
        # The indicator: substep colour and caption, trial phase.
        if isinstance(state, select.SelectState):
            colour, caption, text_ink = SELECT_INDICATOR[state.screen]
        else:
            colour, caption, text_ink = INDICATOR[state.substep]
        x, y, w, h = lay.indicator
        cv2.rectangle(img, (x, y), (x + w, y + h), ink(colour), -1)
        cv2.rectangle(img, (x, y), (x + w, y + h), ink(BLACK), max(1, int(3 * lay.scale)))
        put_text(img, caption, (x + w / 2, y + 0.28 * h), 0.2 * h, ink(text_ink), ink,
                 outline=False)
        text = trial.caption()
        if text:
            put_text(img, text, (x + w / 2, y + 0.68 * h), 0.32 * h, ink(text_ink), ink,
                     outline=False)
        # Notices (refusals, failures) and link status, lower left.
        mode_status = select.status(state) if isinstance(state, select.SelectState) else None
        lines = [ln for s in (status, mode_status, state.notice) if s for ln in s.splitlines()]
        self._draw_notices(img, lines, ink)

    def _draw_notices(self, img: np.ndarray, lines: list[str], ink: Callable[[RGB], RGB]
                      ) -> None:
        """``lines`` in red at the lower left, the first at the bottom."""
        lay = self.layout
        for k, s in enumerate(lines):
            put_text(img, s, None, 0.028 * lay.height, ink(RED), ink,
                     left=(int(0.02 * lay.width), int(lay.height * (0.96 - 0.045 * k))))

    # -- per frame ---------------------------------------------------------

    def luminance(self, t_flip: float, onset: float) -> np.ndarray:
        """The six blocks' luminance at ``t_flip``, shape ``(n_blocks,)`` in [0, 1]."""
        return block_luminance(self.layout, t_flip, onset)

    def compose(self, t_flip: float, video_frame: np.ndarray | None, state: ModeState,
                trial: TrialView, status: str | None = None) -> np.ndarray:
        """The frame shown at flip time ``t_flip``.

        Parameters
        ----------
        t_flip : float
            The flip (presentation) time on the stimulus clock, s.
        video_frame : np.ndarray or None
            The newest decoded video frame ``(h, w, 3)`` uint8 RGB, any size;
            ``None`` before the first one.  Must not be modified afterwards.
        state : FsmState or SelectState
            The substep FSM's state (substep, posture, notice), or the selection
            mode's (screen, markers, page, notice: its symbols and the marks
            beside the objects in the video).
        trial : TrialView
            Trial onset, phase and decided block.
        status : str, optional
            A link/video status line ("video stale", "executor lost").

        Returns
        -------
        np.ndarray
            ``(H, W, 3)`` uint8 RGB, a new array.
        """
        out = self.background(video_frame, state, trial, status).copy()
        lum = np.full(len(self.layout.blocks), STEADY_LUMINANCE) if trial.steady else \
            self.luminance(t_flip, trial.onset)
        values = luminance_to_value(lum, self.config.display_gamma)
        for b, v in zip(self.layout.blocks, values, strict=True):
            # Opaque, no anti-aliasing: exactly the pixels of b.disc get value v.
            g = int(v)
            cv2.circle(out, (b.cx, b.cy), b.radius, (g, g, g), -1, cv2.LINE_8)
        return out


def put_text(img: np.ndarray, s: str, centre: tuple[float, float] | None, height: float,
             color: RGB, ink: Callable[[RGB], RGB] = lambda c: c, outline: bool = True,
             left: tuple[int, int] | None = None) -> None:
    """Put text of cap height ``height`` px centred on ``centre`` (or from ``left``).

    ``ink`` maps the outline colour (the mask pass maps everything to 255).
    """
    fs = max(0.25, height / 22.0)
    t = max(1, int(round(fs * 1.6)))
    (w, h), _ = cv2.getTextSize(s, FONT, fs, t)
    if left is not None:
        org = left
    else:
        assert centre is not None
        org = (int(round(centre[0] - w / 2)), int(round(centre[1] + h / 2)))
    if outline:
        cv2.putText(img, s, org, FONT, fs, ink(BLACK), t + max(2, int(fs * 2)), cv2.LINE_AA)
    cv2.putText(img, s, org, FONT, fs, color, t, cv2.LINE_AA)
