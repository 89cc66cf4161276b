"""The README's substep screens are the commander's screens over the robot's camera."""

from __future__ import annotations

import numpy as np
from telegrasp.commander.fsm import Substep
from telegrasp.commander.gui.snapshots import render_snapshot
from telegrasp.lab.screens import scene_screens


def test_the_translate_screen_is_drawn_over_the_robots_camera() -> None:
    img = scene_screens(480, 270, substeps=(Substep.TRANSLATE,))[Substep.TRANSLATE]
    assert img.shape == (270, 480, 3) and img.dtype == np.uint8
    pattern = render_snapshot(Substep.TRANSLATE, 480, 270)
    # the blocks and symbols are where the golden image has them; the picture behind
    # them is the robot's scene, not the test pattern
    differs = np.abs(img.astype(int) - pattern.astype(int)).sum(axis=-1) > 60
    assert differs.mean() > 0.3
    # the table (brown) fills the lower part of the picture
    lower = img[200:260, 100:380].reshape(-1, 3).astype(int)
    brown = (lower[:, 0] > lower[:, 2] + 15) & (lower[:, 0] > 60)
    assert brown.mean() > 0.3
