"""The reason codes of NAKs, drops and failed completions (PROTOCOL.md §8).

One enum for both sides: the executor puts these codes on the wire, the
commander reads them.  ``Reason`` is a :class:`~enum.StrEnum`, so a member is
the code itself (``Reason.BUSY == "BUSY"``) and formats as it.  A robot may add
codes of the same form; the commander treats an unknown code as a failure with
that name.  ``tests/test_reasons.py`` checks this list against §8 exactly.
"""

from __future__ import annotations

import enum


class Reason(enum.StrEnum):
    """A reason code; the comment after each is how it is sent (§8)."""

    MALFORMED = "MALFORMED"  # NAK / drop
    VERSION = "VERSION"  # NAK / drop
    OVERSIZE = "OVERSIZE"  # NAK / drop
    NON_ASCII = "NON_ASCII"  # NAK / drop
    AUTH_REQUIRED = "AUTH_REQUIRED"  # drop
    AUTH = "AUTH"  # drop
    NO_KEY = "NO_KEY"  # NAK
    EPOCH = "EPOCH"  # NAK
    STALE = "STALE"  # NAK / drop
    TOO_MANY_SESSIONS = "TOO_MANY_SESSIONS"  # NAK / drop (heartbeat)
    BAD_BODY = "BAD_BODY"  # NAK
    OUT_OF_RANGE = "OUT_OF_RANGE"  # NAK
    WORKSPACE = "WORKSPACE"  # NAK
    IK_MISS = "IK_MISS"  # NAK / DONE
    BUSY = "BUSY"  # NAK
    ROBOT_ERROR = "ROBOT_ERROR"  # NAK
    STALLED = "STALLED"  # NAK
    CLOSED = "CLOSED"  # NAK
    STOPPED = "STOPPED"  # DONE / NAK
    WATCHDOG = "WATCHDOG"  # DONE / NAK
    BLOCKED = "BLOCKED"  # DONE
    GRASP_EMPTY = "GRASP_EMPTY"  # DONE
    CRUSHED = "CRUSHED"  # DONE
    UNSUPPORTED = "UNSUPPORTED"  # NAK
    NO_OBJECT = "NO_OBJECT"  # NAK
    NO_BOX = "NO_BOX"  # NAK
    NOT_HOLDING = "NOT_HOLDING"  # NAK
    HOLDING = "HOLDING"  # NAK
    PLAN_FAILED = "PLAN_FAILED"  # DONE
    INTERNAL = "INTERNAL"  # DONE
    EXECUTOR_RESTARTED = "EXECUTOR_RESTARTED"  # commander only
    UNREPORTED = "UNREPORTED"  # commander only
