"""One logging set-up for every command and child process (``telegrasp.shared.logs``)."""

from __future__ import annotations

import io
import logging
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from telegrasp.shared.logs import setup_logging

ROOT = Path(__file__).resolve().parents[1]


@contextmanager
def bare_root() -> Iterator[logging.Logger]:
    """The root logger without the test harness's handlers, restored afterwards (in the
    test's body: the harness adds its handlers at the start of each phase)."""
    root = logging.getLogger()
    saved, level = root.handlers[:], root.level
    root.handlers = []
    try:
        yield root
    finally:
        root.handlers = saved
        root.setLevel(level)


def test_the_first_call_installs_the_handler_later_ones_set_the_level() -> None:
    out = io.StringIO()
    with bare_root() as root:
        setup_logging("warning", stream=out)
        logging.getLogger("telegrasp.x").info("not shown")
        setup_logging("info", stream=io.StringIO())  # a command's --log-level: same handler
        logging.getLogger("telegrasp.x").info("shown")
        assert len(root.handlers) == 1
    assert "not shown" not in out.getvalue()
    assert re.fullmatch(r"\d\d:\d\d:\d\d INFO    telegrasp\.x: shown\n", out.getvalue())


def test_a_child_process_names_itself_with_milliseconds() -> None:
    out = io.StringIO()
    with bare_root():
        setup_logging(logging.WARNING, prefix="video-encoder", stream=out)
        logging.getLogger("telegrasp.y").warning("late")
    assert re.fullmatch(r"\d\d:\d\d:\d\d\.\d{3} video-encoder WARNING telegrasp\.y: late\n",
                        out.getvalue())


def test_a_foreign_handler_is_left_alone() -> None:
    foreign = logging.NullHandler()
    with bare_root() as root:
        root.addHandler(foreign)
        root.setLevel(logging.ERROR)
        setup_logging("debug")
        assert root.handlers == [foreign] and root.level == logging.ERROR


def test_a_bad_level_is_refused() -> None:
    with pytest.raises(ValueError, match="choose one of debug, info, warning, error"):
        setup_logging("loud")


def test_a_command_without_a_level_flag_logs_warnings_in_the_one_format() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "telegrasp.lab", "video-view", "127.0.0.1:9", "--seconds", "0.3"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
        env={k: v for k, v in os.environ.items() if k != "TELEGRASP_KEY"},
    )
    assert out.returncode == 0, out.stderr
    assert re.search(r"^\d\d:\d\d:\d\d WARNING +telegrasp\.commander\.video\.receiver: video: "
                     r"no stream at 127\.0\.0\.1:9", out.stderr, re.MULTILINE), out.stderr
