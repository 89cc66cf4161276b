"""Scheduling priority of the calling thread: deadline work first, bulk work last.

On a loaded machine a thread with a deadline (the GUI's flips, the physics
step) must run when its time comes, ahead of threads whose work can wait a few
milliseconds (an encoder, a recorder).  Linux schedules threads, so the
calling thread's policy or niceness is set without touching the others'.

:func:`raise_priority` asks for the real-time policy ``SCHED_FIFO`` (needs
``CAP_SYS_NICE``, e.g. root or ``setcap cap_sys_nice+ep`` on the interpreter,
or an rtprio limit in ``/etc/security/limits.conf``), else a negative nice
value (needs the same privilege or an ``RLIMIT_NICE``), else keeps what it has;
it returns which it got, for the log.  :func:`lower_priority` raises the
calling thread's nice value, which any process may do.  Neither raises: where
the system refuses, the thread runs as before.
"""

from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger(__name__)

#: SCHED_FIFO priority asked for (1..99; low, so the kernel's own threads still come first).
FIFO_PRIORITY = 10
#: Nice value asked for when SCHED_FIFO is refused.
RAISED_NICE = -10


def _tid() -> int:
    return threading.get_native_id()


def raise_priority(what: str, fifo: bool = True) -> str:
    """Give the calling thread a real-time or raised priority; returns what it got:
    ``"SCHED_FIFO 10"``, ``"nice -10"`` or ``"unchanged"`` (logged at info).

    ``fifo=False`` asks only for the nice value: for a thread that may run without
    sleeping when it falls behind (a physics loop catching up), which at a real-time
    policy would starve every ordinary thread on its core.
    """
    got = "unchanged"
    sched = getattr(os, "sched_setscheduler", None) if fifo else None
    if sched is not None:
        try:
            sched(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))  # 0: this thread
            got = f"SCHED_FIFO {FIFO_PRIORITY}"
        except (OSError, AttributeError):
            pass
    if got == "unchanged" and hasattr(os, "setpriority"):
        try:
            os.setpriority(os.PRIO_PROCESS, _tid(), RAISED_NICE)
            got = f"nice {RAISED_NICE}"
        except OSError:
            pass
    log.info("%s thread priority: %s%s", what, got,
             "" if got != "unchanged" else " (raising it needs CAP_SYS_NICE or an rtprio/"
             "nice limit; see docs/lab.md)")
    return got


def lower_priority(what: str, nice: int = 5) -> int | None:
    """Raise the calling thread's nice value by ``nice``; returns the new value (None where
    the system has no per-thread niceness)."""
    if not hasattr(os, "setpriority"):
        return None
    try:
        tid = _tid()
        value = os.getpriority(os.PRIO_PROCESS, tid) + nice
        os.setpriority(os.PRIO_PROCESS, tid, value)
    except OSError as exc:
        log.debug("%s thread: nice not changed: %s", what, exc)
        return None
    log.debug("%s thread: nice %d", what, value)
    return value
