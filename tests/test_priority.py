"""Thread priorities: the display thread asks for real-time priority, bulk work steps back."""

from __future__ import annotations

import os
import threading

import pytest
from telegrasp.shared.priority import lower_priority, raise_priority


def _in_thread(fn):  # type: ignore[no-untyped-def]
    out: dict[str, object] = {}

    def run() -> None:
        out["got"] = fn()
        out["nice"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        out["policy"] = os.sched_getscheduler(0)

    t = threading.Thread(target=run)
    t.start()
    t.join()
    return out


def test_lowering_changes_only_the_calling_thread() -> None:
    before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    got = _in_thread(lambda: lower_priority("test", 3))
    assert got["got"] == got["nice"] == min(before + 3, 19)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == before


def test_raising_reports_what_it_got_and_never_raises(caplog: pytest.LogCaptureFixture) -> None:
    import logging

    caplog.set_level(logging.INFO, logger="telegrasp.shared.priority")
    got = _in_thread(lambda: raise_priority("test"))
    assert got["got"] in ("SCHED_FIFO 10", "nice -10", "unchanged")
    if got["got"] == "SCHED_FIFO 10":
        assert got["policy"] == os.SCHED_FIFO
    elif got["got"] == "nice -10":
        assert got["nice"] == -10
    assert f"test thread priority: {got['got']}" in caplog.text
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # this thread is as it was


def test_refused_everywhere_the_thread_runs_as_before(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "setpriority", refuse)
    assert raise_priority("test") == "unchanged"
    assert lower_priority("test") is None


def test_without_fifo_only_the_nice_value_is_asked_for() -> None:
    got = _in_thread(lambda: raise_priority("test", fifo=False))
    assert got["got"] in ("nice -10", "unchanged")
    assert got["policy"] == os.SCHED_OTHER
