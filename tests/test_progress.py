"""Progress on a pipe or in a log is plain lines, not a bar redrawn with carriage returns."""

from __future__ import annotations

import io

from telegrasp.shared import progress as progress_module
from telegrasp.shared.progress import progress


def test_off_a_terminal_progress_is_plain_lines(monkeypatch) -> None:
    monkeypatch.setattr(progress_module, "PLAIN_EVERY_S", 0.0)
    out = io.StringIO()  # not a terminal
    with progress(total=5, desc="trials", file=out, mininterval=0.0) as bar:
        for _ in range(5):
            bar.update(1)
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) >= 2 and all(line.startswith("trials:") for line in lines)
    assert "5/5" in lines[-1]


def test_plain_lines_come_at_most_every_ten_seconds() -> None:
    out = io.StringIO()
    with progress(range(1000), desc="subjects", file=out) as bar:
        for _ in bar:
            pass
    assert len(out.getvalue().splitlines()) <= 3  # the start, maybe one, and the end


def test_in_a_terminal_it_is_the_bar(monkeypatch) -> None:
    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    out = Terminal()
    with progress(total=3, desc="frames", file=out, mininterval=0.0) as bar:
        bar.update(3)
    assert "\r" in out.getvalue()


def test_off_a_terminal_two_bars_at_once_are_plain_lines(monkeypatch) -> None:
    # a command's bar and its sweep's: tqdm moves the cursor to draw the second below
    monkeypatch.setattr(progress_module, "PLAIN_EVERY_S", 0.0)
    out = io.StringIO()
    with progress(total=2, desc="bench", file=out, mininterval=0.0) as outer:
        with progress(total=3, desc="units", file=out, mininterval=0.0) as inner:
            for _ in range(3):
                inner.update(1)
        outer.update(2)
    lines = out.getvalue().splitlines()
    assert "\x1b" not in out.getvalue() and "\r" not in out.getvalue()
    assert all(line.startswith(("bench:", "units:")) for line in lines), lines
    assert any("3/3" in line for line in lines) and "2/2" in lines[-1]
