"""The :class:`Mode` protocol and the values every mode's transitions return.

See :mod:`telegrasp.commander.modes`.
"""

from __future__ import annotations

import enum
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar, Union

from telegrasp.commander.fsm import Decision, Reply
from telegrasp.protocol.commands import Command
from telegrasp.protocol.state import RobotState

S = TypeVar("S")


@dataclass(frozen=True, slots=True)
class ScreenChange:
    """The GUI must show ``new`` instead of ``old`` (a substep, or a selection screen)."""

    old: enum.Enum
    new: enum.Enum


Emission = Union[Command, ScreenChange]


@dataclass(frozen=True, slots=True)
class ModeStep(Generic[S]):
    """The new state of a mode and what the transition emits, in order."""

    state: S
    emissions: tuple[Emission, ...] = ()


class Mode(Protocol[S]):
    """The machine behind the blocks, with state type ``S``.

    Blocks are numbered 1..6 as on the screen throughout.
    """

    @property
    def name(self) -> str:
        """``"substep"`` or ``"select"``."""
        ...

    def initial_state(self) -> S:
        """The state at start."""
        ...

    def decide(self, state: S, decision: Decision) -> ModeStep[S]:
        """Apply a decoder outcome (a block, or "no control")."""
        ...

    def on_reply(self, state: S, reply: Reply) -> ModeStep[S]:
        """Apply an executor reply (or a lost command: ``CommandDone(ok=False)``)."""
        ...

    def observe(self, state: S, robot: RobotState) -> ModeStep[S]:
        """Take in the robot's reported state."""
        ...

    def ready(self, state: S) -> bool:
        """Whether a new trial may be announced (time aside)."""
        ...

    def screen(self, state: S) -> Hashable:
        """What the blocks mean now: a decision applies only to the screen it was made on."""
        ...

    def costly(self, state: S) -> frozenset[int]:
        """Blocks whose action cannot be undone now: they need a surer decision."""
        ...

    def awaiting(self, state: S) -> Command | None:
        """The command whose reply the mode waits for (None: none)."""
        ...

    def noted(self, state: S, notice: str) -> S:
        """``state`` with ``notice`` shown to the operator (cleared by the next decision)."""
        ...

    def label(self, state: S) -> str:
        """The substep's or screen's name (markers, trial records, frame logs)."""
        ...

