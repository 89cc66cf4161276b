"""The augmented GUI: flicker blocks composited over the live video, frame-exact.

Modules:

- :mod:`~telegrasp.commander.gui.config` — ``GuiConfig``, ``BlockLayout`` (``configs/blocks.toml``),
  ``RecorderConfig``;
- :mod:`~telegrasp.commander.gui.layout` — block geometry on the canvas, luminance
  measured from pixels;
- :mod:`~telegrasp.commander.gui.symbols` — command symbols drawn from the FSM's table;
- :mod:`~telegrasp.commander.gui.compositor` — the pure compositor (``Compositor.compose``);
- :mod:`~telegrasp.commander.gui.presenters` — the presenter registry (window, recorder, probe,
  headless), imported lazily;
- :mod:`~telegrasp.commander.gui.runner` — the presentation shell and the scripted demo operator;
- :mod:`~telegrasp.commander.gui.framelog`, :mod:`~telegrasp.commander.gui.flicker` — the
  frame log and the
  flicker check;
- :mod:`~telegrasp.commander.gui.sources` — video frame sources (test pattern, receiver adapter);
- :mod:`~telegrasp.commander.gui.snapshots`, :mod:`~telegrasp.lab.guibench` — stills and benchmark.

Only the light core is imported here; presenters with optional packages
(pygame) load when asked for by name.
"""

from telegrasp.commander.gui.compositor import Compositor, TrialPhase, TrialView, block_luminance
from telegrasp.commander.gui.config import BlockLayout, BlockSpec, GuiConfig, RecorderConfig
from telegrasp.commander.gui.presenters import (
    PRESENTERS,
    Presenter,
    PresenterUnavailable,
    create_presenter,
    presenter_class,
)

__all__ = [
    "PRESENTERS",
    "BlockLayout",
    "BlockSpec",
    "Compositor",
    "GuiConfig",
    "Presenter",
    "PresenterUnavailable",
    "RecorderConfig",
    "TrialPhase",
    "TrialView",
    "block_luminance",
    "create_presenter",
    "presenter_class",
]
