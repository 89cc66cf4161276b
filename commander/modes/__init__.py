"""The machines behind the blocks: what a decision, a reply and the robot's state do.

A :class:`Mode` is generic in its state type ``S``: the substep mode of Kim et
al. 2023 (:class:`~telegrasp.commander.modes.substep.SubstepMode`, state
:class:`~telegrasp.commander.fsm.FsmState`) or the object-selection mode of
Reichert et al. 2015 (:class:`~telegrasp.commander.modes.selection.SelectMode`,
state :class:`~telegrasp.commander.select.SelectState`).  The trial loop
(:mod:`telegrasp.commander.trials`) and the session
(:mod:`telegrasp.commander.session`) know only this protocol: they never look
inside ``S``.

Every transition returns a :class:`ModeStep`: the new state and what it emits,
in order — commands to send and :class:`ScreenChange` (the GUI shows another
substep or screen).  The modes' own machines (:mod:`telegrasp.commander.fsm`,
:mod:`telegrasp.commander.select`) are pure and table-driven; the classes here
only adapt them to this protocol.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Union

from telegrasp.commander.fsm import BLOCK_TABLE, BlockTable
from telegrasp.commander.modes.base import Emission, Mode, ModeStep, ScreenChange
from telegrasp.commander.modes.selection import SelectMode
from telegrasp.commander.modes.substep import SubstepMode, costly_blocks

__all__ = ["MODES", "AnyMode", "Emission", "Mode", "ModeStep", "ScreenChange", "SelectMode",
           "SubstepMode", "costly_blocks", "make_mode"]

#: One of the modes this package has.
AnyMode = Union[SubstepMode, SelectMode]

#: The modes by name; each is built from the GUI's block table.
MODES: dict[str, Callable[[BlockTable], AnyMode]] = {
    "substep": SubstepMode,
    "select": lambda table: SelectMode(),
}


def make_mode(name: str, table: BlockTable = BLOCK_TABLE) -> AnyMode:
    """The mode called ``name`` (``"substep"`` or ``"select"``).

    Raises
    ------
    ValueError
        Naming the unknown mode.
    """
    try:
        return MODES[name](table)
    except KeyError:
        raise ValueError(f"mode {name!r} is not one of {', '.join(MODES)}") from None
