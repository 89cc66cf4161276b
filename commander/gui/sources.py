"""Video frame sources for the compositor.

Anything with ``latest() -> np.ndarray | None`` (an ``(h, w, 3)`` uint8 RGB
frame, a new array per video frame) is a :class:`FrameSource`.  Two here:

* :class:`TestPattern` — a moving pattern at 30 fps on a clock passed in (so it
  works in simulated time), for runs without an executor;
* :class:`ReceiverSource` — adapts ``telegrasp.commander.video.receiver.VideoReceiver``
  (whose ``latest()`` returns a ``DecodedFrame`` with ``.rgb``) and reports its
  staleness as a status line.
"""

from __future__ import annotations

from typing import Any, Callable, Protocol

import cv2
import numpy as np


class FrameSource(Protocol):
    """A source of the newest video frame."""

    def latest(self) -> np.ndarray | None:
        """The newest frame ``(h, w, 3)`` uint8 RGB, or None before the first."""


class TestPattern:
    """A moving test pattern: scrolling checkerboard, a sweeping square, a frame count.

    Parameters
    ----------
    clock : callable
        Returns the current time, s (the presentation's flip clock in
        simulated runs).
    width, height : int
        Frame size, px (the executor's camera is 640 x 480).
    fps : float
        New frames per second; between them ``latest()`` returns the same
        array, like a receiver between decoded frames.
    """

    __test__ = False  # not a pytest class

    def __init__(self, clock: Callable[[], float], width: int = 640, height: int = 480,
                 fps: float = 30.0) -> None:
        self.clock, self.width, self.height, self.fps = clock, width, height, fps
        yy, xx = np.mgrid[0:height, 0:width]
        self._base = np.stack([xx * 200 // max(1, width - 1) + 30,
                               yy * 160 // max(1, height - 1) + 40,
                               np.full_like(xx, 110)], -1).astype(np.uint8)
        self._dark = self._base // 2
        # The checkerboard scrolls 4 px per frame with a period of 64 px: 16 masks.
        self._checkers = [(((xx + shift) // 32 + yy // 32) % 2).astype(bool)[..., None]
                          for shift in range(0, 64, 4)]
        self._key: int | None = None
        self._frame: np.ndarray | None = None

    def frame_at(self, t: float) -> np.ndarray:
        """The pattern's frame for time ``t`` (a new array), ``(height, width, 3)``."""
        n = int(np.floor(t * self.fps))
        img = np.where(self._checkers[n % 16], self._dark, self._base)
        # A square sweeping left and right (no discs: they would look like blocks).
        cx = int(self.width * (0.5 + 0.4 * np.sin(2 * np.pi * n / (self.fps * 4))))
        r = self.height // 10
        cv2.rectangle(img, (cx - r, self.height // 2 - r), (cx + r, self.height // 2 + r),
                      (220, 60, 40), -1)
        cv2.putText(img, f"test pattern  frame {n}", (10, self.height - 14),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
        return img

    def latest(self) -> np.ndarray:
        n = int(np.floor(self.clock() * self.fps))
        if n != self._key or self._frame is None:
            self._key, self._frame = n, self.frame_at(n / self.fps)
        return self._frame


class ReceiverSource:
    """A ``VideoReceiver`` seen as a :class:`FrameSource`.

    Parameters
    ----------
    receiver : object
        Has ``latest()`` returning an object with ``.rgb`` (or None) and a
        ``stale`` property.
    """

    def __init__(self, receiver: Any) -> None:
        self.receiver = receiver

    def latest(self) -> np.ndarray | None:
        frame = self.receiver.latest()
        return None if frame is None else frame.rgb

    def status(self) -> str | None:
        """"video stale" while no new frame came recently, else None."""
        return "video stale" if getattr(self.receiver, "stale", False) else None
