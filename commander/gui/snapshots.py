"""One still image per substep: the golden images of the tests and the README's figures.

Regenerate with::

    telegrasp gui-snapshots --out tests/golden --width 480 --height 270
    telegrasp gui-snapshots --out docs/img --width 960 --height 540

Each image shows the substep over a frame of the moving test pattern, the
blocks at the luminance of flip time 0.3 s after onset, and the decided-block
ring with the indicator's result on the substep's first assigned block (the
waiting substeps show no trial).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from commander import fsm
from commander.fsm import FsmState, Substep
from commander.gui.compositor import Compositor, TrialPhase, TrialView
from commander.gui.config import GuiConfig
from commander.gui.sources import TestPattern

SNAPSHOT_T_FLIP = 0.3


def snapshot_scene(substep: Substep, table: fsm.BlockTable = fsm.BLOCK_TABLE
                   ) -> tuple[FsmState, TrialView]:
    """The FSM state and trial drawn for ``substep``'s snapshot."""
    assigned = [b for b, a in zip(fsm.BLOCKS, fsm.assignments(substep, table), strict=True)
                if not isinstance(a, fsm.Unassigned)]
    state = FsmState(substep=substep)
    if not assigned:
        return state, TrialView(0.0, TrialPhase.IDLE)
    return state, TrialView(0.0, TrialPhase.RESULT, assigned[0])


def render_snapshot(substep: Substep, width: int, height: int) -> np.ndarray:
    """The snapshot of ``substep``, ``(height, width, 3)`` uint8 RGB."""
    comp = Compositor(GuiConfig(width=width, height=height))
    video = TestPattern(lambda: 0.0).frame_at(1.0)
    state, trial = snapshot_scene(substep, comp.table)
    return comp.compose(SNAPSHOT_T_FLIP, video, state, trial)


def snapshot_path(out_dir: Path, substep: Substep) -> Path:
    """``out_dir/substep_<name>.png``."""
    return Path(out_dir) / f"substep_{substep.value}.png"


def write_snapshots(out_dir: Path, width: int, height: int) -> list[Path]:
    """Write one PNG per substep into ``out_dir``; returns the paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for substep in Substep:
        img = render_snapshot(substep, width, height)
        path = snapshot_path(out_dir, substep)
        if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_PNG_COMPRESSION, 9]):
            raise OSError(f"cannot write {path}")
        paths.append(path)
    return paths
