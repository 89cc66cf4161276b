"""One still image per substep: the golden images of the tests.

Regenerate with::

    telegrasp gui-snapshots --out tests/golden --width 480 --height 270

(The README's figures are the same screens over the robot's camera during a run of
the task: ``python -m telegrasp.lab.screens docs/img 960 540``.)

Each image shows the substep over a frame of the moving test pattern, the
blocks at the luminance of flip time 0.3 s after onset, and the decided-block
ring with the indicator's result on the substep's first assigned block (the
waiting substeps show no trial).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from telegrasp.commander import fsm, select
from telegrasp.commander.fsm import FsmState, Substep
from telegrasp.commander.gui.compositor import Compositor, TrialPhase, TrialView
from telegrasp.commander.gui.config import GuiConfig
from telegrasp.commander.gui.sources import TestPattern
from telegrasp.protocol.commands import Stop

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


def write_png(path: Path, img: np.ndarray) -> Path:
    """Write RGB ``img`` as a PNG at ``path``; raise :class:`OSError` if it cannot."""
    if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                       [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"cannot write {path}")
    return path


def write_snapshots(out_dir: Path, width: int, height: int) -> list[Path]:
    """Write one PNG per substep into ``out_dir``; returns the paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return [write_png(snapshot_path(out_dir, substep), render_snapshot(substep, width, height))
            for substep in Substep]


# --------------------------------------------------------------------------
# Selection mode (commander/select.py).
#
# Regenerate with::
#
#     python -m telegrasp.commander.gui.snapshots --select tests/golden 480 270
#     python -m telegrasp.commander.gui.snapshots --select docs/img 960 540

#: Objects on the snapshot's table: id, pixel position in the 640x480 frame, table
#: position (mm), colour and size of the drawn object.
_SNAP_OBJECTS: tuple[tuple[int, int, int, int, int, tuple[int, int, int], int], ...] = (
    (1, 250, 175, -50, -50, (215, 50, 50), 18),
    (2, 395, 165, -50, 50, (50, 180, 80), 14),
    (3, 255, 310, 50, -50, (230, 150, 30), 16),
    (4, 385, 305, 50, 50, (200, 30, 30), 15),
    (5, 110, 330, 100, -150, (60, 120, 220), 13),
    (6, 520, 330, 100, 150, (230, 230, 60), 12),
    (7, 190, 430, 200, -100, (180, 90, 200), 14),
)
_SNAP_BOXES: tuple[tuple[int, int, int, int, int, tuple[int, int, int]], ...] = (
    (1, 540, 180, -100, 200, (215, 190, 75)),
    (2, 470, 410, 200, 200, (75, 150, 215)),
    (3, 90, 200, -100, -200, (100, 200, 100)),
)


def select_scene_frame() -> np.ndarray:
    """A still of a table with the snapshot's objects and boxes, ``(480, 640, 3)`` RGB."""
    img = np.zeros((480, 640, 3), np.uint8)
    img[:] = (60, 60, 70)
    cv2.fillPoly(img, [np.array([[40, 90], [600, 90], [640, 480], [0, 480]], np.int32)],
                 (150, 120, 90))
    for _, u, v, _, _, colour in _SNAP_BOXES:
        cv2.rectangle(img, (u - 45, v - 35), (u + 45, v + 35), colour, 6)
    for _, u, v, _, _, colour, r in _SNAP_OBJECTS:
        cv2.circle(img, (u, v), r, colour, -1, cv2.LINE_AA)
        cv2.circle(img, (u - r // 3, v - r // 3), max(2, r // 4), (240, 240, 240), -1)
    return img


def select_snapshot_state(screen: str) -> tuple[select.SelectState, TrialView]:
    """The selection state and trial drawn for the snapshot of ``screen``
    (``objects``: seven candidates over five blocks and "next page";
    ``grasping``: object 2's grasp running, the stop block; ``boxes``: object 2
    held, three boxes)."""
    from telegrasp.protocol.state import Marker, RobotState

    objs = tuple(Marker(i, u, v, x, y) for i, u, v, x, y, _, _ in _SNAP_OBJECTS)
    boxes = tuple(Marker(i, u, v, x, y) for i, u, v, x, y, _ in _SNAP_BOXES)
    s = select.observe(select.initial_state(), RobotState(objects=objs, boxes=boxes)).state
    if screen == "objects":
        return s, TrialView(0.0, TrialPhase.RESULT, 2)
    s = select.decide(s, fsm.BlockDecided(2)).state
    if screen == "grasping":
        return s, TrialView(0.0, TrialPhase.GAZE)
    if screen != "boxes":
        raise ValueError(f"no selection snapshot {screen!r} (objects, grasping, boxes)")
    held = select.observe(s, RobotState(objects=objs[:1] + objs[2:], boxes=boxes,
                                        holding=True)).state
    s = select.on_reply(held, fsm.CommandDone(s.awaiting or Stop(), ok=True)).state
    return s, TrialView(0.0, TrialPhase.RESULT, 2)


SELECT_SCREENS: tuple[str, ...] = ("objects", "grasping", "boxes")


def render_select_snapshot(screen: str, width: int, height: int) -> np.ndarray:
    """The snapshot of selection screen ``screen``, ``(height, width, 3)`` uint8 RGB."""
    comp = Compositor(GuiConfig(width=width, height=height))
    state, trial = select_snapshot_state(screen)
    return comp.compose(SNAPSHOT_T_FLIP, select_scene_frame(), state, trial)


def select_snapshot_path(out_dir: Path, screen: str) -> Path:
    """``out_dir/select_<screen>.png``."""
    return Path(out_dir) / f"select_{screen}.png"


def write_select_snapshots(out_dir: Path, width: int, height: int) -> list[Path]:
    """Write one PNG per selection screen into ``out_dir``; returns the paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return [write_png(select_snapshot_path(out_dir, screen),
                       render_select_snapshot(screen, width, height))
            for screen in SELECT_SCREENS]


#: What each selection screen's indicator says, for the legend.
_SCREEN_MEANING: dict[select.Screen, str] = {
    select.Screen.OBJECTS: "choose the object to grasp",
    select.Screen.GRASPING: "the robot plans, grasps and lifts; stop or go on",
    select.Screen.BOXES: "choose the box for the object in the hand",
    select.Screen.PLACING: "the robot carries the object there and lets go",
    select.Screen.STOPPING: "stop sent: waiting for the motion's end",
}


def render_select_legend(width: int = 960) -> np.ndarray:
    """The selection mode's colours and marks, in the GUI's own colours and with its
    badge-drawing code (the rings' sizes are this legend's), ``(height, width, 3)`` uint8
    RGB: the indicator per screen, the
    decided-block ring, the ring of what the robot works on, a block's badge on its
    stem beside an object, the ring of a candidate on the other page."""
    from telegrasp.commander.gui.symbols import (
        GREEN,
        GREY,
        MARK_COLOURS,
        ORANGE,
        SELECT_INDICATOR,
        WHITE,
        Layer,
        draw_badge,
    )

    scale = width / 960
    row = int(round(46 * scale))
    rows = len(SELECT_INDICATOR) + 4
    height = row * rows + int(round(20 * scale))
    lay = Layer(height, width, scale * 0.5)
    u = 36 * scale  # the swatch column's width unit
    x_text = 4.2 * u
    text_h = 15 * scale

    def caption(k: int, s: str) -> None:
        lay.text(s, (x_text, row * (k + 0.5) + 10 * scale), text_h, WHITE, outline=False,
                 align="left")

    k = 0
    for screen, (bg, label, ink) in SELECT_INDICATOR.items():
        y = row * k + 10 * scale
        lay.rect(0.3 * u, y + 4 * scale, 3.8 * u, y + row - 4 * scale, bg, -1)
        lay.text(label, (2.05 * u, y + row / 2), text_h, ink, outline=False)
        caption(k, f"indicator: {_SCREEN_MEANING[screen]}")
        k += 1
    cx = 2.05 * u
    cy = row * (k + 0.5) + 10 * scale
    lay.circle((cx, cy), 0.45 * u, (90, 90, 90), -1, outline=False)
    lay.circle((cx, cy), 0.55 * u, GREEN, lay.th(10))
    caption(k, "green ring on a block: the decided block, the trial's result")
    k += 1
    cy = row * (k + 0.5) + 10 * scale
    r = 0.3 * u
    lay.circle((cx, cy), 0.5 * r, (200, 30, 30), -1, outline=False)
    lay.circle((cx, cy), 1.6 * r, ORANGE, lay.th(5))
    caption(k, "orange ring in the video: the object or box the robot works on")
    k += 1
    cy = row * (k + 0.5) + 10 * scale
    bx, by = cx + 1.0 * u, cy - 0.2 * u
    lay.circle((cx - 0.6 * u, cy), 0.5 * r, (50, 180, 80), -1, outline=False)
    lay.line((cx - 0.6 * u, cy), (bx, by), MARK_COLOURS[2], lay.th(4))
    lay.circle((cx - 0.6 * u, cy), 0.3 * r, MARK_COLOURS[2], -1)
    draw_badge(lay, (bx, by), 0.42 * u, 2, MARK_COLOURS[2])
    caption(k, "badge on a stem: look at the block with this colour and number to choose it")
    k += 1
    cy = row * (k + 0.5) + 10 * scale
    lay.circle((cx, cy), 0.5 * r, (60, 120, 220), -1, outline=False)
    lay.circle((cx, cy), 0.45 * r, GREY, lay.th(3))
    caption(k, "small grey ring: a candidate on the other page (look at \"next page\")")
    img = lay.rgb
    img[lay.mask == 0] = (40, 40, 46)
    return img


def write_select_legend(out_dir: Path, width: int = 960) -> Path:
    """``out_dir/select_legend.png``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return write_png(out_dir / "select_legend.png", render_select_legend(width))


if __name__ == "__main__":
    import sys

    if len(sys.argv) == 4 and sys.argv[1] == "--legend":
        print(write_select_legend(Path(sys.argv[2]), int(sys.argv[3])))
        raise SystemExit(0)
    if len(sys.argv) != 5 or sys.argv[1] != "--select":
        raise SystemExit(
            "usage: python -m telegrasp.commander.gui.snapshots --select OUT_DIR WIDTH HEIGHT\n"
            "       python -m telegrasp.commander.gui.snapshots --legend OUT_DIR WIDTH"
        )
    for written in write_select_snapshots(Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])):
        print(written)
