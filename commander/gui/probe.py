"""The virtual subject's probe: per-block luminance of each presented frame.

The probe measures the luminance from the pixels of the presented frame (the
same centre squares as the frame log), so the virtual subject sees what a
person would, including any fault of the compositor.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from telegrasp.commander.gui.config import GuiConfig
from telegrasp.commander.gui.layout import measure_luminance, resolve_layout
from telegrasp.commander.gui.presenters import Presenter


class LuminanceSink(Protocol):
    """Anything that watches the blocks (``telegrasp.commander.virtual.VirtualSubject``)."""

    def present(self, t_flip: float, luminance: np.ndarray) -> None:
        """One frame's luminance ``(n_blocks,)`` in [0, 1], on screen from ``t_flip``."""


class ProbePresenter(Presenter):
    """Feeds a :class:`LuminanceSink` with every presented frame.

    Parameters
    ----------
    config : GuiConfig
        The canvas and block layout the frames were composited with.
    subject : LuminanceSink
        Receives ``present(t_flip, luminance)`` per frame.
    """

    name = "probe"

    def __init__(self, config: GuiConfig, subject: LuminanceSink) -> None:
        self.layout = resolve_layout(config)
        self.gamma = config.display_gamma
        self.subject = subject
        self.frames = 0

    def present(self, frame: np.ndarray, t_flip: float, index: int) -> float:
        self.subject.present(t_flip, measure_luminance(frame, self.layout, self.gamma))
        self.frames += 1
        return t_flip
