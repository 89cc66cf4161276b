"""The selection mode's GUI: golden images, the marks beside the objects, the status line.

Regenerate the golden images (after an intended change, and look at every one):

    python -m telegrasp.commander.gui.snapshots --select tests/golden 480 270
    python -m telegrasp.commander.gui.snapshots --select docs/img 960 540
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from telegrasp.commander import fsm
from telegrasp.commander import select as sel
from telegrasp.commander.gui.compositor import Compositor, TrialPhase, TrialView, state_label
from telegrasp.commander.gui.config import GuiConfig
from telegrasp.commander.gui.snapshots import (
    SELECT_SCREENS,
    render_select_snapshot,
    select_snapshot_path,
    select_snapshot_state,
    write_select_snapshots,
)
from telegrasp.commander.gui.symbols import MARK_COLOURS, _badge_place, video_point
from telegrasp.protocol.state import Marker, RobotState

GOLDEN = Path(__file__).parent / "golden"
W, H = 480, 270


def _state(objects, boxes=None, holding=False):
    return sel.observe(sel.initial_state(),
                       RobotState(objects=objects, boxes=boxes, holding=holding)).state


@pytest.mark.parametrize("screen", SELECT_SCREENS)
def test_selection_screen_matches_golden_image(screen):
    path = select_snapshot_path(GOLDEN, screen)
    assert path.exists(), f"missing {path}; see this module's docstring to regenerate"
    want = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    got = render_select_snapshot(screen, W, H)
    assert got.shape == want.shape
    diff = np.abs(got.astype(int) - want.astype(int)).max(axis=2)
    assert (diff > 24).mean() < 0.002, f"{screen}: {(diff > 24).mean():.2%} pixels differ"


def test_selection_screens_differ_from_each_other_and_from_the_substeps():
    from telegrasp.commander.gui.snapshots import render_snapshot

    imgs = {s: render_select_snapshot(s, W, H).astype(int) for s in SELECT_SCREENS}
    imgs["translate"] = render_snapshot(fsm.Substep.TRANSLATE, W, H).astype(int)
    for a in imgs:
        for b in imgs:
            if a != b:
                assert (np.abs(imgs[a] - imgs[b]).max(axis=2) > 24).mean() > 0.002, (a, b)


def _badge_pixel(comp: Compositor, frame_size, marker: Marker):
    """Where the mark's badge centre is drawn on the canvas for ``marker``."""
    size, rect = comp._marker_geometry()
    assert size == frame_size
    x, y = video_point(marker.u, marker.v, size, rect)
    r = max(5.0, 0.2 * comp.layout.symbol_size)
    return x, y, _badge_place(comp.layout, x, y, r)


@pytest.mark.parametrize("fit, w, h, frame", [
    ("letterbox", 480, 270, (640, 480)),   # pillar-boxed: bars left and right
    ("letterbox", 480, 480, (640, 480)),   # letter-boxed: bars top and bottom
    ("stretch", 480, 270, (640, 480)),
    ("letterbox", 640, 360, (320, 240)),   # a smaller stream: pixels scale with it
])
def test_the_mark_sits_at_the_markers_pixel_through_the_video_scaling(fit, w, h, frame):
    comp = Compositor(GuiConfig(width=w, height=h, video_fit=fit))
    fw, fh = frame
    # an object away from every disc, in frame pixels
    m = Marker(7, int(0.1 * fw), int(0.9 * fh), 0, 0)
    state = _state((m,))
    video = np.zeros((fh, fw, 3), np.uint8)
    img = comp.compose(0.0, video, state, TrialView(0.0, TrialPhase.GAZE))
    x, y, (bx, by) = _badge_pixel(comp, frame, m)
    colour = MARK_COLOURS[1]  # the only candidate is on block 1
    # the stem's foot is a dot on the object; the badge is the block's colour
    assert np.abs(img[int(round(y)), int(round(x))].astype(int) - colour).max() < 40
    ring = img[int(round(by)), int(round(bx + 0.7 * max(5.0, 0.2 * comp.layout.symbol_size)))]
    assert np.abs(ring.astype(int) - colour).max() < 40
    # and it moves with the marker: another pixel, another place
    m2 = Marker(7, int(0.9 * fw), int(0.9 * fh), 0, 0)
    img2 = comp.compose(0.0, video, _state((m2,)), TrialView(0.0, TrialPhase.GAZE))
    assert np.abs(img2[int(round(y)), int(round(x))].astype(int) - colour).max() > 60


def test_marks_before_the_first_video_frame_use_the_nominal_frame():
    comp = Compositor(GuiConfig(width=W, height=H))
    m = Marker(1, 64, 430, 0, 0)
    img = comp.compose(0.0, None, _state((m,)), TrialView())
    x, y, _ = _badge_pixel(comp, (640, 480), m)
    assert np.abs(img[int(round(y)), int(round(x))].astype(int) - MARK_COLOURS[1]).max() < 40


def test_a_mark_is_never_covered_by_a_disc():
    comp = Compositor(GuiConfig(width=W, height=H))
    size, rect = comp._marker_geometry()
    r = max(5.0, 0.2 * comp.layout.symbol_size)
    for b in comp.layout.blocks[:4]:
        # an object just beside a diamond disc: its badge goes to the clear side
        x, y = b.cx + b.radius + 0.5 * r, b.cy - b.radius - 0.5 * r
        bx, by = _badge_place(comp.layout, x, y, r)
        assert all(np.hypot(bx - d.cx, by - d.cy) > d.radius + r for d in comp.layout.blocks)


def _status_red(img: np.ndarray) -> float:
    band = img[int(0.8 * img.shape[0]):, : int(0.6 * img.shape[1])].astype(int)
    red = (band[..., 0] > 200) & (band[..., 1] < 130) & (band[..., 2] < 130)
    return float(red.mean())


def test_no_markers_shows_a_clear_status_and_dotted_blocks():
    comp = Compositor(GuiConfig(width=W, height=H))
    black = np.zeros((480, 640, 3), np.uint8)
    none = _state(None)
    assert sel.status(none) == "executor reports no objects: it has no autonomous mode"
    img = comp.compose(0.0, black, none, TrialView(0.0, TrialPhase.GAZE))
    ok = comp.compose(0.0, black, _state((Marker(1, 50, 400, 0, 0),)),
                      TrialView(0.0, TrialPhase.GAZE))
    assert _status_red(img) > 3 * max(_status_red(ok), 1e-4)
    # every block is dotted (unassigned)
    for g in comp.layout.blocks:
        rr = g.radius + 0.12 * comp.layout.symbol_size
        ang = np.linspace(0, 2 * np.pi, 720, endpoint=False)
        ys = np.clip((g.cy + rr * np.sin(ang)).astype(int), 0, H - 1)
        xs = np.clip((g.cx + rr * np.cos(ang)).astype(int), 0, W - 1)
        assert (img[ys, xs].max(axis=1) > 120).mean() > 0.2, g.number


def test_state_label_names_both_modes():
    assert state_label(fsm.initial_state()) == "translate"
    assert state_label(sel.initial_state()) == "select_objects"


def test_write_select_snapshots(tmp_path):
    paths = write_select_snapshots(tmp_path, 320, 180)
    assert [p.name for p in paths] == [f"select_{s}.png" for s in SELECT_SCREENS]
    assert all(cv2.imread(str(p)).shape == (180, 320, 3) for p in paths)
    with pytest.raises(ValueError, match="no selection snapshot"):
        select_snapshot_state("teapot")


def test_caches_never_change_what_is_composed_in_selection_mode():
    cfg = GuiConfig(width=W, height=H)
    cached = Compositor(cfg)
    rng = np.random.default_rng(5)
    clip = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8),
            rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)]
    states = [select_snapshot_state(s)[0] for s in SELECT_SCREENS]
    states.append(sel.decide(states[0], fsm.BlockDecided(5)).state)  # page 2
    states.append(_state(None))
    states.append(fsm.FsmState())  # the substep mode shares the compositor
    for k in range(24):
        state = states[(k * 5) % len(states)]
        video = clip[(k // 4) % 2]
        trial = TrialView(0.0, TrialPhase.RESULT if k % 3 else TrialPhase.GAZE, 2)
        got = cached.compose(k / 64, video, state, trial)
        want = Compositor(cfg).compose(k / 64, video, state, trial)
        np.testing.assert_array_equal(got, want)


def test_discs_keep_their_exact_luminance_over_the_marks():
    """The marks are under the discs: every disc pixel has the formula's value."""
    comp = Compositor(GuiConfig(width=W, height=H))
    state, trial = select_snapshot_state("objects")
    from telegrasp.commander.gui.layout import luminance_to_value
    from telegrasp.commander.gui.snapshots import select_scene_frame

    img = comp.compose(0.37, select_scene_frame(), state, trial)
    want = luminance_to_value(comp.luminance(0.37, trial.onset), comp.config.display_gamma)
    for b, v in zip(comp.layout.blocks, want, strict=True):
        disc = img[b.rows, b.cols][b.disc]
        assert (disc == v).all(), b.number


def test_the_selection_legend_shows_every_screens_indicator_and_the_marks(tmp_path):
    """The README's legend is drawn from the GUI's own colours, so it cannot drift."""
    from telegrasp.commander.gui.snapshots import render_select_legend, write_select_legend
    from telegrasp.commander.gui.symbols import GREEN, ORANGE, SELECT_INDICATOR

    img = render_select_legend(960)
    assert img.shape[1] == 960 and img.dtype == np.uint8
    flat = img.reshape(-1, 3)
    for colour in [bg for bg, _, _ in SELECT_INDICATOR.values()] + [GREEN, ORANGE]:
        assert (flat == np.array(colour, np.uint8)).all(axis=1).sum() > 50, colour
    assert write_select_legend(tmp_path).name == "select_legend.png"
