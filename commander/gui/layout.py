"""Block geometry on the actual canvas, and luminance measured from pixels."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from telegrasp.commander.gui.config import GuiConfig

_SIDE_VECTOR = {"up": (0.0, -1.0), "down": (0.0, 1.0), "left": (-1.0, 0.0), "right": (1.0, 0.0)}


@dataclass(frozen=True)
class BlockGeometry:
    """One block on the canvas, in pixels.

    Attributes
    ----------
    number : int
        Screen number, 1-based.
    cx, cy, radius : int
        Centre and radius, px.
    freq_hz, phase_rad : float
        Flicker frequency and phase at onset.
    rows, cols : slice
        The disc's bounding box in the canvas.
    disc : np.ndarray
        Boolean mask ``(h, w)`` of the disc inside the bounding box.
    probe_rows, probe_cols : slice
        The centre square whose mean value is the block's measured luminance.
    symbol_centre : tuple of int
        Where the command symbol is drawn, px.
    side : str
        Side of the disc the symbol is on.
    """

    number: int
    cx: int
    cy: int
    radius: int
    freq_hz: float
    phase_rad: float
    rows: slice
    cols: slice
    disc: np.ndarray
    probe_rows: slice
    probe_cols: slice
    symbol_centre: tuple[int, int]
    side: str


@dataclass(frozen=True)
class CanvasLayout:
    """The resolved layout: blocks, symbol size and indicator box in px."""

    width: int
    height: int
    scale: float
    symbol_size: int
    indicator: tuple[int, int, int, int]
    blocks: tuple[BlockGeometry, ...]

    @property
    def freqs_hz(self) -> np.ndarray:
        """Flicker frequencies, shape ``(n_blocks,)``."""
        return np.array([b.freq_hz for b in self.blocks])

    @property
    def phases_rad(self) -> np.ndarray:
        """Onset phases, shape ``(n_blocks,)``."""
        return np.array([b.phase_rad for b in self.blocks])


def resolve_layout(config: GuiConfig) -> CanvasLayout:
    """Scale the reference layout of ``config.blocks`` to the configured canvas."""
    lay = config.blocks
    sx = config.width / lay.reference_width
    sy = config.height / lay.reference_height
    scale = min(sx, sy)
    size = max(8, int(round(lay.symbol_size * scale)))
    blocks = []
    for n, spec in enumerate(lay.block, 1):
        cx, cy = int(round(spec.x * sx)), int(round(spec.y * sy))
        r = max(3, int(round(spec.radius * scale)))
        y0, y1 = max(0, cy - r), min(config.height, cy + r + 1)
        x0, x1 = max(0, cx - r), min(config.width, cx + r + 1)
        # The pixels cv2.circle fills for this disc (the compositor draws it so).
        disc_img = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.circle(disc_img, (cx - x0, cy - y0), r, 1, -1, cv2.LINE_8)
        disc = disc_img.astype(bool)
        # Half-side of the probe square, kept inside the disc (corner at r).
        h = max(1, min(int(r * config.measure_fraction), int(r / np.sqrt(2)) - 1))
        dx, dy = _SIDE_VECTOR[spec.symbol_side]
        reach = r + size * 0.22 + size / 2  # clear of the decided-block ring
        blocks.append(
            BlockGeometry(
                number=n,
                cx=cx,
                cy=cy,
                radius=r,
                freq_hz=spec.freq_hz,
                phase_rad=float(np.deg2rad(spec.phase_deg)),
                rows=slice(y0, y1),
                cols=slice(x0, x1),
                disc=disc,
                probe_rows=slice(cy - h, cy + h + 1),
                probe_cols=slice(cx - h, cx + h + 1),
                symbol_centre=(int(round(cx + dx * reach)), int(round(cy + dy * reach))),
                side=spec.symbol_side,
            )
        )
    ix, iy, iw, ih = lay.indicator
    indicator = (int(round(ix * sx)), int(round(iy * sy)), int(round(iw * sx)), int(round(ih * sy)))
    return CanvasLayout(config.width, config.height, scale, size, indicator, tuple(blocks))


def luminance_to_value(luminance: np.ndarray, gamma: float) -> np.ndarray:
    """Pixel values for luminance in [0, 1]: ``round(255 * L^(1/gamma))``, uint8."""
    lum = np.clip(luminance, 0.0, 1.0)
    return np.rint(255.0 * lum ** (1.0 / gamma)).astype(np.uint8)


def measure_luminance(frame: np.ndarray, layout: CanvasLayout, gamma: float = 1.0) -> np.ndarray:
    """Per-block luminance measured from the composited pixels.

    Parameters
    ----------
    frame : np.ndarray
        The presented frame, shape ``(H, W, 3)`` uint8 RGB.
    layout : CanvasLayout
        Where the blocks are.
    gamma : float
        The display gamma the values were written with.

    Returns
    -------
    np.ndarray
        Shape ``(n_blocks,)`` float64 in [0, 1]: the mean over each block's
        centre square of the mean of R, G, B, linearised with ``gamma``.
    """
    if frame.shape[:2] != (layout.height, layout.width):
        raise ValueError(
            f"frame is {frame.shape[1]}x{frame.shape[0]}, layout is {layout.width}x{layout.height}"
        )
    out = np.empty(len(layout.blocks))
    for i, b in enumerate(layout.blocks):
        out[i] = frame[b.probe_rows, b.probe_cols].mean() / 255.0
    return out ** gamma
