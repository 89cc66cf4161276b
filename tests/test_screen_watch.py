"""The rig's photodiode: block luminance read back from an X11 screen's pixels.

Three levels: the probe geometry and the photodiode's bookkeeping on a
framebuffer stand-in; the real X11 reader under Xvfb (display :94) watching a
window this file draws with the GUI's own window presenter (run as a script:
``python tests/test_screen_watch.py SPEC_JSON``); and, in real time, the
watching subject of ``telegrasp simulate-eeg --watch-screen`` whose published
EEG, decoded with standard CCA, follows the block an ``intent`` marker names.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import shutil
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from telegrasp.commander.gui.config import GuiConfig
from telegrasp.commander.markers import ScreenLayout, screen_layout
from telegrasp.commander.virtual.screen import ScreenPhotodiode, WindowBox, probe_rects

ROOT = Path(__file__).resolve().parents[1]
DISPLAY = ":94"
SMALL = {"width": 480, "height": 270, "refresh_hz": 60.0, "display_gamma": 2.2}


# -- Xvfb and the test window (also used by test_rig.py) -------------------------------------


@contextlib.contextmanager
def xvfb(display: str, size: str = "1280x720x24") -> Iterator[str]:
    """An Xvfb server on ``display`` for the block; killed afterwards, also on failure.

    Skips when Xvfb or python-xlib is missing; fails when the display is taken.
    """
    pytest.importorskip("Xlib", reason="watching the screen needs python-xlib")
    exe = shutil.which("Xvfb")
    if exe is None:
        pytest.skip("Xvfb is not installed (apt-get install xvfb)")
    sock = Path(f"/tmp/.X11-unix/X{display.lstrip(':')}")
    proc = subprocess.Popen([exe, display, "-screen", "0", size, "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 10.0
        while not sock.exists() or not _display_answers(display):
            if proc.poll() is not None:
                err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
                pytest.fail(f"Xvfb {display} did not start (is the display taken?): "
                            f"{err.strip()[-300:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"Xvfb {display} did not answer within 10 s")
            time.sleep(0.05)
        yield display
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def _display_answers(display: str) -> bool:
    import Xlib.display

    try:
        Xlib.display.Display(display).close()
    except Exception:
        return False
    return True


class BlockWindow:
    """This file run as a script: a 'telegrasp' window showing known block luminances.

    Parameters
    ----------
    display : the X display
    gui : GuiConfig fields of the canvas
    lum : static luminance per block, or None to flicker every block at its frequency
    pos : where the window opens, root pixels
    """

    def __init__(self, display: str, gui: dict, lum: list[float] | None,
                 pos: tuple[int, int] = (0, 0)) -> None:
        env = dict(os.environ, DISPLAY=display, SDL_VIDEO_WINDOW_POS=f"{pos[0]},{pos[1]}",
                   PYGAME_HIDE_SUPPORT_PROMPT="1")
        env.pop("SDL_VIDEODRIVER", None)
        spec = json.dumps({"gui": gui, "lum": lum})
        self.proc = subprocess.Popen([sys.executable, __file__, spec], env=env,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().split()
        if not line or line[0] != "window":
            self.close()
            pytest.fail(f"the test window did not open (got {line!r})")
        self.xid = int(line[1])

    def close(self) -> None:
        with contextlib.suppress(OSError):
            if self.proc.stdin is not None:
                self.proc.stdin.close()  # the window quits at end of input
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)

    def __enter__(self) -> BlockWindow:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _window_main(spec: dict) -> None:
    """The window process: present frames until its standard input ends."""
    import pygame
    from telegrasp.commander.gui.layout import luminance_to_value
    from telegrasp.commander.gui.window import WindowPresenter

    gui = GuiConfig(**spec["gui"])
    lay = screen_layout(gui)
    presenter = WindowPresenter(gui)
    print("window", pygame.display.get_wm_info()["window"], flush=True)
    done = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    freqs = np.array([b.freq_hz for b in lay.blocks])
    phases = np.array([b.phase_rad for b in lay.blocks])
    static = None if spec["lum"] is None else np.asarray(spec["lum"], float)
    period = 1.0 / gui.refresh_hz
    t0 = t = time.perf_counter()
    k = 0
    while not done.is_set():
        lum = static if static is not None else \
            0.5 * (1 + np.sin(2 * np.pi * freqs * (t - t0) + phases))
        frame = np.zeros((gui.height, gui.width, 3), np.uint8)
        for b, v in zip(lay.blocks, luminance_to_value(lum, gui.display_gamma), strict=True):
            frame[b.cy - b.radius:b.cy + b.radius + 1, b.cx - b.radius:b.cx + b.radius + 1] = v
        t += period
        wait = t - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        presenter.present(frame, t, k)
        k += 1
    presenter.close()


# -- the probe geometry and the photodiode on a stand-in screen ---------------------------


class FrameScreen:
    """A framebuffer standing in for a display, with one window on it."""

    def __init__(self, width: int = 1280, height: int = 720) -> None:
        self.size = (width, height)
        self.pixels = np.zeros((height, width, 3), np.uint8)
        self.box: WindowBox | None = None
        self.grabs: list[tuple[int, int, int, int]] = []

    def locate(self, title: str) -> WindowBox | None:
        return self.box if title == "telegrasp" else None

    def grab(self, x: int, y: int, width: int, height: int) -> np.ndarray:
        assert 0 <= x and 0 <= y and x + width <= self.size[0] and y + height <= self.size[1]
        self.grabs.append((x, y, width, height))
        return self.pixels[y:y + height, x:x + width]


def _paint(screen: FrameScreen, layout: ScreenLayout, box: WindowBox,
           values: list[int]) -> None:
    screen.pixels[:] = 0
    s = box.width // layout.width
    for b, v in zip(layout.blocks, values, strict=True):
        r = b.radius
        screen.pixels[box.y + s * (b.cy - r):box.y + s * (b.cy + r + 1),
                      box.x + s * (b.cx - r):box.x + s * (b.cx + r + 1)] = v


def test_probe_rects_follow_the_window_and_its_scale() -> None:
    lay = screen_layout(GuiConfig(**SMALL))
    b = lay.blocks[2]
    x0, y0, x1, y1 = probe_rects(lay, WindowBox(100, 50, 480, 270))[2]
    assert (x0, y0) == (100 + b.cx - b.probe_half, 50 + b.cy - b.probe_half)
    assert (x1 - x0, y1 - y0) == (2 * b.probe_half + 1,) * 2
    # a doubled window (pygame's SCALED), and a wider one that letterboxes the canvas
    x0, y0, x1, y1 = probe_rects(lay, WindowBox(0, 0, 960, 540))[2]
    assert (x0, y0, x1 - x0) == (2 * (b.cx - b.probe_half), 2 * (b.cy - b.probe_half),
                                 2 * (2 * b.probe_half + 1))
    x0, _, _, _ = probe_rects(lay, WindowBox(0, 0, 1280, 540))[2]
    assert x0 == 160 + 2 * (b.cx - b.probe_half)


def test_photodiode_reads_luminance_linearised_and_blank_without_window() -> None:
    screen = FrameScreen()
    gui = GuiConfig(**SMALL)
    lay = screen_layout(gui)
    times = iter(np.arange(100.0))
    diode = ScreenPhotodiode(screen, 6, clock=lambda: float(next(times)))
    t, lum = diode.read()
    assert not lum.any() and diode.stats.blank == 1  # no layout, no window
    diode.set_layout(lay)
    t, lum = diode.read()
    assert not lum.any() and not screen.grabs  # still no window: nothing is read
    box = WindowBox(200, 100, 960, 540)
    screen.box = box
    values = [0, 51, 102, 153, 204, 255]
    _paint(screen, lay, box, values)
    t, lum = diode.read()
    assert len(screen.grabs) == 6  # only the probe squares travel
    np.testing.assert_allclose(lum, (np.array(values) / 255) ** gui.display_gamma)
    assert t % 1.0 == 0.5  # the middle of the capture
    assert diode.stats.windows_found == 1 and diode.window == box
    screen.box = None
    assert not diode.read()[1].any()
    screen.box = box
    diode.read()
    assert diode.stats.windows_found == 2


def test_photodiode_maps_block_numbers_and_clips_to_the_screen(
        caplog: pytest.LogCaptureFixture) -> None:
    screen = FrameScreen(640, 360)
    lay = screen_layout(GuiConfig(**SMALL))
    diode = ScreenPhotodiode(screen, 3)  # an exo subject sees blocks 1..3
    diode.set_layout(lay)
    assert "others are not watched" in caplog.text
    box = WindowBox(0, 0, 480, 270)
    screen.box = box
    _paint(screen, lay, box, [255] * 6)
    np.testing.assert_allclose(diode.read()[1], [1.0, 1.0, 1.0])
    # moved half off the screen: block 5 (right) is off, what is on screen is seen
    screen.box = WindowBox(400, 0, 480, 270)
    screen.pixels[:] = 255
    diode = ScreenPhotodiode(screen, 6)
    diode.set_layout(lay)
    lum = diode.read()[1]
    assert lum[4] == 0.0 and lum[5] == 1.0


# -- the X11 reader under Xvfb ---------------------------------------------------------------


def _move(display: str, xid: int, x: int, y: int) -> None:
    import Xlib.display

    d = Xlib.display.Display(display)
    try:
        d.create_resource_object("window", xid).configure(x=x, y=y)
        d.sync()
    finally:
        d.close()


def _settled_read(diode: ScreenPhotodiode, want: np.ndarray, timeout: float = 5.0
                  ) -> np.ndarray:
    """Reads until the window shows ``want`` (it takes a few frames to map and draw)."""
    deadline = time.monotonic() + timeout
    lum = diode.read()[1]
    while time.monotonic() < deadline and np.abs(lum - want).max() > 2 / 255:
        time.sleep(0.02)
        lum = diode.read()[1]
    return lum


def test_x11_photodiode_reads_the_window_and_follows_it() -> None:
    from telegrasp.commander.virtual.screen import X11Screen

    gui = GuiConfig(**SMALL)
    lay = screen_layout(gui)
    want = np.array([0.0, 0.1, 0.3, 0.5, 0.8, 1.0])
    with xvfb(DISPLAY):
        screen = X11Screen(DISPLAY, search_every_s=0.05)
        try:
            diode = ScreenPhotodiode(screen, 6)
            diode.set_layout(lay)
            assert not diode.read()[1].any()  # no window yet: a blank screen
            with BlockWindow(DISPLAY, SMALL, want.tolist(), pos=(40, 30)) as win:
                lum = _settled_read(diode, want)
                np.testing.assert_allclose(lum, want, atol=2 / 255)
                box = diode.window
                assert box is not None and (box.x, box.y) == (40, 30)
                assert box.width in (480, 960)  # SCALED may double a small canvas
                _move(DISPLAY, win.xid, 250, 150)
                deadline = time.monotonic() + 5.0
                while diode.window in (None, box) and time.monotonic() < deadline:
                    diode.read()
                    time.sleep(0.02)
                assert diode.window is not None and (diode.window.x, diode.window.y) == \
                    (250, 150)
                np.testing.assert_allclose(_settled_read(diode, want), want, atol=2 / 255)
                n, t0 = 200, time.perf_counter()
                for _ in range(n):
                    diode.read()
                rate = n / (time.perf_counter() - t0)
                assert rate > 2 * gui.refresh_hz, f"{rate:.0f} captures/s"
            # closed: blank; a new window (the commander's after the calibration's) is found
            deadline = time.monotonic() + 5.0
            while diode.read()[1].any() and time.monotonic() < deadline:
                time.sleep(0.02)
            assert not diode.read()[1].any() and diode.window is None
            with BlockWindow(DISPLAY, SMALL, want[::-1].tolist(), pos=(0, 0)):
                np.testing.assert_allclose(_settled_read(diode, want[::-1]), want[::-1],
                                           atol=2 / 255)
            assert diode.stats.windows_found == 2
        finally:
            screen.close()


# -- the watching subject end to end, in real time ----------------------------------------------


def _lines(stream: object) -> queue.Queue[str]:
    q: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        for line in stream:  # type: ignore[attr-defined]
            q.put(line)

    threading.Thread(target=pump, daemon=True).start()
    return q


def _wait_line(q: queue.Queue[str], text: str, timeout: float, seen: list[str]) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            line = q.get(timeout=0.1)
        except queue.Empty:
            continue
        seen.append(line)
        if text in line:
            return
    pytest.fail(f"no line with {text!r} within {timeout} s; got {''.join(seen)!r}")


@pytest.mark.realtime
def test_watching_subject_follows_the_intent_marker_over_the_screen() -> None:
    pylsl = pytest.importorskip("pylsl")
    from scipy import signal
    from telegrasp.commander.decoding.cca import CCADecoder
    from telegrasp.commander.markers import MarkerOutlet

    gui = GuiConfig(**SMALL)
    lay = screen_layout(gui)
    tag = uuid.uuid4().hex[:8]
    markers_name, eeg_name = f"test-markers-{tag}", f"test-eeg-{tag}"
    with xvfb(DISPLAY), BlockWindow(DISPLAY, SMALL, None):
        outlet = MarkerOutlet(lay, name=markers_name, source_id=markers_name)
        proc = subprocess.Popen(
            [sys.executable, "-m", "telegrasp.lab", "simulate-eeg", "--watch-screen", DISPLAY,
             "--markers", markers_name, "--unit", "microvolts", "--name", eeg_name,
             "--duration", "40"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
        seen: list[str] = []
        try:
            out = _lines(proc.stdout)
            _wait_line(out, "following marker stream", 20.0, seen)
            found = pylsl.resolve_bypred(f"name='{eeg_name}'", 1, 10.0)
            assert found, "the EEG stream did not appear"
            inlet = pylsl.StreamInlet(found[0], processing_flags=pylsl.proc_clocksync)
            info = inlet.info(timeout=5.0)
            ch = info.desc().child("channels").child("channel")
            assert ch.child_value("unit") == "microvolts"
            inlet.open_stream(timeout=5.0)
            t_intent = pylsl.local_clock()
            outlet.push("intent trial=1 block=3", t_intent)
            start = t_intent + 0.135 + 0.75  # visual latency, the response's build-up
            data, stamps = [], []
            while not stamps or stamps[-1][-1] < start + 3.0:
                x, ts = inlet.pull_chunk(timeout=1.0)
                assert proc.poll() is None, f"simulate-eeg ended: {''.join(seen)}"
                if ts:
                    data.append(np.asarray(x))
                    stamps.append(np.asarray(ts))
            inlet.close_stream()
        finally:
            proc.terminate()
            proc.wait(timeout=15)
            outlet.close()
        time.sleep(0.2)  # the pump reads the last lines
        while not out.empty():
            seen.append(out.get())
        report = "".join(seen)
        assert "watched the screen" in report, report
    X = np.concatenate(data).T * 1e-6  # microvolts on the wire
    ts = np.concatenate(stamps)
    rate = info.nominal_srate()
    assert np.abs(np.median(X, axis=1)).max() < 0.05  # volts-sized: a few mV offsets at most
    win = X[:, (ts >= start) & (ts < start + 3.0)]
    assert win.shape[1] >= int(2.9 * rate)
    sos = signal.butter(4, [3.0, 45.0], btype="bandpass", fs=rate, output="sos")
    win = signal.sosfiltfilt(sos, signal.detrend(win, axis=1), axis=1)
    cca = CCADecoder(np.array([b.freq_hz for b in lay.blocks]), rate, 3)
    scores = cca.decision_function(win)
    assert int(np.argmax(scores)) == 2, f"CCA scores {np.round(scores, 3)}; {report}"
    captured = [line for line in report.splitlines() if "watched the screen" in line]
    print(captured[0])


if __name__ == "__main__":
    _window_main(json.loads(sys.argv[1]))
