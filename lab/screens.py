"""The substep screens over the robot's own scene, for the README.

``commander/gui/snapshots.py`` draws each substep over the moving test pattern
(the golden images of the tests: the commander alone, deterministic).  A lab
wants to see what an operator sees: the blocks over the robot's camera while
the task goes on.  This runs the whole task once in simulated time as
``bench task`` does (the simulated operator, a virtual subject, the live
decoder and the executor's physics in lockstep, :func:`telegrasp.lab.taskbench.
run_task`), and the first time each substep comes up it renders the robot's
camera from the simulation's visual state (the replica the video encoder
renders, :class:`telegrasp.executor.robot.sim.RobotView`) and composes the
commander's screen over it with the session's own state and trial:

- a substep with blocks: 0.3 s into the first gaze with the robot at rest;
- a substep without (the robot ascends or lets go on its own): 0.5 s after it
  began, the robot moving.

Regenerate (and look at them) with::

    python -m telegrasp.lab.screens docs/img 960 540
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from telegrasp.commander import fsm
from telegrasp.commander.fsm import Substep
from telegrasp.lab import taskbench as tb

#: Into the first gaze of a substep with blocks (the snapshots' flip time), s.
GAZE_AT_S = 0.3
#: Into a substep without blocks, s.
WAITING_AT_S = 0.5


class _AllSeen(Exception):
    """Every substep asked for is captured: the run can stop."""


class SceneScreens:
    """Watches a session (``run_task``'s ``watch``) and captures the screens.

    Parameters
    ----------
    width, height : the screen's size, px
    substeps : the substeps to capture
    """

    def __init__(self, width: int, height: int, substeps: Sequence[Substep]) -> None:
        from telegrasp.commander.gui.compositor import Compositor
        from telegrasp.commander.gui.config import GuiConfig

        self.comp = Compositor(GuiConfig(width=width, height=height))
        self.wanted = tuple(substeps)
        self.images: dict[Substep, np.ndarray] = {}
        self._entered: dict[Substep, float] = {}
        self._view: Any = None
        self._camera: Any = None
        self._capture: Any = None

    def _frame(self, sim: Any) -> np.ndarray:
        """The robot camera's image now, 640 x 480 RGB, from the simulation's state."""
        from telegrasp.executor.video.camera import Camera
        from telegrasp.executor.video.config import CameraConfig

        if self._view is None:
            source = sim.render_source()
            self._view = source.spec.build()
            self._capture = source.capture
            self._camera = Camera(self._view.client_id,
                                  CameraConfig(render_width=640, render_height=480), (640, 480))
        self._view.apply(self._capture())
        return np.asarray(self._camera.render())

    def __call__(self, sess: tb.SimulatedSession) -> None:
        from telegrasp.commander.trials import Phase, trial_view

        state = sess.state
        sub = state.fsm.substep
        self._entered.setdefault(sub, sess.now)
        if sub in self.images or sub not in self.wanted:
            return
        has_blocks = any(not isinstance(a, fsm.Unassigned)
                         for a in fsm.assignments(sub, self.comp.table))
        if has_blocks:
            ready = (state.phase is Phase.GAZE and sess.now - state.onset >= GAZE_AT_S
                     and not sess.sim.state().busy)
        else:
            ready = sess.now - self._entered[sub] >= WAITING_AT_S
        if not ready:
            return
        trial = trial_view(state, sess.now, sess.lc)
        self.images[sub] = self.comp.compose(sess.now, self._frame(sess.sim), state.fsm, trial)
        if all(s in self.images for s in self.wanted):
            raise _AllSeen

    def close(self) -> None:
        if self._view is not None:
            self._view.close()
            self._view = None


def scene_screens(width: int = 960, height: int = 540,
                  substeps: Sequence[Substep] = tuple(Substep), seed: int = 0,
                  subject: int = 0) -> dict[Substep, np.ndarray]:
    """The screens of ``substeps`` over the robot scene, from one run of the whole task
    (placement ``seed``'s first, virtual subject ``subject``, the paper's settings: CCA
    needs no calibration).

    Raises
    ------
    RuntimeError
        When the run ended before every substep asked for came up.
    """
    from telegrasp.shared.scenario import SCENARIO_DIR

    placement = tb.draw_placement(np.random.default_rng(seed))
    setting = tb.default_settings()[0]
    watch = SceneScreens(width, height, substeps)
    try:
        result = tb.run_task("whole", setting, subject, placement, SCENARIO_DIR / "default.toml",
                             None, seed=seed, watch=watch)
    except _AllSeen:
        result = None
    finally:
        watch.close()
    missing = [s.value for s in substeps if s not in watch.images]
    if missing:
        outcome = result.outcome if result is not None else "stopped"
        raise RuntimeError(f"the run ended ({outcome}) before substep(s) "
                           f"{', '.join(missing)} came up")
    return watch.images


def write_scene_screens(out_dir: Path, width: int = 960, height: int = 540,
                        seed: int = 0) -> list[Path]:
    """Write ``out_dir/substep_<name>.png`` for every substep; returns the paths."""
    from telegrasp.commander.gui.snapshots import snapshot_path, write_png

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    images = scene_screens(width, height, seed=seed)
    return [write_png(snapshot_path(out_dir, s), images[s]) for s in Substep]


if __name__ == "__main__":
    import sys

    if len(sys.argv) != 4:
        raise SystemExit("usage: python -m telegrasp.lab.screens OUT_DIR WIDTH HEIGHT")
    for written in write_scene_screens(Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])):
        print(written)
