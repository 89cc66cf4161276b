"""The window presenter: composited frames on a screen for a person (pygame).

Optional: needs the ``display`` extra (``pip install 'telegrasp[display]'``,
i.e. pygame 2); the opencv-python-headless wheel has no windows.

Timing: the window is created with ``vsync=1`` (SDL renderer, ``SCALED``), so
``pygame.display.flip()`` returns when the frame has been swapped in at the
display's refresh; the time read right after it is the frame's flip time.  A
flip interval of about two or more refresh periods is a dropped frame and is
counted.  A display that accepts ``vsync=1`` but does not wait for a vertical
blank (a virtual X server such as Xvfb) is found out by its flips returning
well before their target: after :data:`EARLY_FLIPS` of them the presenter
falls back to software pacing and logs it.  Where the driver offers no vsync
(SDL's ``dummy`` driver in tests and
CI, some remote desktops) the presenter says so in the log and paces the
frames itself by sleeping until each target time; flip times are then those
targets, not the display's.

Keys: the keys pressed in the window (other than Escape, which closes it)
are queued as their text (``"3"``) for :meth:`WindowPresenter.take_keys`; the
calibration session reads the operator's report from them.

Scaling: by default the window is created ``SCALED`` (SDL may show the canvas
enlarged on a large desktop); ``scaled=False`` shows it pixel for pixel, so
block positions in canvas pixels are window pixels (what the marker stream's
layout says).

Threads: SDL wants a window and its renderer used from the thread that made
them.  The commander presents from its display thread, so it constructs the
presenter with ``open_now=False``: the window opens at the first frame, on
the thread that presents (:func:`~telegrasp.commander.gui.presenters.make_display_presenter`).
"""

from __future__ import annotations

import logging
import math
import os
import queue
import time
from typing import Callable

import numpy as np
from telegrasp.commander.gui.config import GuiConfig
from telegrasp.commander.gui.presenters import Presenter, achievable_flip

try:
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    import pygame
except ImportError as exc:  # raised as PresenterUnavailable by the registry
    raise ImportError("the window presenter needs pygame (extra 'display')", name="pygame") \
        from exc

log = logging.getLogger(__name__)

#: Flips returning this many times more than a quarter period early mean no real vsync.
EARLY_FLIPS = 8


class WindowPresenter(Presenter):
    """A (fullscreen) window showing each frame at the next vertical blank.

    Parameters
    ----------
    config : GuiConfig
        Canvas size and refresh rate (the window has the canvas's size).
    fullscreen : bool
        Cover the whole screen (set the desktop to ``refresh_hz`` first).
    clock, sleep : callable
        Monotonic clock and sleep.
    screen : int, optional
        Which display (0-based) the window goes on; default SDL's choice.
    open_now : bool
        Open the window now (True), or at the first :meth:`present`, on the
        thread that presents (False).
    scaled : bool
        Let SDL scale the canvas to the desktop (True), or show it pixel for
        pixel (False).

    Raises
    ------
    ValueError
        For a ``screen`` the system does not have (when the window opens).
    """

    name = "window"
    paces = True

    def __init__(self, config: GuiConfig, fullscreen: bool = False,
                 clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep,
                 screen: int | None = None, open_now: bool = True,
                 scaled: bool = True) -> None:
        if screen is not None and screen < 0:
            raise ValueError(f"screen must be >= 0, got {screen}")
        self.size = (config.width, config.height)
        self.period = 1.0 / config.refresh_hz
        self.fullscreen = fullscreen
        self.display_index = screen
        self.scaled = scaled
        self._keys: queue.SimpleQueue[str] = queue.SimpleQueue()
        self._clock, self._sleep = clock, sleep
        self.screen: pygame.Surface | None = None
        self.vsync = False
        self._last: float | None = None
        self._dropped = 0
        self._early = 0
        self._closed = False
        if open_now:
            self.open()

    def open(self) -> None:
        """Open the window (once; :meth:`present` calls it when needed)."""
        if self.screen is not None:
            return
        pygame.display.init()
        n = pygame.display.get_num_displays()
        if self.display_index is not None and self.display_index >= n:
            pygame.display.quit()
            raise ValueError(f"screen {self.display_index} does not exist: this system has "
                             f"{n} display(s), 0..{n - 1}")
        flags = (pygame.SCALED if self.scaled else 0) | \
            (pygame.FULLSCREEN if self.fullscreen else 0)
        where = {} if self.display_index is None else {"display": self.display_index}
        try:
            self.screen = pygame.display.set_mode(self.size, flags, vsync=1, **where)
            self.vsync = pygame.display.get_driver() != "dummy"
        except pygame.error as exc:
            log.warning("no vsync on this display (%s): frames are paced in software", exc)
            self.screen = pygame.display.set_mode(self.size, flags, **where)
            self.vsync = False
        if not self.vsync:
            log.warning("display driver %r has no vsync: flip times are software-paced targets",
                        pygame.display.get_driver())
        else:
            log.info("window %dx%d on display %s, vsync on (driver %r)", *self.size,
                     "default" if self.display_index is None else self.display_index,
                     pygame.display.get_driver())
        pygame.display.set_caption("telegrasp")
        if pygame.display.get_window_size() != self.size:
            log.warning("the window is %dx%d, the canvas %dx%d: window pixels are not canvas "
                        "pixels", *pygame.display.get_window_size(), *self.size)

    @property
    def window_size(self) -> tuple[int, int] | None:
        """The window's size on the desktop, px (None before it opens)."""
        return None if self.screen is None else pygame.display.get_window_size()

    @property
    def dropped_frames(self) -> int:
        return self._dropped

    @property
    def closed(self) -> bool:
        """True once the person closed the window or pressed Escape."""
        return self._closed

    def achievable_flip(self, target: float, lead_s: float) -> float:
        # ``target`` is the runner's last flip + one period: on the display's grid.
        return achievable_flip(target, self._clock(), lead_s, self.period)

    def present(self, frame: np.ndarray, t_flip: float, index: int) -> float:
        if frame.shape != (self.size[1], self.size[0], 3):
            raise ValueError(f"frame must be {self.size[1]}x{self.size[0]}x3, got {frame.shape}")
        if self.screen is None:
            self.open()
        assert self.screen is not None
        surface = pygame.image.frombuffer(np.ascontiguousarray(frame).data, self.size, "RGB")
        self.screen.blit(surface, (0, 0))
        if not self.vsync:
            wait = t_flip - self._clock()
            if wait > 0:
                self._sleep(wait)
        pygame.display.flip()
        now = self._clock()
        if self.vsync and now < t_flip - 0.25 * self.period:
            self._early += 1  # the flip did not wait for the vertical blank
            if self._early >= EARLY_FLIPS:
                log.warning("display driver %r accepted vsync but its flips do not wait for "
                            "the display: frames are paced in software from now on",
                            pygame.display.get_driver())
                self.vsync = False
        if not self.vsync:
            # Software pacing: on the target's grid, like SoftwareVsyncPresenter.
            late = now - t_flip
            now = t_flip if late < 0.5 * self.period else \
                t_flip + math.ceil(late / self.period) * self.period
        if self._last is not None:
            gap = int(round((now - self._last) / self.period)) - 1
            self._dropped += max(0, gap)
        self._last = now
        for event in pygame.event.get():
            if event.type == pygame.QUIT or (
                event.type == pygame.KEYDOWN and event.key == pygame.K_ESCAPE
            ):
                self._closed = True
            elif event.type == pygame.KEYDOWN:
                self._keys.put(event.unicode or pygame.key.name(event.key))
        return now

    def take_keys(self) -> list[str]:
        """The keys pressed since the last call, oldest first, as their text (any thread)."""
        keys = []
        while True:
            try:
                keys.append(self._keys.get_nowait())
            except queue.Empty:
                return keys

    def screen_pixels(self) -> np.ndarray:
        """What the window shows now, ``(H, W, 3)`` uint8 RGB (for tests)."""
        if self.screen is None:
            raise ValueError("the window is not open yet")
        return np.transpose(pygame.surfarray.array3d(self.screen), (1, 0, 2)).copy()

    def close(self) -> None:
        """Close the window (idempotent)."""
        if self.screen is not None:
            self.screen = None
            pygame.display.quit()
