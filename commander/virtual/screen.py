"""A photodiode on the screen: the blocks' luminance read back from an X11 display.

A rehearsal rig's virtual subject must see what the monitor shows, not what
the GUI meant to show (dropped frames, a window that is moved, covered or
closed all count).  :class:`ScreenPhotodiode` finds the window titled
``telegrasp`` on the display, reads the pixels of each block's probe square
(the centre square of :class:`~telegrasp.commander.markers.BlockSpot`), and
turns them into luminance the way
:func:`~telegrasp.commander.gui.layout.measure_luminance` does (mean of R, G,
B over the square, ``/255``, linearised with the layout's gamma).

Only the probe squares travel (one small ``GetImage`` request per block, of
the root window, so whatever covers the window is seen too): about 0.1 ms a
block over a local connection, so six blocks are read a thousand times a
second if asked.  The window is looked for again when it disappears (the
calibration's window closes, the commander's opens later), and its position
is read at every capture, so moving it is followed at once.  The window may
be scaled (pygame's ``SCALED`` mode doubles a small canvas on a large
screen): the layout's window pixels are mapped through the same letterboxed
scale as the renderer's.  Without a window, or without a layout, the screen
is blank: luminance 0.

The display is reached through :class:`X11Screen` (python-xlib, pure
Python); anything with the :class:`Screen` methods (a test's framebuffer) can
stand in for it.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from telegrasp.commander.markers import ScreenLayout

log = logging.getLogger(__name__)

#: The title of the GUI's window (commander/gui/window.py).
WINDOW_TITLE = "telegrasp"


class ScreenError(RuntimeError):
    """The display cannot be opened or read (bad name, server gone, pixel format)."""


@dataclass(frozen=True)
class WindowBox:
    """Where a window is on the screen: origin and size in root-window pixels."""

    x: int
    y: int
    width: int
    height: int


class Screen(Protocol):
    """What the photodiode needs of a display."""

    size: tuple[int, int]  # the whole screen, (width, height) px

    def locate(self, title: str) -> WindowBox | None:
        """Where the window titled ``title`` is now, or None when it is not there."""
        ...

    def grab(self, x: int, y: int, width: int, height: int) -> np.ndarray:
        """The screen's pixels in a rectangle inside it, ``(height, width, 3)`` uint8 RGB."""
        ...


def probe_rects(layout: ScreenLayout, box: WindowBox) -> list[tuple[int, int, int, int]]:
    """Each block's probe square on the screen, ``(x0, y0, x1, y1)`` root pixels, exclusive.

    The layout is in the canvas's pixels; the window may be larger (a scaled
    renderer): the canvas is scaled by ``min(W / w, H / h)`` and centred, as
    SDL's logical-size renderer letterboxes it.  Edges are rounded inwards, so
    a scaled square never takes in the disc's rim.
    """
    s = min(box.width / layout.width, box.height / layout.height)
    ox = box.x + (box.width - s * layout.width) / 2
    oy = box.y + (box.height - s * layout.height) / 2
    rects = []
    for b in layout.blocks:
        h = b.probe_half
        x0 = math.ceil(ox + s * (b.cx - h) - 1e-6)
        y0 = math.ceil(oy + s * (b.cy - h) - 1e-6)
        x1 = math.floor(ox + s * (b.cx + h + 1) + 1e-6)
        y1 = math.floor(oy + s * (b.cy + h + 1) + 1e-6)
        rects.append((x0, y0, max(x0, x1), max(y0, y1)))
    return rects


@dataclass
class PhotodiodeStats:
    """What the photodiode has done so far."""

    captures: int = 0  # reads with a window and a layout
    blank: int = 0  # reads that saw no window or had no layout
    windows_found: int = 0  # times the window appeared (again)


class ScreenPhotodiode:
    """Per-block luminance of the window on a screen.

    Parameters
    ----------
    screen : Screen
        The display (:class:`X11Screen`, or a stand-in).
    n_blocks : int
        Length of the luminance vector: block number ``k`` (1-based) goes to index
        ``k - 1``; blocks the layout lacks read 0, layout blocks beyond are ignored.
    title : str
        The window's title.
    clock : callable
        Timestamps of the captures, s (``pylsl.local_clock``'s clock by default).
    """

    def __init__(self, screen: Screen, n_blocks: int, title: str = WINDOW_TITLE,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.screen = screen
        self.n_blocks = int(n_blocks)
        self.title = title
        self.clock = clock
        self.stats = PhotodiodeStats()
        self._layout: ScreenLayout | None = None
        self._box: WindowBox | None = None

    @property
    def layout(self) -> ScreenLayout | None:
        """The blocks being watched (None: none known yet)."""
        return self._layout

    def set_layout(self, layout: ScreenLayout | None) -> None:
        """Watch these blocks from the next read on (a marker stream's layout)."""
        if layout is not None:
            numbers = sorted(b.number for b in layout.blocks)
            if numbers != list(range(1, self.n_blocks + 1)):
                log.warning("the screen has blocks %s, the subject sees blocks 1..%d: the "
                            "others are not watched", numbers, self.n_blocks)
        self._layout = layout

    @property
    def window(self) -> WindowBox | None:
        """Where the window was at the last read (None: not there)."""
        return self._box

    def read(self) -> tuple[float, np.ndarray]:
        """One capture: its time (s) and the blocks' luminance ``(n_blocks,)`` in [0, 1]."""
        lum = np.zeros(self.n_blocks)
        layout = self._layout
        box = self.screen.locate(self.title)
        if box != self._box:
            if box is not None and self._box is None:
                self.stats.windows_found += 1
                log.info("window %r at (%d, %d), %dx%d", self.title, box.x, box.y,
                         box.width, box.height)
            elif box is None:
                log.info("window %r is gone: the screen is blank", self.title)
            self._box = box
        if box is None or layout is None:
            self.stats.blank += 1
            return self.clock(), lum
        sw, sh = self.screen.size
        t_start = self.clock()
        for b, (x0, y0, x1, y1) in zip(layout.blocks, probe_rects(layout, box), strict=True):
            if not 1 <= b.number <= self.n_blocks:
                continue
            # only what is on the screen can be seen
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, sw), min(y1, sh)
            if x1 <= x0 or y1 <= y0:
                continue
            px = self.screen.grab(x0, y0, x1 - x0, y1 - y0)
            lum[b.number - 1] = (float(px.mean()) / 255.0) ** layout.gamma
        t_end = self.clock()
        self.stats.captures += 1
        return 0.5 * (t_start + t_end), lum


class X11Screen:
    """An X11 display through python-xlib: window lookup and root-window pixels.

    Parameters
    ----------
    display : str
        The display name, e.g. ``:94`` (``DISPLAY``'s form).
    search_every_s : float
        Least time between two searches of the window tree while no window is found.
    clock : callable
        For that pacing, s.

    Raises
    ------
    ScreenError
        When python-xlib is missing, the display cannot be opened, or its pixel
        format is not one this reads (32 or 16 bits per pixel, true colour).
    """

    def __init__(self, display: str, search_every_s: float = 0.25,
                 clock: Callable[[], float] = time.monotonic) -> None:
        try:
            import Xlib.display  # type: ignore[import-untyped]
            import Xlib.error  # type: ignore[import-untyped]
            from Xlib import X  # type: ignore[import-untyped]
        except ImportError as exc:
            raise ScreenError("watching the screen needs python-xlib "
                              "(pip install python-xlib)") from exc
        self._X = X
        self._XError = Xlib.error.XError
        self._closed_error = Xlib.error.ConnectionClosedError
        try:
            self._d = Xlib.display.Display(display)
        except Exception as exc:  # DisplayNameError, DisplayConnectionError, OSError
            raise ScreenError(f"cannot open X display {display!r}: {exc}") from None
        self.name = display
        scr = self._d.screen()
        self._root = scr.root
        self.size = (int(scr.width_in_pixels), int(scr.height_in_pixels))
        self._format = _pixel_format(self._d, scr)
        self._net_wm_name = self._d.intern_atom("_NET_WM_NAME")
        self._wm_name = self._d.intern_atom("WM_NAME")
        self.search_every_s = float(search_every_s)
        self._clock = clock
        self._win: Any = None
        self._last_search = -math.inf
        self.searches = 0

    def locate(self, title: str) -> WindowBox | None:
        """Where the window titled ``title`` is (origin translated to root pixels)."""
        if self._win is None:
            now = self._clock()
            if now - self._last_search < self.search_every_s:
                return None
            self._last_search = now
            self._win = self._search(title)
            if self._win is None:
                return None
        try:
            geo = self._win.get_geometry()
            at = self._root.translate_coords(self._win, 0, 0)
        except self._closed_error as exc:
            raise ScreenError(f"lost the X display {self.name!r}: {exc}") from None
        except self._XError:
            self._win = None  # destroyed: look for it again
            return None
        return WindowBox(int(at.x), int(at.y), int(geo.width), int(geo.height))

    def grab(self, x: int, y: int, width: int, height: int) -> np.ndarray:
        """The root window's pixels in a rectangle, ``(height, width, 3)`` uint8 RGB."""
        try:
            img = self._root.get_image(x, y, width, height, self._X.ZPixmap, 0xFFFFFFFF)
        except self._closed_error as exc:
            raise ScreenError(f"lost the X display {self.name!r}: {exc}") from None
        except self._XError as exc:
            raise ScreenError(f"cannot read the screen at ({x}, {y}) {width}x{height}: "
                              f"{exc}") from None
        return self._format.decode(img.data, width, height)

    def close(self) -> None:
        """Close the connection (idempotent)."""
        if self._d is not None:
            self._d.close()
            self._d = None

    def _search(self, title: str) -> Any:
        """The first viewable window titled ``title``, depth first, topmost first; or None."""
        self.searches += 1
        want = title.encode()
        stack = [self._root]
        try:
            while stack:
                w = stack.pop()
                if w is not self._root and self._title_of(w) == want and self._viewable(w):
                    return w
                try:
                    children = w.query_tree().children
                except self._XError:
                    continue  # gone while we looked
                stack.extend(children)  # bottom to top: the topmost is looked at first
        except self._closed_error as exc:
            raise ScreenError(f"lost the X display {self.name!r}: {exc}") from None
        return None

    def _title_of(self, w: Any) -> bytes | None:
        for atom in (self._net_wm_name, self._wm_name):
            try:
                prop = w.get_full_property(atom, self._X.AnyPropertyType)
            except self._XError:
                return None
            if prop is not None and prop.value:
                v = prop.value
                return v.encode() if isinstance(v, str) else bytes(v)
        return None

    def _viewable(self, w: Any) -> bool:
        try:
            return bool(w.get_attributes().map_state == self._X.IsViewable)
        except self._XError:
            return False


@dataclass(frozen=True)
class _PixelFormat:
    """How a ZPixmap image of the root visual lays out its pixels."""

    bits_per_pixel: int
    scanline_pad: int
    msb_first: bool
    masks: tuple[int, int, int]  # red, green, blue

    def decode(self, data: bytes, width: int, height: int) -> np.ndarray:
        """Raw image bytes to ``(height, width, 3)`` uint8 RGB."""
        bpp = self.bits_per_pixel
        stride = -(-width * bpp // self.scanline_pad) * self.scanline_pad // 8
        dtype = np.dtype(f"{'>' if self.msb_first else '<'}u{bpp // 8}")
        px = np.frombuffer(data, dtype, count=stride * height // dtype.itemsize)
        px = px.reshape(height, stride // dtype.itemsize)[:, :width].astype(np.uint32)
        out = np.empty((height, width, 3), np.uint8)
        for i, mask in enumerate(self.masks):
            shift = (mask & -mask).bit_length() - 1
            top = mask >> shift
            ch = (px & mask) >> shift
            out[..., i] = ch if top == 255 else (ch * 255 + top // 2) // top
        return out


def _pixel_format(d: Any, scr: Any) -> _PixelFormat:
    info = d.display.info
    depth = scr.root_depth
    fmt = next((f for f in info.pixmap_formats if f.depth == depth), None)
    visual = next((v for dp in scr.allowed_depths if dp.depth == depth for v in dp.visuals
                   if v.visual_id == scr.root_visual), None)
    if fmt is None or visual is None or fmt.bits_per_pixel not in (16, 32) \
            or not (visual.red_mask and visual.green_mask and visual.blue_mask):
        raise ScreenError(f"the display's pixel format (depth {depth}) is not one this reads: "
                          "use a 24- or 16-bit true-colour screen")
    return _PixelFormat(int(fmt.bits_per_pixel), int(fmt.scanline_pad),
                        bool(info.image_byte_order), (int(visual.red_mask),
                                                      int(visual.green_mask),
                                                      int(visual.blue_mask)))
