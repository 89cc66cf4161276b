"""The augmented GUI: flicker blocks composited over the live video, frame-exact.

Modules:

- :mod:`~commander.gui.config` — ``GuiConfig``, ``BlockLayout`` (``configs/blocks.toml``),
  ``RecorderConfig``;
- :mod:`~commander.gui.layout` — block geometry on the canvas, luminance measured from pixels;
- :mod:`~commander.gui.symbols` — command symbols drawn from the FSM's table;
- :mod:`~commander.gui.compositor` — the pure compositor (``Compositor.compose``);
- :mod:`~commander.gui.presenters` — the presenter registry (window, recorder, probe,
  headless), imported lazily;
- :mod:`~commander.gui.runner` — the presentation shell and the scripted demo operator;
- :mod:`~commander.gui.framelog`, :mod:`~commander.gui.flicker` — the frame log and the
  flicker check;
- :mod:`~commander.gui.sources` — video frame sources (test pattern, receiver adapter);
- :mod:`~commander.gui.snapshots`, :mod:`~commander.gui.bench` — stills and benchmark.

Only the light core is imported here; presenters with optional packages
(pygame) load when asked for by name.
"""

from commander.gui.compositor import Compositor, TrialPhase, TrialView, block_luminance
from commander.gui.config import BlockLayout, BlockSpec, GuiConfig, RecorderConfig
from commander.gui.presenters import (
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
