"""The robot interface the command server drives.

The command server (``protocol.aio.CommandServer``) knows robots only through
:class:`Robot`.  The PyBullet robot implements it; tests use a recording double.

Threading contract: every method is called from the server's event-loop
thread.  ``on_done`` may be called from any thread (a physics thread, say); the
server hands it back to its loop itself.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Callable, Optional

from protocol.commands import Command
from protocol.state import RobotState

__all__ = ["DoneCallback", "Outcome", "Robot", "RobotState"]


@dataclass(frozen=True, slots=True)
class Outcome:
    """How a motion ended.

    Attributes
    ----------
    ok : bool
        The motion completed as commanded.
    reason : str or None
        A reason code from ``protocol/PROTOCOL.md`` when ``ok`` is false
        (``STOPPED``, ``WATCHDOG``, ``GRASP_EMPTY``, ...).
    detail : str
        Free text for logs and humans.
    """

    ok: bool
    reason: Optional[str] = None
    detail: str = ""


DoneCallback = Callable[[Outcome], None]


class Robot(abc.ABC):
    """A robot that executes Table 2 commands."""

    @abc.abstractmethod
    def state(self) -> RobotState:
        """Return the current state (cheap; called for every reply)."""

    @abc.abstractmethod
    def execute(self, command: Command, on_done: DoneCallback) -> Optional[str]:
        """Start ``command``.

        Returns ``None`` when the command was accepted and motion begins; then
        ``on_done`` is called exactly once when it ends.  Returns a reason code
        (``WORKSPACE``, ``IK_MISS``, ``BUSY``, ...) when the command is refused;
        then the robot has not moved and ``on_done`` is never called.
        ``Stop`` is always accepted.
        """

    @abc.abstractmethod
    def hold(self) -> None:
        """Halt any motion at once and hold position and grip (the watchdog)."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources (physics clients, threads)."""
