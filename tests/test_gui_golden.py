"""Golden image per substep: the rendered GUI must match tests/golden/substep_<name>.png.

Regenerate (after an intended change, and look at every image):

    telegrasp gui-snapshots --out tests/golden --width 480 --height 270

(the README's figures are the screens over the robot's camera: lab/screens.py).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from telegrasp.commander import fsm
from telegrasp.commander.fsm import Substep
from telegrasp.commander.gui.compositor import Compositor, TrialPhase, TrialView
from telegrasp.commander.gui.config import GuiConfig
from telegrasp.commander.gui.snapshots import render_snapshot, snapshot_path, write_snapshots

GOLDEN = Path(__file__).parent / "golden"
W, H = 480, 270


@pytest.mark.parametrize("substep", list(Substep), ids=lambda s: s.value)
def test_substep_matches_golden_image(substep: Substep) -> None:
    path = snapshot_path(GOLDEN, substep)
    assert path.exists(), f"missing {path}; see this module's docstring to regenerate"
    want = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    got = render_snapshot(substep, W, H)
    assert got.shape == want.shape
    diff = np.abs(got.astype(int) - want.astype(int)).max(axis=2)
    # Anti-aliased edges may move by a level across OpenCV builds; shapes may not.
    assert (diff > 24).mean() < 0.002, f"{substep.value}: {(diff > 24).mean():.2%} pixels differ"


def test_substeps_look_different_from_each_other() -> None:
    """The golden comparison can fail: every substep's image is distinct."""
    imgs = {s: render_snapshot(s, W, H).astype(int) for s in Substep}
    for a in Substep:
        for b in Substep:
            if a is not b:
                assert (np.abs(imgs[a] - imgs[b]).max(axis=2) > 24).mean() > 0.002, (a, b)


def test_decided_ring_indicator_and_dotted_blocks_are_drawn() -> None:
    comp = Compositor(GuiConfig(width=W, height=H))
    black = np.zeros((480, 640, 3), np.uint8)
    state = fsm.FsmState(substep=Substep.DESCEND)
    plain = comp.compose(0.0, black, state, TrialView(0.0, TrialPhase.GAZE))
    ringed = comp.compose(0.0, black, state, TrialView(0.0, TrialPhase.RESULT, 5))
    b = comp.layout.blocks[4]
    r = int(b.radius + 0.1 * comp.layout.symbol_size)
    y, x = b.cy, b.cx + r
    assert tuple(ringed[y, x]) != tuple(plain[y, x])
    assert ringed[y, x, 1] > 150 and ringed[y, x, 0] < 120  # green
    # The indicator's colour is the substep's (red for descend).
    ix, iy, iw, ih = comp.layout.indicator
    corner = ringed[iy + 3, ix + 3]
    assert corner[0] > 150 and corner[1] < 80
    # Unassigned blocks (1, 2, 4 in descend) get a dotted ring, assigned ones do not.
    for blk, dotted in ((1, True), (2, True), (3, False), (4, True), (5, False)):
        g = comp.layout.blocks[blk - 1]
        rr = g.radius + 0.12 * comp.layout.symbol_size
        ang = np.linspace(0, 2 * np.pi, 720, endpoint=False)
        ys = np.clip((g.cy + rr * np.sin(ang)).astype(int), 0, H - 1)
        xs = np.clip((g.cx + rr * np.cos(ang)).astype(int), 0, W - 1)
        lit = (plain[ys, xs].max(axis=1) > 120).mean()
        assert (lit > 0.2) == dotted, (blk, lit)


def test_snapshot_command_writes_every_substep(tmp_path: Path) -> None:
    paths = write_snapshots(tmp_path, 320, 180)
    assert sorted(p.name for p in paths) == sorted(f"substep_{s.value}.png" for s in Substep)
    assert all(cv2.imread(str(p)).shape == (180, 320, 3) for p in paths)


def test_caches_never_change_what_is_composed() -> None:
    """Many scenes over a changing video, compared with a fresh compositor each time."""
    cfg = GuiConfig(width=W, height=H)
    cached = Compositor(cfg)
    rng = np.random.default_rng(4)
    clip = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(3)]
    scenes = [(fsm.FsmState(substep=s, notice=n), TrialView(0.0, p, d))
              for s in (Substep.TRANSLATE, Substep.POSTURE, Substep.TO_BOX)
              for n in (None, "refused")
              for p, d in ((TrialPhase.GAZE, None), (TrialPhase.RESULT, 2))]
    for k in range(40):
        state, trial = scenes[(k * 7) % len(scenes)]
        video = clip[(k // 3) % 3]
        got = cached.compose(k / 64, video, state, trial)
        want = Compositor(cfg).compose(k / 64, video, state, trial)
        np.testing.assert_array_equal(got, want)
