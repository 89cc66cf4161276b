"""The window presenter, headless through SDL's dummy driver."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from telegrasp.commander.gui.config import GuiConfig
from telegrasp.commander.gui.presenters import (
    PresenterUnavailable,
    create_presenter,
    presenter_class,
)


@pytest.fixture
def dummy_video(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    pytest.importorskip("pygame")


@pytest.mark.filterwarnings("ignore:no fast renderer")
def test_window_shows_frames_paced_and_counts_drops(dummy_video: None) -> None:
    cfg = GuiConfig(width=320, height=180, refresh_hz=64.0)
    now = [100.0]

    def sleep(dt: float) -> None:
        now[0] += dt

    win = create_presenter("window", cfg, clock=lambda: now[0], sleep=sleep)
    try:
        assert win.paces and not win.vsync  # the dummy driver has none: software pacing
        rng = np.random.default_rng(0)
        frames = [rng.integers(0, 256, (180, 320, 3), dtype=np.uint8) for _ in range(3)]
        t = [win.present(frames[0], 100.5, 0), win.present(frames[1], 100.5 + 1 / 64, 1)]
        np.testing.assert_array_equal(win.screen_pixels(), frames[1])
        now[0] += 0.05  # a long stall: the next target is missed by three frames
        t.append(win.present(frames[2], 100.5 + 2 / 64, 2))
        assert t[:2] == [100.5, 100.5 + 1 / 64]
        assert t[2] == pytest.approx(100.5 + 5 / 64)
        assert win.dropped_frames == 3
        with pytest.raises(ValueError, match="180x320x3"):
            win.present(np.zeros((10, 10, 3), np.uint8), 101.0, 3)
    finally:
        win.close()


def test_window_unavailable_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pygame", None)  # import pygame -> ImportError
    monkeypatch.delitem(sys.modules, "telegrasp.commander.gui.window", raising=False)
    with pytest.raises(PresenterUnavailable, match="display"):
        presenter_class("window")
