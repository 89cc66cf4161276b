"""The object-selection mode (Reichert et al. 2015): :mod:`telegrasp.commander.select`."""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass, replace

from telegrasp.commander import fsm, select
from telegrasp.commander.modes.base import Emission, ModeStep, ScreenChange
from telegrasp.commander.select import Screen, SelectState
from telegrasp.protocol.commands import Command
from telegrasp.protocol.state import RobotState


def _adapt(step: select.Step) -> ModeStep[SelectState]:
    """The selection machine's step as a :class:`ModeStep`."""
    out: list[Emission] = [ScreenChange(e.old, e.new) if isinstance(e, select.ScreenChanged)
                           else e for e in step.emissions]
    return ModeStep(step.state, tuple(out))


@dataclass(frozen=True)
class SelectMode:
    """Object selection and autonomous grasps; trials go on while the robot works, so
    that its stop block can be chosen."""

    name: str = "select"

    def initial_state(self) -> SelectState:
        return select.initial_state()

    def decide(self, state: SelectState, decision: fsm.Decision) -> ModeStep[SelectState]:
        return _adapt(select.decide(state, decision))

    def on_reply(self, state: SelectState, reply: fsm.Reply) -> ModeStep[SelectState]:
        return _adapt(select.on_reply(state, reply))

    def observe(self, state: SelectState, robot: RobotState) -> ModeStep[SelectState]:
        return _adapt(select.observe(state, robot))

    def ready(self, state: SelectState) -> bool:
        # trials go on while the robot works on its own: the stop block is offered
        return state.awaiting is None or state.screen in (Screen.GRASPING, Screen.PLACING)

    def screen(self, state: SelectState) -> Hashable:
        if state.screen not in (Screen.OBJECTS, Screen.BOXES):
            # stop and go on keep their blocks while the robot works, whatever the markers
            return state.screen
        return (state.screen, state.page, state.object_slots if state.screen is
                Screen.OBJECTS else state.box_slots)

    def costly(self, state: SelectState) -> frozenset[int]:
        """The box blocks on the boxes screen: the object put into a wrong box stays there
        (a stop comes too late more often than not: a place takes 5-8 s, a trial 3-4 s)."""
        if state.screen is not Screen.BOXES:
            return frozenset()
        return frozenset(b for b in fsm.BLOCKS
                         if isinstance(select.action_for(state, b), select.PickBox))

    def awaiting(self, state: SelectState) -> Command | None:
        return state.awaiting

    def noted(self, state: SelectState, notice: str) -> SelectState:
        return replace(state, notice=notice)

    def label(self, state: SelectState) -> str:
        return f"select_{state.screen.value}"
