"""Presenters: where composited frames go. A registry of plug-ins, imported lazily.

=========  ===============================================  ==================
name       what                                             needs
=========  ===============================================  ==================
window     a vsync-locked window for a person               pygame (extra
                                                            ``display``)
recorder   writes every frame to a lossless video file      PyAV (core)
probe      per-block luminance to the virtual subject       —
headless   paces frames on a software vsync (no output)     —
=========  ===============================================  ==================

A presenter that *paces* (``paces = True``: the window, the headless vsync)
decides when a frame is really shown and returns that flip time; the others
return the time they are given.  :class:`~telegrasp.commander.gui.runner.GuiRunner`
calls the pacing presenter first and hands its flip time to the rest.
"""

from __future__ import annotations

import abc
import importlib
import importlib.util
import math
import os
import time
from typing import Any, Callable, ClassVar, Mapping

import numpy as np

#: name -> "module:Class"; modules are imported only when the presenter is used.
PRESENTERS: dict[str, str] = {
    "window": "telegrasp.commander.gui.window:WindowPresenter",
    "recorder": "telegrasp.commander.gui.recorder:RecorderPresenter",
    "probe": "telegrasp.commander.gui.probe:ProbePresenter",
    "headless": "telegrasp.commander.gui.presenters:SoftwareVsyncPresenter",
}


def achievable_flip(target: float, now: float, lead_s: float, period: float) -> float:
    """The first flip on the grid ``target + k * period`` (k >= 0) a frame can still make.

    Parameters
    ----------
    target : float
        The next flip on the display's grid, s.
    now : float
        The present time on the same clock, s.
    lead_s : float
        How long composing the frame is expected to take, s.
    period : float
        The refresh period, s.

    Returns
    -------
    float
        ``target`` when the frame can be ready by then, else the first later
        flip after ``now + lead_s``: composing for that flip keeps the
        flicker phase of the frame that is really shown (DESIGN §4); the flips
        in between are dropped.
    """
    ready = now + lead_s
    if ready <= target:
        return target
    return target + math.ceil((ready - target) / period) * period


class PresenterUnavailable(RuntimeError):
    """A presenter whose optional package is not installed (the message names it)."""


class Presenter(abc.ABC):
    """Shows (or records, or measures) composited frames."""

    #: Registry name.
    name: ClassVar[str] = ""
    #: True when :meth:`present` waits for the real flip and returns its time.
    paces: ClassVar[bool] = False

    @abc.abstractmethod
    def present(self, frame: np.ndarray, t_flip: float, index: int) -> float:
        """Present one frame.

        Parameters
        ----------
        frame : np.ndarray
            ``(H, W, 3)`` uint8 RGB, composited for ``t_flip``.
        t_flip : float
            The flip time the frame was composited for (the target for a pacing
            presenter, the actual flip time for the others), s.
        index : int
            The display frame number (gaps are frames never presented).

        Returns
        -------
        float
            The time the frame is (or was) on the screen, s.
        """

    def achievable_flip(self, target: float, lead_s: float) -> float:
        """The flip time a frame composed now, taking ``lead_s``, can be shown at, s.

        Pacing presenters answer from their clock and refresh grid (see
        :func:`achievable_flip`); the others (and a pacing presenter that
        cannot tell) return ``target``.
        """
        return target

    @property
    def dropped_frames(self) -> int:
        """Frames this presenter missed (pacing presenters); 0 otherwise."""
        return 0

    @property
    def closed(self) -> bool:
        """True when the presenter can show no more (its window was closed)."""
        return False

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release windows, files, threads."""

    def __enter__(self) -> Presenter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def presenter_class(name: str) -> type[Presenter]:
    """The class registered as ``name``, imported now.

    Raises
    ------
    KeyError
        For an unknown name (listing the known ones).
    PresenterUnavailable
        When its optional package is missing.
    """
    try:
        target = PRESENTERS[name]
    except KeyError:
        raise KeyError(f"unknown presenter {name!r}; known: {', '.join(sorted(PRESENTERS))}") \
            from None
    module, _, attr = target.partition(":")
    try:
        cls = getattr(importlib.import_module(module), attr)
    except ImportError as exc:
        raise PresenterUnavailable(
            f"presenter {name!r} needs a package that is not installed ({exc.name}); "
            "install the 'display' extra: pip install 'telegrasp[display]'"
        ) from exc
    assert issubclass(cls, Presenter)
    return cls


def create_presenter(name: str, *args: Any, **kwargs: Any) -> Presenter:
    """Instantiate the presenter registered as ``name``."""
    return presenter_class(name)(*args, **kwargs)


class SoftwareVsyncPresenter(Presenter):
    """Paces frames on a software vsync at ``refresh_hz`` without showing them.

    Flip times are the multiples of the refresh period after the first frame's
    target; a frame whose composition ended after its target is shown at the
    next boundary (a missed deadline: a dropped frame), as a real display
    would.  Every refresh without a new frame counts as dropped, whether it
    was missed or given up in advance (:meth:`achievable_flip`).  Used
    headless: real-time recording over a live stream and the GUI benchmark.

    Parameters
    ----------
    refresh_hz : float
        The simulated display's refresh rate.
    clock, sleep : callable
        Monotonic clock and sleep (injected in tests).
    """

    name = "headless"
    paces = True

    def __init__(self, refresh_hz: float, clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.period = 1.0 / refresh_hz
        self._clock, self._sleep = clock, sleep
        self._missed = 0
        self._last: float | None = None

    @property
    def dropped_frames(self) -> int:
        return self._missed

    def achievable_flip(self, target: float, lead_s: float) -> float:
        return achievable_flip(target, self._clock(), lead_s, self.period)

    def present(self, frame: np.ndarray, t_flip: float, index: int) -> float:
        now = self._clock()
        target = t_flip
        if now > t_flip:
            late = math.ceil((now - t_flip) / self.period)
            target = t_flip + late * self.period
            if self._last is None:
                self._missed += late
        if self._last is not None:
            # Refreshes since the last frame that showed nothing new.
            self._missed += max(0, round((target - self._last) / self.period) - 1)
        self._last = target
        wait = target - self._clock()
        if wait > 0:
            self._sleep(wait)
        return target


#: What ``telegrasp commander --display`` accepts.
DISPLAY_KINDS = ("auto", "window", "headless")


def choose_display(requested: str, env: Mapping[str, str] | None = None,
                   have_pygame: bool | None = None) -> tuple[str, str]:
    """The display kind to use and why: ``("window" | "headless", reason)``.

    Parameters
    ----------
    requested : str
        ``auto`` (a window where a display and pygame are there, else
        headless), ``window`` or ``headless``.
    env : mapping, optional
        The environment (default ``os.environ``): ``DISPLAY``,
        ``WAYLAND_DISPLAY``, ``SDL_VIDEODRIVER``.
    have_pygame : bool, optional
        Whether pygame is installed (default: looked up, without importing it).

    Raises
    ------
    ValueError
        For an unknown kind, or ``window`` where none can open (the message says why).
    """
    env = os.environ if env is None else env
    if requested not in DISPLAY_KINDS:
        raise ValueError(f"display must be one of {', '.join(DISPLAY_KINDS)}, got {requested!r}")
    if requested == "headless":
        return "headless", "--display headless"
    if have_pygame is None:
        have_pygame = importlib.util.find_spec("pygame") is not None
    screen = next((f"{k}={env[k]}" for k in ("WAYLAND_DISPLAY", "DISPLAY") if env.get(k)), None)
    driver = env.get("SDL_VIDEODRIVER")
    if requested == "window":
        if not have_pygame:
            raise ValueError("--display window needs pygame: install the 'display' extra "
                             "(pip install 'telegrasp[display]')")
        if screen is None and not driver:
            raise ValueError("--display window: no display (DISPLAY and WAYLAND_DISPLAY are "
                             "unset; SDL_VIDEODRIVER=dummy runs a window without one)")
        return "window", f"--display window ({screen or f'SDL_VIDEODRIVER={driver}'})"
    if screen is None:
        return "headless", "no display (DISPLAY and WAYLAND_DISPLAY are unset)"
    if not have_pygame:
        return "headless", f"{screen} but pygame is not installed (extra 'display')"
    return "window", f"{screen} and pygame are there"


def make_display_presenter(config: Any, kind: str, *, fullscreen: bool = False,
                           screen: int | None = None,
                           clock: Callable[[], float] = time.perf_counter) -> Presenter:
    """The pacing presenter of a commander run: a window for a person, or the software vsync.

    Parameters
    ----------
    config : GuiConfig
        Canvas size and refresh rate.
    kind : str
        ``window`` or ``headless`` (see :func:`choose_display`).
    fullscreen, screen : window only
        Cover the screen; which display (0-based).
    clock : callable
        The flip clock (the commander's EEG clock).

    Returns
    -------
    Presenter
        The window opens at its first frame, on the thread that presents
        (SDL wants a window used from the thread that made it).

    Raises
    ------
    ValueError
        For an unknown kind, or window options given for a headless display.
    PresenterUnavailable
        For a window without pygame.
    """
    if kind == "headless":
        if fullscreen or screen is not None:
            raise ValueError("--fullscreen and --screen need the window display")
        return SoftwareVsyncPresenter(config.refresh_hz, clock=clock)
    if kind == "window":
        return create_presenter("window", config, fullscreen=fullscreen, clock=clock,
                                screen=screen, open_now=False)
    raise ValueError(f"display must be window or headless, got {kind!r}")
