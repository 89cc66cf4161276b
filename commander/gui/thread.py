"""Run the presentation loop in its own thread, fed with scenes from elsewhere.

The commander's event loop (decoder, FSM, protocol client) and the display
loop run at different rates; :class:`GuiThread` keeps them apart.  The loop
owns the runner; other threads only hand over a new :class:`Scene` (under a
lock: taking the handed-over scene and clearing the slot must be one step, or
a scene set in between is lost), or a function of the flip time that builds
it, so a trial's onset is exactly the flip time of its first frame.  A scene
may wait for a flip time (``not_before``): the calibration session schedules
its cue and onset frames so, on the display's own grid.
"""

from __future__ import annotations

import logging
import threading
from typing import Callable

from telegrasp.commander.gui.runner import GuiRunner, PresentedFrame, Scene
from telegrasp.commander.gui.sources import FrameSource

log = logging.getLogger(__name__)


class GuiThread:
    """The display loop in a thread.

    Parameters
    ----------
    runner : GuiRunner
        With a pacing presenter (window or headless vsync); without one the
        loop would run as fast as it can.
    scene : Scene
        What to show until :meth:`set_scene` is called.
    source : FrameSource, optional
        The video.
    on_frame : callable, optional
        Called on the display thread with every :class:`PresentedFrame`
        (keep it quick).
    """

    def __init__(self, runner: GuiRunner, scene: Scene, source: FrameSource | None = None,
                 on_frame: Callable[[PresentedFrame], None] | None = None) -> None:
        if runner.pacing is None:
            raise ValueError("GuiThread needs a pacing presenter (window or headless)")
        self.runner = runner
        self._scene = scene
        self._pending: Scene | Callable[[float], Scene] | None = None
        self._not_before: float | None = None
        self._pending_lock = threading.Lock()
        self._source = source
        self._on_frame = on_frame
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gui-display", daemon=False)
        self.error: BaseException | None = None

    def set_scene(self, scene: Scene | Callable[[float], Scene],
                  not_before: float | None = None) -> None:
        """Show ``scene`` from the next frame on (any thread).

        Pass a callable to start a trial: the display thread calls it with the
        flip time of the first frame that will show it, so that frame is the
        trial's onset exactly (``lambda t: Scene(state, TrialView(t, ONSET))``;
        record ``t`` there as the onset marker).

        With ``not_before`` (flip clock, s) the scene waits for the first frame
        planned for that time or later (within half a refresh period: the frame
        nearest to it); a scene set meanwhile replaces it.
        """
        with self._pending_lock:
            self._pending = scene
            self._not_before = not_before

    @property
    def next_flip(self) -> float:
        """The next flip on the display's grid, s (the frame may be composed for a
        later one when the loop was held up: :meth:`GuiRunner.plan`)."""
        return self.runner.next_flip

    def start(self) -> None:
        """Start presenting."""
        self._thread.start()

    def _run(self) -> None:
        pacing = self.runner.pacing
        assert pacing is not None
        if self.runner.compositor.config.raise_priority:
            from telegrasp.shared.priority import raise_priority

            raise_priority("display")
        try:
            while not self._stop.is_set() and not pacing.closed:
                with self._pending_lock:
                    pending = self._pending
                    if pending is not None and self._not_before is not None and \
                            self.runner.plan() < self._not_before - 0.5 * self.runner.period:
                        pending = None  # its time has not come
                    elif pending is not None:
                        self._pending = self._not_before = None
                if pending is not None:
                    # The flip the frame will really be composed for: a trial's onset
                    # is the first frame shown, even when the loop was held up.
                    self._scene = pending(self.runner.plan()) if callable(pending) \
                        else pending
                video = self._source.latest() if self._source is not None else None
                shown = self.runner.show(video, self._scene)
                if self._on_frame is not None:
                    self._on_frame(shown)
        except BaseException as exc:  # reported by close()
            self.error = exc
            log.exception("display loop stopped")

    @property
    def running(self) -> bool:
        """True while the loop presents frames."""
        return self._thread.is_alive()

    def close(self) -> None:
        """Stop after the current frame and join; re-raises an error of the loop."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        if self.error is not None:
            raise RuntimeError(f"display loop failed: {self.error}") from self.error
