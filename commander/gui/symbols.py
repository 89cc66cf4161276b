"""Command symbols, drawn with OpenCV primitives from the FSM's block table.

Every symbol is drawn twice: a black outline a little thicker than the shape,
then the shape, so it reads over bright and dark video alike.  A
:class:`Layer` keeps the drawn pixels' mask, so the compositor can lay the
symbols over the video with one masked copy.

Which symbol a block gets is decided by the type of its action in
:data:`telegrasp.commander.fsm.BLOCK_TABLE` (table :data:`_DRAWERS`); nothing here knows
the substeps' assignments.  The selection mode's symbols (candidate badges,
"next page", "stop") and the marks beside the objects in the video come from
:func:`telegrasp.commander.select.assignments` the same way (:func:`select_symbol_layer`).
"""

from __future__ import annotations

from typing import Callable, Final

import cv2
import numpy as np
from telegrasp.commander import fsm, select
from telegrasp.commander.fsm import Substep
from telegrasp.commander.gui.layout import BlockGeometry, CanvasLayout
from telegrasp.protocol.commands import AutoGrasp, AutoPlace, Axis, Posture, Translate

RGB = tuple[int, int, int]

WHITE: Final[RGB] = (255, 255, 255)
BLACK: Final[RGB] = (0, 0, 0)
GREEN: Final[RGB] = (40, 230, 60)
GREY: Final[RGB] = (200, 200, 200)
OBJECT: Final[RGB] = (170, 170, 170)
RED: Final[RGB] = (255, 90, 80)
FORCE: Final[RGB] = (120, 190, 255)
BOX: Final[RGB] = (255, 225, 60)
ORANGE: Final[RGB] = (255, 165, 30)
FONT: Final[int] = cv2.FONT_HERSHEY_DUPLEX

#: Indicator background colour, caption, and caption colour per substep
#: (Kim et al. §2.2: white "2D movement", red "down", blue "grasp", yellow
#: "go to box"; the paper gives no colour for the others).
INDICATOR: Final[dict[Substep, tuple[RGB, str, RGB]]] = {
    Substep.TRANSLATE: ((255, 255, 255), "move", BLACK),
    Substep.POSTURE: ((255, 165, 30), "posture", BLACK),
    Substep.DESCEND: ((215, 35, 35), "down", WHITE),
    Substep.GRIP_FORCE: ((35, 75, 215), "grasp", WHITE),
    Substep.ASCENDING: ((120, 120, 120), "ascend", WHITE),
    Substep.TO_BOX: ((250, 220, 40), "go to box", BLACK),
    Substep.RELEASING: ((250, 240, 170), "release", BLACK),
}

POSTURE_LABEL: Final[dict[Posture, str]] = {
    Posture.THREE_FINGER: "3-finger",
    Posture.PARALLEL: "parallel",
    Posture.PINCH: "pinch",
    Posture.ENVELOPE: "envelope",
}

FORCE_LABEL: Final[dict[int, tuple[str, str]]] = {
    1: ("min", "20%"),
    2: ("mid", "50%"),
    3: ("max", "100%"),
}


def _p(x: float, y: float) -> tuple[int, int]:
    return int(round(x)), int(round(y))


class Layer:
    """An RGB drawing surface with a mask of the pixels drawn.

    Parameters
    ----------
    height, width : int
        Size in px.
    scale : float
        Canvas scale relative to 1920 x 1080; line widths scale with it.
    """

    def __init__(self, height: int, width: int, scale: float) -> None:
        self.rgb = np.zeros((height, width, 3), np.uint8)
        self.mask = np.zeros((height, width), np.uint8)
        self.scale = scale
        self.outline = max(1, int(round(3 * scale)))

    def th(self, base: float) -> int:
        """A line thickness of ``base`` px at 1080p, scaled, at least 1."""
        return max(1, int(round(base * self.scale)))

    def _both(self, draw: Callable[[np.ndarray, RGB, int], object], color: RGB, thickness: int,
              outline: bool = True) -> None:
        """Draw with ``draw(img, colour, thickness)`` into mask and image, outlined."""
        layers: list[tuple[int, RGB]] = []  # (thickness, colour) for the image, in order
        if outline:
            if thickness < 0:  # filled: the black edge is a ring around the shape
                layers += [(-1, BLACK), (2 * self.outline, BLACK)]
            else:
                layers.append((thickness + 2 * self.outline, BLACK))
        layers.append((thickness, color))
        for t, c in layers:
            draw(self.rgb, c, t)
            draw(self.mask, (255, 255, 255), t)

    def line(self, p0: tuple[float, float], p1: tuple[float, float], color: RGB,
             thickness: int) -> None:
        a, b = _p(*p0), _p(*p1)
        self._both(lambda img, c, t: cv2.line(img, a, b, c, t, cv2.LINE_AA), color, thickness)

    def circle(self, centre: tuple[float, float], radius: float, color: RGB, thickness: int,
               outline: bool = True) -> None:
        c0, r = _p(*centre), max(1, int(round(radius)))
        self._both(lambda img, c, t: cv2.circle(img, c0, r, c, t, cv2.LINE_AA), color, thickness,
                   outline)

    def arc(self, centre: tuple[float, float], radius: float, a0: float, a1: float, color: RGB,
            thickness: int) -> None:
        c0, r = _p(*centre), max(1, int(round(radius)))
        self._both(
            lambda img, c, t: cv2.ellipse(img, c0, (r, r), 0, a0, a1, c, t, cv2.LINE_AA),
            color, thickness,
        )

    def polygon(self, pts: list[tuple[float, float]], color: RGB, filled: bool = True,
                thickness: int = 1) -> None:
        arr = np.array([_p(*q) for q in pts], np.int32).reshape(-1, 1, 2)
        if filled:
            def fill(img: np.ndarray, c: RGB, t: int) -> None:
                if t < 0:
                    cv2.fillPoly(img, [arr], c, cv2.LINE_AA)
                else:
                    cv2.polylines(img, [arr], True, c, t, cv2.LINE_AA)
            self._both(fill, color, -1)
        else:
            self._both(lambda img, c, t: cv2.polylines(img, [arr], False, c, t, cv2.LINE_AA),
                       color, thickness)

    def rect(self, x0: float, y0: float, x1: float, y1: float, color: RGB, thickness: int) -> None:
        a, b = _p(x0, y0), _p(x1, y1)
        self._both(lambda img, c, t: cv2.rectangle(img, a, b, c, t, cv2.LINE_AA), color, thickness)

    def text(self, s: str, centre: tuple[float, float], height: float, color: RGB,
             outline: bool = True, align: str = "centre") -> None:
        """Draw ``s`` with a cap height of about ``height`` px, centred on ``centre``
        (``align="left"``: starting at ``centre``'s x)."""
        fs = max(0.25, height / 22.0)
        t = max(1, int(round(fs * 1.6)))
        (w, h), _ = cv2.getTextSize(s, FONT, fs, t)
        x0 = centre[0] if align == "left" else centre[0] - w / 2
        org = _p(x0, centre[1] + h / 2)
        self._both(lambda img, c, th: cv2.putText(img, s, org, FONT, fs, c, th, cv2.LINE_AA),
                   color, t, outline)

    def arrow(self, tail: tuple[float, float], head: tuple[float, float], color: RGB,
              thickness: int) -> None:
        """A straight arrow with a filled triangular head."""
        (x0, y0), (x1, y1) = tail, head
        d = np.hypot(x1 - x0, y1 - y0)
        ux, uy = (x1 - x0) / d, (y1 - y0) / d
        hl = min(d * 0.45, thickness * 3.2 + 6 * self.scale)
        hw = hl * 0.75
        bx, by = x1 - ux * hl, y1 - uy * hl
        self.line(tail, (bx + ux, by + uy), color, thickness)
        self.polygon([(x1, y1), (bx - uy * hw, by + ux * hw), (bx + uy * hw, by - ux * hw)], color)


# --------------------------------------------------------------------------
# One drawer per action type.


def _slot(b: BlockGeometry, size: int) -> tuple[float, float, float]:
    cx, cy = b.symbol_centre
    return float(cx), float(cy), size / 2.0


def _label_at(b: BlockGeometry, size: int, dx: float) -> tuple[tuple[float, float], str]:
    """Where a caption goes for an arrow along x (``dx != 0``) or y: beside it."""
    cx, cy, u = _slot(b, size)
    if abs(dx) > 0:  # horizontal arrow: caption centred below it
        return (cx, cy + 0.75 * u), "centre"
    return (cx + 0.35 * u, cy), "left"  # vertical arrow: caption starts right of it


def draw_translate(layer: Layer, b: BlockGeometry, size: int, action: fsm.Send) -> None:
    """An arrow in the move's screen direction, with the step in cm beside it."""
    cmd = action.command
    if cmd.axis is Axis.Z:
        draw_descend(layer, b, size, cmd)
        return
    dx, dy = fsm.SCREEN_VECTOR[action.direction]
    cx, cy, u = _slot(b, size)
    color = WHITE if abs(cmd.mm) <= fsm.APPROACH_STEP_MM else BOX
    L = 0.8 * u
    layer.arrow((cx - dx * L, cy - dy * L), (cx + dx * L, cy + dy * L), color, layer.th(9))
    at, align = _label_at(b, size, dx)
    layer.text(f"{abs(cmd.mm) // 10} cm", at, 0.5 * u, color, align=align)


def draw_descend(layer: Layer, b: BlockGeometry, size: int, cmd: Translate) -> None:
    """A downward arrow onto a ground line, captioned with the step."""
    cx, cy, u = _slot(b, size)
    top, bottom = cy - 0.9 * u, cy + 0.45 * u
    layer.arrow((cx, top), (cx, bottom), RED, layer.th(12))
    layer.line((cx - 0.6 * u, bottom + 0.14 * u), (cx + 0.6 * u, bottom + 0.14 * u), RED,
               layer.th(6))
    layer.text(f"down {abs(cmd.mm) // 10} cm", (cx, cy + 0.95 * u), 0.36 * u, RED)


def draw_goto(layer: Layer, b: BlockGeometry, size: int, action: fsm.Goto) -> None:
    """``>>`` "Next step" or ``<<`` "Previous step"."""
    cx, cy, u = _slot(b, size)
    nxt = action.label == "next"
    w = 0.35 * u
    for k in (-1, 1):  # a double chevron
        x = cx + k * 0.3 * u
        tip = x + (w if nxt else -w) / 2
        tail = x - (w if nxt else -w) / 2
        layer.polygon([(tail, cy - 0.75 * u), (tip, cy - 0.4 * u), (tail, cy - 0.05 * u)],
                      WHITE, filled=False, thickness=layer.th(8))
    layer.text("Next" if nxt else "Previous", (cx, cy + 0.3 * u), 0.42 * u, WHITE)
    layer.text("step", (cx, cy + 0.8 * u), 0.42 * u, WHITE)


def _finger(layer: Layer, p0: tuple[float, float], p1: tuple[float, float], u: float) -> None:
    layer.line(p0, p1, WHITE, layer.th(11))


def draw_posture(layer: Layer, b: BlockGeometry, size: int, action: fsm.PreShape) -> None:
    """A pictogram of the posture (Kim et al. Fig. 6) over its name."""
    cx, cy0, u = _slot(b, size)
    cy = cy0 - 0.2 * u  # pictogram in the upper part, the name below
    s = 0.75 * u
    posture = action.posture
    if posture is Posture.THREE_FINGER:
        # Three fingers pointing at the centre of a small object.
        layer.circle((cx, cy), 0.22 * s, OBJECT, -1)
        for ang in (-90.0, 30.0, 150.0):
            a = np.deg2rad(ang)
            ca, sa = np.cos(a), np.sin(a)
            _finger(layer, (cx + ca * 0.95 * s, cy + sa * 0.95 * s),
                    (cx + ca * 0.4 * s, cy + sa * 0.4 * s), u)
    elif posture is Posture.PARALLEL:
        # Flat parallel pads on both sides of a cube.
        layer.rect(cx - 0.3 * s, cy - 0.3 * s, cx + 0.3 * s, cy + 0.3 * s, OBJECT, -1)
        for k in (-1, 1):
            x = cx + k * 0.5 * s
            layer.line((x, cy - 0.6 * s), (x, cy + 0.6 * s), WHITE, layer.th(11))
            layer.line((x, cy - 0.6 * s), (x + k * 0.35 * s, cy - 0.9 * s), WHITE, layer.th(11))
    elif posture is Posture.PINCH:
        # Two fingertips meeting on a tiny object.
        layer.circle((cx, cy + 0.45 * s), 0.12 * s, OBJECT, -1)
        for k in (-1, 1):
            _finger(layer, (cx + k * 0.75 * s, cy - 0.8 * s), (cx + k * 0.2 * s, cy + 0.35 * s), u)
    else:
        # Curled fingers wrapping a cylinder.
        layer.circle((cx, cy + 0.05 * s), 0.42 * s, OBJECT, -1)
        r = 0.62 * s
        layer.arc((cx, cy + 0.05 * s), r, 110, 250, WHITE, layer.th(10))
        layer.arc((cx, cy + 0.05 * s), r, -70, 70, WHITE, layer.th(10))
        layer.line((cx - r, cy - 0.9 * s), (cx + r, cy - 0.9 * s), WHITE, layer.th(10))
    layer.text(POSTURE_LABEL[posture], (cx, cy0 + 0.82 * u), 0.36 * u, WHITE)


def draw_grasp_level(layer: Layer, b: BlockGeometry, size: int, action: fsm.GraspAt) -> None:
    """The grip level as bars of rising height with its name and percentage."""
    cx, cy, u = _slot(b, size)
    name, pct = FORCE_LABEL[action.level]
    bw = 0.22 * u
    for k in range(3):
        x0 = cx - 0.45 * u + k * 0.33 * u
        h = (0.3 + 0.25 * k) * u
        top = cy - 0.05 * u - h
        if k < action.level:
            layer.rect(x0, top, x0 + bw, cy - 0.05 * u, FORCE, -1)
        else:
            layer.rect(x0, top, x0 + bw, cy - 0.05 * u, FORCE, layer.th(2))
    layer.text(f"{name} {pct}", (cx, cy + 0.45 * u), 0.36 * u, FORCE)


def draw_release(layer: Layer, b: BlockGeometry, size: int, action: fsm.ReleaseHeld) -> None:
    """An object dropping into an open box."""
    cx, cy, u = _slot(b, size)
    layer.polygon([(cx - 0.65 * u, cy - 0.1 * u), (cx - 0.65 * u, cy + 0.5 * u),
                   (cx + 0.65 * u, cy + 0.5 * u), (cx + 0.65 * u, cy - 0.1 * u)],
                  BOX, filled=False, thickness=layer.th(7))
    layer.circle((cx, cy - 0.8 * u), 0.16 * u, OBJECT, -1)
    layer.arrow((cx, cy - 0.6 * u), (cx, cy + 0.3 * u), BOX, layer.th(8))
    layer.text("release", (cx, cy + 0.88 * u), 0.36 * u, BOX)


def draw_unassigned(layer: Layer, b: BlockGeometry, size: int, action: fsm.Unassigned) -> None:
    """A dotted ring around the disc: this block does nothing here."""
    r = b.radius + 0.12 * size
    n = 28
    dot = max(1.5, 0.035 * size)
    for k in range(n):
        a = 2 * np.pi * k / n
        layer.circle((b.cx + r * np.cos(a), b.cy + r * np.sin(a)), dot, GREY, -1)


_DRAWERS: Final[dict[type, Callable[..., None]]] = {
    fsm.Send: draw_translate,
    fsm.Goto: draw_goto,
    fsm.PreShape: draw_posture,
    fsm.GraspAt: draw_grasp_level,
    fsm.ReleaseHeld: draw_release,
    fsm.Unassigned: draw_unassigned,
}


def draw_force_arrow(layer: Layer, layout: CanvasLayout) -> None:
    """The clockwise arrow in the middle of the four grip-force blocks.

    It starts at the tail (minimum force) and thickens toward the head
    (maximum), passing the two moderate blocks, in the order of
    :data:`telegrasp.commander.fsm.BLOCK_TABLE`'s grip levels.
    """
    ring = [b for b in layout.blocks[:4]]
    cx = float(np.mean([b.cx for b in ring]))
    cy = float(np.mean([b.cy for b in ring]))
    dist = float(np.mean([np.hypot(b.cx - cx, b.cy - cy) for b in ring]))
    radius = 0.5 * (dist - ring[0].radius) + 0.15 * dist
    start, end = 180.0, 430.0  # screen angles, clockwise: left, top, right, to bottom
    n = 10
    for k in range(n):
        a0 = start + (end - start) * k / n
        a1 = start + (end - start) * (k + 1) / n + 1
        layer.arc((cx, cy), radius, a0, a1, FORCE, layer.th(5 + 1.6 * k))
    # Arrowhead at the end, pointing along the clockwise tangent.
    a = np.deg2rad(end)
    px, py = cx + radius * np.cos(a), cy + radius * np.sin(a)
    tx, ty = -np.sin(a), np.cos(a)  # clockwise tangent in screen coordinates
    hl, hw = 0.45 * radius, 0.3 * radius
    nx, ny = np.cos(a), np.sin(a)
    layer.polygon([(px + tx * hl, py + ty * hl), (px + nx * hw, py + ny * hw),
                   (px - nx * hw, py - ny * hw)], FORCE)
    layer.text("force", (cx, cy), 0.22 * radius, FORCE)


def symbol_layer(substep: Substep, layout: CanvasLayout,
                 table: fsm.BlockTable = fsm.BLOCK_TABLE) -> Layer:
    """Every static symbol of ``substep``: command symbols, block numbers, dotted rings."""
    layer = Layer(layout.height, layout.width, layout.scale)
    actions = fsm.assignments(substep, table)
    for b, action in zip(layout.blocks, actions, strict=True):
        _DRAWERS[type(action)](layer, b, layout.symbol_size, action)
        # The block's number, at its upper-left, so "3" on the indicator is findable.
        off = b.radius * 0.92 + 0.1 * layout.symbol_size
        layer.text(str(b.number), (b.cx - off, b.cy - off), 0.2 * layout.symbol_size, GREY)
    if any(isinstance(a, fsm.GraspAt) for a in actions):
        draw_force_arrow(layer, layout)
    return layer


# --------------------------------------------------------------------------
# Selection mode (commander/select.py): candidate badges, next page, stop, and the
# selection marks drawn beside the objects in the video.

#: Each block's mark colour: the badge beside the block and the mark beside the
#: object in the video share it (and the block's number), so the two are found
#: together.  No green (the decided-block ring) and no grey (empty slots).
MARK_COLOURS: Final[dict[int, RGB]] = {
    1: (0, 200, 255),
    2: (235, 70, 235),
    3: (255, 220, 0),
    4: (255, 130, 20),
    5: (140, 120, 255),
    6: (255, 110, 150),
}

#: Indicator background colour, caption, and caption colour per selection screen.
SELECT_INDICATOR: Final[dict[select.Screen, tuple[RGB, str, RGB]]] = {
    select.Screen.OBJECTS: ((255, 255, 255), "object", BLACK),
    select.Screen.GRASPING: ((35, 75, 215), "grasping", WHITE),
    select.Screen.BOXES: ((250, 220, 40), "box", BLACK),
    select.Screen.PLACING: ((250, 240, 170), "placing", BLACK),
    select.Screen.STOPPING: ((215, 35, 35), "stopping", WHITE),
}


def draw_badge(layer: Layer, centre: tuple[float, float], radius: float, number: int,
               color: RGB) -> None:
    """A filled disc in ``color`` with ``number`` on it: a block's selection mark."""
    layer.circle(centre, radius, color, -1)
    layer.text(str(number), centre, 1.1 * radius, BLACK, outline=False)


def draw_pick_object(layer: Layer, b: BlockGeometry, size: int,
                     action: select.PickObject) -> None:
    """The block's badge over "object <id>": look here to grasp the object marked so."""
    cx, cy, u = _slot(b, size)
    draw_badge(layer, (cx, cy - 0.2 * u), 0.42 * u, b.number, MARK_COLOURS[b.number])
    layer.text(f"object {action.marker.id}", (cx, cy + 0.62 * u), 0.36 * u, WHITE)


def draw_pick_box(layer: Layer, b: BlockGeometry, size: int, action: select.PickBox) -> None:
    """An open box in the block's colour with the badge in it, over "box <id>"."""
    cx, cy, u = _slot(b, size)
    colour = MARK_COLOURS[b.number]
    layer.polygon([(cx - 0.7 * u, cy - 0.55 * u), (cx - 0.7 * u, cy + 0.25 * u),
                   (cx + 0.7 * u, cy + 0.25 * u), (cx + 0.7 * u, cy - 0.55 * u)],
                  colour, filled=False, thickness=layer.th(7))
    draw_badge(layer, (cx, cy - 0.2 * u), 0.3 * u, b.number, colour)
    layer.text(f"box {action.marker.id}", (cx, cy + 0.7 * u), 0.36 * u, WHITE)


def draw_next_page(layer: Layer, b: BlockGeometry, size: int, action: select.NextPage,
                   page: tuple[int, int] = (1, 1)) -> None:
    """``>>`` over "page k/n": show the other candidates."""
    cx, cy, u = _slot(b, size)
    w = 0.35 * u
    for k in (-1, 1):
        x = cx + k * 0.3 * u
        layer.polygon([(x - w / 2, cy - 0.75 * u), (x + w / 2, cy - 0.4 * u),
                       (x - w / 2, cy - 0.05 * u)], WHITE, filled=False, thickness=layer.th(8))
    layer.text("Next", (cx, cy + 0.3 * u), 0.42 * u, WHITE)
    layer.text(f"page {page[0]}/{page[1]}", (cx, cy + 0.8 * u), 0.36 * u, WHITE)


def draw_stop(layer: Layer, b: BlockGeometry, size: int, action: select.StopMotion) -> None:
    """A red octagon with STOP: halt the robot's own motion (``[S]``)."""
    cx, cy, u = _slot(b, size)
    r = 0.6 * u
    pts = [(cx + r * np.cos(np.deg2rad(22.5 + 45 * k)), cy - 0.1 * u + r * np.sin(
        np.deg2rad(22.5 + 45 * k))) for k in range(8)]
    layer.polygon(pts, RED)
    layer.text("STOP", (cx, cy - 0.1 * u), 0.3 * u, WHITE, outline=False)
    layer.text("stop [S]", (cx, cy + 0.8 * u), 0.32 * u, RED)


def draw_go_on(layer: Layer, b: BlockGeometry, size: int, action: select.GoOn) -> None:
    """A "play" triangle over "go on": let the robot's own motion continue."""
    cx, cy, u = _slot(b, size)
    layer.polygon([(cx - 0.35 * u, cy - 0.75 * u), (cx + 0.45 * u, cy - 0.3 * u),
                   (cx - 0.35 * u, cy + 0.15 * u)], GREEN)
    layer.text("go on", (cx, cy + 0.6 * u), 0.36 * u, GREEN)


_DRAWERS.update({
    select.PickObject: draw_pick_object,
    select.PickBox: draw_pick_box,
    select.StopMotion: draw_stop,
    select.GoOn: draw_go_on,
})


def video_point(u: float, v: float, frame_size: tuple[int, int],
                rect: tuple[int, int, int, int]) -> tuple[float, float]:
    """Canvas position of pixel ``(u, v)`` of a ``frame_size`` = (w, h) video frame
    shown in ``rect`` = (x0, y0, w, h) of the canvas."""
    fw, fh = frame_size
    x0, y0, tw, th = rect
    return x0 + (u + 0.5) * tw / fw, y0 + (v + 0.5) * th / fh


def _badge_place(layout: CanvasLayout, x: float, y: float, r: float) -> tuple[float, float]:
    """Where the badge of an object at ``(x, y)`` goes: the first of up-right, up-left,
    down-right, down-left whose badge clears every disc (up-right when none does)."""
    options = [(x + sx * 1.3 * r, y + sy * 1.9 * r) for sx, sy in
               ((1, -1), (-1, -1), (1, 1), (-1, 1))]
    for bx, by in options:
        if all(np.hypot(bx - b.cx, by - b.cy) > b.radius + 1.3 * r for b in layout.blocks):
            return bx, by
    return options[0]


def draw_selection_marks(layer: Layer, layout: CanvasLayout, state: select.SelectState,
                         frame_size: tuple[int, int], rect: tuple[int, int, int, int]) -> None:
    """A mark beside every candidate in the video, at its ``(u, v)`` through the video's
    scaling: the badge (colour and number) of the block that selects it, on a short
    stem from the object; candidates on another page get a small grey ring.  While
    the robot works on one (grasping, placing, stopping) it is ringed in orange."""
    markers = (state.boxes if select.shows_boxes(state) else state.objects) or ()
    blocks = {a.marker.id: b for b, a in zip(fsm.BLOCKS, select.assignments(state), strict=True)
              if isinstance(a, (select.PickObject, select.PickBox))}
    target = state.awaiting.obj if isinstance(state.awaiting, AutoGrasp) else \
        state.awaiting.box if isinstance(state.awaiting, AutoPlace) else None
    u = layout.symbol_size
    r = max(5.0, 0.2 * u)
    choosing = state.screen in (select.Screen.OBJECTS, select.Screen.BOXES)
    for m in markers:
        if not choosing and m.id != target:
            continue  # while the robot works, only what it works on is marked
        x, y = video_point(m.u, m.v, frame_size, rect)
        if not (rect[0] <= x <= rect[0] + rect[2] and rect[1] <= y <= rect[1] + rect[3]):
            continue  # outside the picture: nothing to point at
        if m.id == target:
            layer.circle((x, y), 1.6 * r, ORANGE, layer.th(5))
        block = blocks.get(m.id)
        if block is None:
            layer.circle((x, y), 0.45 * r, GREY, layer.th(3))
            continue
        # the badge sits beside the object on a stem, up and to the right unless a
        # block's disc (drawn over everything) would cover it there
        bx, by = _badge_place(layout, x, y, r)
        layer.line((x, y), (bx, by), MARK_COLOURS[block], layer.th(4))
        layer.circle((x, y), 0.3 * r, MARK_COLOURS[block], -1)
        draw_badge(layer, (bx, by), r, block, MARK_COLOURS[block])


def select_symbol_layer(state: select.SelectState, layout: CanvasLayout,
                        frame_size: tuple[int, int] | None,
                        rect: tuple[int, int, int, int] | None) -> Layer:
    """Every static symbol of a selection screen: badges, next page, stop, dotted rings,
    block numbers, and the selection marks in the video (when it is shown)."""
    layer = Layer(layout.height, layout.width, layout.scale)
    actions = select.assignments(state)
    slots = select.page_slots_of(state)
    page = (state.page + 1, select.page_count(slots))
    for b, action in zip(layout.blocks, actions, strict=True):
        if isinstance(action, select.NextPage):
            draw_next_page(layer, b, layout.symbol_size, action, page)
        else:
            _DRAWERS[type(action)](layer, b, layout.symbol_size, action)
        off = b.radius * 0.92 + 0.1 * layout.symbol_size
        layer.text(str(b.number), (b.cx - off, b.cy - off), 0.2 * layout.symbol_size, GREY)
    if frame_size is not None and rect is not None:
        draw_selection_marks(layer, layout, state, frame_size, rect)
    return layer
