"""The substep mode (Kim et al. 2023): the substep FSM of :mod:`telegrasp.commander.fsm`."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from telegrasp.commander import fsm
from telegrasp.commander.fsm import BlockTable, FsmState, Substep
from telegrasp.commander.modes.base import Emission, ModeStep, ScreenChange
from telegrasp.protocol.commands import Command
from telegrasp.protocol.state import RobotState


def _adapt(step: fsm.Step) -> ModeStep[FsmState]:
    """The FSM's step as a :class:`ModeStep` (a substep change becomes a screen change)."""
    out: list[Emission] = [ScreenChange(e.old, e.new) if isinstance(e, fsm.SubstepChanged)
                           else e for e in step.emissions]
    return ModeStep(step.state, tuple(out))


def costly_blocks(state: FsmState, table: BlockTable = fsm.BLOCK_TABLE) -> frozenset[int]:
    """The substep mode's blocks whose action cannot be undone in ``state`` (1..6): the
    release over the box substep (a wrong one drops the object wherever the hand is)."""
    if state.substep is not Substep.TO_BOX:
        return frozenset()
    return frozenset(b for b in fsm.BLOCKS
                     if isinstance(fsm.action_for(state.substep, b, table), fsm.ReleaseHeld))


@dataclass(frozen=True)
class SubstepMode:
    """Kim et al. 2023: the substep FSM with block table ``table`` (the GUI's, so the
    commands are the arrows drawn)."""

    table: BlockTable = field(default_factory=lambda: fsm.BLOCK_TABLE)
    name: str = "substep"

    def initial_state(self) -> FsmState:
        return fsm.initial_state()

    def decide(self, state: FsmState, decision: fsm.Decision) -> ModeStep[FsmState]:
        return _adapt(fsm.decide(state, decision, self.table))

    def on_reply(self, state: FsmState, reply: fsm.Reply) -> ModeStep[FsmState]:
        return _adapt(fsm.on_reply(state, reply))

    def observe(self, state: FsmState, robot: RobotState) -> ModeStep[FsmState]:
        return ModeStep(state)  # the operator reads the robot's state; the FSM does not

    def ready(self, state: FsmState) -> bool:
        return state.awaiting is None  # the robot answered (a grasp after its ascent)

    def screen(self, state: FsmState) -> Substep:
        return state.substep

    def costly(self, state: FsmState) -> frozenset[int]:
        """The release block over the box (:func:`costly_blocks`)."""
        return costly_blocks(state, self.table)

    def awaiting(self, state: FsmState) -> Command | None:
        return state.awaiting

    def noted(self, state: FsmState, notice: str) -> FsmState:
        return replace(state, notice=notice)

    def label(self, state: FsmState) -> str:
        return state.substep.value
