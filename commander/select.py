"""The object-selection mode (Reichert et al. 2015): choose an object, the robot grasps it.

The second mode beside the substep mode of :mod:`telegrasp.commander.fsm`.  The executor's
own perception reports object candidates and boxes as markers in its replies
(PROTOCOL.md §4.1: id, pixel position in its video, table position).  The
commander gives each candidate one of its six blocks; the GUI draws a mark in
that block's colour with its number beside the object in the video; a decision
on the block sends ``[A,G,id]`` and the executor plans and executes the grasp
itself.  The boxes are then offered the same way and a decision sends
``[A,P,box]``.

Pure and table-driven, like :mod:`telegrasp.commander.fsm`: no I/O, no clock.  The
tables are the whole behaviour:

* :data:`ROLE_TABLE` maps ``(screen, paged, block)`` to the block's
  :data:`Role` — a candidate slot of the page shown, "next page", "stop", or
  nothing;
* :data:`REPLY_TABLE` maps ``(screen, reply kind, holding)`` to the screen
  after the executor answered the awaited command (whether the hand holds an
  object decides where the operator goes on: a grasp halted after the lift
  still holds it; a grasp's ``DONE ok`` always holds, a place's never does,
  whatever the reported flag says in that moment).

A key missing from either table raises :class:`SelectTableError`.

Screens and blocks
------------------
==========  ===================  ===================  ===========  ===========
block       objects / boxes      objects / boxes      grasping,    stopping
            (up to 6)            (paged, > 6)         placing
==========  ===================  ===================  ===========  ===========
1 top       candidate 1          candidate 1          go on        ·
2 left      candidate 2          candidate 2          ·            ·
3 right     candidate 3          candidate 3          ·            ·
4 bottom    candidate 4          candidate 4          ·            ·
5 up-right  candidate 6          next page            stop         ·
6 up-left   candidate 5          candidate 5          ·            ·
==========  ===================  ===================  ===========  ===========

The upper-right block does the screen's special action, as "next" does in the
substep mode; it is the last to get a candidate.  A page shows six candidates
when they all fit, else five and "next page" (which wraps around to the
first page).  While the robot grasps or places on its own, a trial still runs
and the upper-right block is "stop" (``[S]``), so a wrong selection can be
halted; the top block is "go on" (sends nothing): an operator content with the
motion looks there, because a decoder without a reliable "no control" outcome
decides *some* block for a gaze at nothing, and one in six of those would be
"stop".  After ``[S]`` nothing is offered until the robot reports the halted
motion ended.

Block assignment follows the executor's ids, never positions in its list: a
candidate keeps its slot (block and page) while it stays in the list, a
vanished one leaves its slot empty (drawn dotted) and a new one takes the first
empty slot or goes at the end.  Empty slots at the end are dropped, and the
slots are closed up when all candidates fit on one page again.

No markers
----------
When the executor reports no candidates at all (``objects`` is None: it has no
autonomous mode, PROTOCOL.md §4.1) every block is unassigned and
:func:`status` says so; nothing is ever sent.  An empty list (``obj=-``) means
every object has been put away.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace
from typing import Final, Mapping, Union

from telegrasp.commander.fsm import (
    BLOCKS,
    Decision,
    NoControl,
    Reply,
    ReplyKind,
    Unassigned,
    reply_kind,
)
from telegrasp.protocol.commands import MAX_BOX_ID, AutoGrasp, AutoPlace, Command, Stop
from telegrasp.protocol.state import Marker, RobotState

#: Blocks in the order candidates fill them (the upper-right one last: it is "next page").
BLOCK_ORDER: Final[tuple[int, ...]] = (1, 2, 3, 4, 6, 5)
#: The block of "next page" and "stop".
NEXT_BLOCK: Final[int] = 5
#: The block of "go on" while the robot works (the operator looks here to let it).
GO_ON_BLOCK: Final[int] = 1
#: Candidates per page when they do not all fit on one.
PAGE_SIZE: Final[int] = len(BLOCK_ORDER) - 1


class SelectTableError(KeyError):
    """A (screen, ...) key that the tables do not define."""


class Screen(enum.Enum):
    """What the selection mode shows."""

    OBJECTS = "objects"  # choose an object to grasp
    GRASPING = "grasping"  # [A,G,id] runs: the robot plans, grasps and lifts
    BOXES = "boxes"  # choose the box for the held object
    PLACING = "placing"  # [A,P,box] runs: the robot carries and releases
    STOPPING = "stopping"  # [S] sent: waiting for the halted motion's end


# --------------------------------------------------------------------------
# Roles (the table's values) and actions (what a block does with the state's markers).


@dataclass(frozen=True, slots=True)
class Slot:
    """Candidate ``index`` (0-based) of the page shown."""

    index: int


@dataclass(frozen=True, slots=True)
class NextPage:
    """Show the next page of candidates (wraps around)."""


@dataclass(frozen=True, slots=True)
class StopMotion:
    """Halt the robot's autonomous motion: ``[S]``."""


@dataclass(frozen=True, slots=True)
class GoOn:
    """Let the robot's autonomous motion go on: sends nothing.

    The operator content with what the robot does looks here rather than at
    nothing: a decoder without a reliable "no control" outcome then decides
    this block, not a random one that might be "stop".
    """


Role = Union[Slot, NextPage, StopMotion, GoOn, Unassigned]


@dataclass(frozen=True, slots=True)
class PickObject:
    """Grasp candidate ``marker`` autonomously: ``[A,G,id]``."""

    marker: Marker


@dataclass(frozen=True, slots=True)
class PickBox:
    """Put the held object into box ``marker``: ``[A,P,id]``."""

    marker: Marker


Action = Union[PickObject, PickBox, NextPage, StopMotion, GoOn, Unassigned]

_U = Unassigned()
S = Screen


def _choosing(paged: bool) -> dict[int, Role]:
    roles: dict[int, Role] = {b: Slot(k) for k, b in enumerate(BLOCK_ORDER)}
    if paged:
        roles[NEXT_BLOCK] = NextPage()
    return roles


#: (screen, paged, block) -> role.
ROLE_TABLE: Final[Mapping[tuple[Screen, bool, int], Role]] = {
    **{(s, p, b): r for s in (S.OBJECTS, S.BOXES) for p in (False, True)
       for b, r in _choosing(p).items()},
    **{(s, p, b): (StopMotion() if b == NEXT_BLOCK else GoOn() if b == GO_ON_BLOCK else _U)
       for s in (S.GRASPING, S.PLACING) for p in (False, True) for b in BLOCKS},
    **{(S.STOPPING, p, b): _U for p in (False, True) for b in BLOCKS},
}

#: Screen after the reply to the awaited command, per (screen, kind, holding).
REPLY_TABLE: Final[Mapping[tuple[Screen, ReplyKind, bool], Screen]] = {
    # Whatever the answer, a hand that holds something goes on to the boxes, an
    # empty one back to the objects: a grasp refused (NO_OBJECT), failed
    # (PLAN_FAILED, GRASP_EMPTY) or halted before the lift is chosen again; one
    # halted after the lift holds the object; a place halted on the way still holds it.
    **{(s, k, h): (S.BOXES if h else S.OBJECTS)
       for s in (S.GRASPING, S.PLACING, S.STOPPING) for k in ReplyKind for h in (False, True)},
}


# --------------------------------------------------------------------------
# Inputs and outputs.


@dataclass(frozen=True, slots=True)
class ScreenChanged:
    """The GUI must show ``new``."""

    old: Screen
    new: Screen


Emission = Union[AutoGrasp, AutoPlace, Stop, ScreenChanged]


@dataclass(frozen=True, slots=True)
class SelectState:
    """Everything the selection mode remembers.

    Attributes
    ----------
    screen : Screen
    objects, boxes : tuple of Marker or None
        The markers the executor reported last (``None``: not reported).
    object_slots, box_slots : tuple of int or None
        Candidate ids in slot order (``None``: an empty slot); page ``p`` shows
        the slots ``p * PAGE_SIZE ...`` (all of them when they fit on one page).
    page : int
        The page shown (0-based).
    holding : bool
        The robot reported an object in its hand.
    held : int or None
        Id of the candidate grasped last while the hand holds it.
    awaiting : Command or None
        The last autonomous command emitted whose reply has not arrived.
    last_placed : tuple of (int or None, int) or None
        The object id (None: unknown) and box of the last place that ended ok.
    notice : str or None
        A short message for the operator, cleared by the next decision.
    """

    screen: Screen = Screen.OBJECTS
    objects: tuple[Marker, ...] | None = None
    boxes: tuple[Marker, ...] | None = None
    object_slots: tuple[int | None, ...] = ()
    box_slots: tuple[int | None, ...] = ()
    page: int = 0
    holding: bool = False
    held: int | None = None
    awaiting: Command | None = None
    last_placed: tuple[int | None, int] | None = None
    notice: str | None = None


@dataclass(frozen=True, slots=True)
class Step:
    """The new state and what it emits, in order."""

    state: SelectState
    emissions: tuple[Emission, ...]


def initial_state() -> SelectState:
    """The state at start: the object screen, no markers known yet."""
    return SelectState()


# --------------------------------------------------------------------------
# Slots and pages.


def _reslot(slots: tuple[int | None, ...], ids: list[int]) -> tuple[int | None, ...]:
    """``slots`` updated to hold exactly ``ids``, each known id keeping its slot."""
    present = set(ids)
    out: list[int | None] = [i if i in present else None for i in slots]
    known = {i for i in out if i is not None}
    for i in sorted(present - known):  # new ids: the first empty slot, else at the end
        try:
            out[out.index(None)] = i
        except ValueError:
            out.append(i)
    while out and out[-1] is None:
        out.pop()
    if len(out) > len(BLOCK_ORDER) and len(present) <= len(BLOCK_ORDER):
        out = [i for i in out if i is not None]  # all fit on one page again: close up
    return tuple(out)


def shows_boxes(state: SelectState) -> bool:
    """The screen is about boxes (choosing one, or placing in one), not objects."""
    return state.screen in (S.BOXES, S.PLACING) or (
        state.screen is S.STOPPING and isinstance(state.awaiting, AutoPlace))


def _slots(state: SelectState) -> tuple[int | None, ...]:
    return state.box_slots if shows_boxes(state) else state.object_slots


def _paged(slots: tuple[int | None, ...]) -> bool:
    return len(slots) > len(BLOCK_ORDER)


def page_count(slots: tuple[int | None, ...]) -> int:
    """Number of pages ``slots`` fill (1 when they fit on one, also when empty)."""
    if not _paged(slots):
        return 1
    return -(-len(slots) // PAGE_SIZE)


def page_slots(slots: tuple[int | None, ...], page: int) -> tuple[int | None, ...]:
    """The ids (or empty slots) page ``page`` shows, in block order."""
    if not _paged(slots):
        return slots
    return slots[page * PAGE_SIZE:(page + 1) * PAGE_SIZE]


def page_slots_of(state: SelectState) -> tuple[int | None, ...]:
    """All the slots of the screen's kind (objects, or boxes while choosing or placing one)."""
    return _slots(state)


def _markers(state: SelectState) -> dict[int, Marker]:
    ms = state.boxes if shows_boxes(state) else state.objects
    return {m.id: m for m in ms or ()}


def _role(screen: Screen, paged: bool, block: int) -> Role:
    try:
        return ROLE_TABLE[(screen, paged, block)]
    except KeyError:
        raise SelectTableError(
            f"no role for block {block!r} on screen {screen.value!r} "
            f"(blocks are {BLOCKS[0]}..{BLOCKS[-1]})") from None


def action_for(state: SelectState, block: int) -> Action:
    """What a decision on ``block`` does in ``state``.

    Raises
    ------
    SelectTableError
        For a block number the table does not know.
    """
    slots = _slots(state)
    role = _role(state.screen, _paged(slots), block)
    if isinstance(role, Slot):
        shown = page_slots(slots, state.page)
        mid = shown[role.index] if role.index < len(shown) else None
        marker = _markers(state).get(mid) if mid is not None else None
        if marker is None:
            return _U
        return PickBox(marker) if state.screen is S.BOXES else PickObject(marker)
    return role


def assignments(state: SelectState) -> tuple[Action, ...]:
    """The actions of blocks 1..6 in ``state`` (what the GUI draws)."""
    return tuple(action_for(state, b) for b in BLOCKS)


def block_of(state: SelectState, marker_id: int) -> int | None:
    """The block that selects candidate ``marker_id`` on the page shown (None: not shown)."""
    for b, a in zip(BLOCKS, assignments(state), strict=True):
        if isinstance(a, (PickObject, PickBox)) and a.marker.id == marker_id:
            return b
    return None


def page_of(state: SelectState, marker_id: int) -> int | None:
    """The page holding candidate ``marker_id`` of the screen's kind (None: not listed)."""
    slots = _slots(state)
    if marker_id not in slots:
        return None
    k = slots.index(marker_id)
    return k // PAGE_SIZE if _paged(slots) else 0


def status(state: SelectState) -> str | None:
    """Why nothing can be chosen, for the GUI's status line (None when all is well)."""
    if state.screen is S.OBJECTS:
        if state.objects is None:
            return "executor reports no objects: it has no autonomous mode"
        if not state.objects:
            return "no objects on the table"
    if state.screen is S.BOXES:
        if state.boxes is None:
            return "executor reports no boxes: it has no autonomous mode"
        if not [m for m in state.boxes if m.id <= MAX_BOX_ID]:
            return "no boxes to put the object in"
    return None


# --------------------------------------------------------------------------
# Transitions.


def _goto(state: SelectState, target: Screen, new: SelectState | None = None) -> Step:
    new = replace(new if new is not None else state, screen=target)
    if target is state.screen:
        return Step(new, ())
    return Step(replace(new, page=0), (ScreenChanged(state.screen, target),))


def decide(state: SelectState, decision: Decision) -> Step:
    """Apply one decoder outcome.

    Raises
    ------
    SelectTableError
        For a block number the table does not know.
    """
    state = replace(state, notice=None)
    if isinstance(decision, NoControl):
        return Step(state, ())
    action = action_for(state, decision.block)
    if isinstance(action, PickObject):
        cmd: AutoGrasp | AutoPlace = AutoGrasp(action.marker.id)
        step = _goto(state, S.GRASPING, replace(state, awaiting=cmd))
        return Step(step.state, (cmd, *step.emissions))
    if isinstance(action, PickBox):
        cmd = AutoPlace(action.marker.id)
        step = _goto(state, S.PLACING, replace(state, awaiting=cmd))
        return Step(step.state, (cmd, *step.emissions))
    if isinstance(action, NextPage):
        n = page_count(_slots(state))
        return Step(replace(state, page=(state.page + 1) % n), ())
    if isinstance(action, StopMotion):
        stop = Stop()
        step = _goto(state, S.STOPPING)
        return Step(step.state, (stop, *step.emissions))
    return Step(state, ())


def _reply_target(screen: Screen, kind: ReplyKind, holding: bool) -> Screen:
    try:
        return REPLY_TABLE[(screen, kind, holding)]
    except KeyError:
        raise SelectTableError(
            f"no reply transition for {kind.value!r} on screen {screen.value!r}") from None


def on_reply(state: SelectState, reply: Reply) -> Step:
    """Apply one executor reply (the robot state it carried is :func:`observe`'d first).

    A reply to the awaited command moves the machine per :data:`REPLY_TABLE`;
    a reply to any other (the ``[S]`` itself, an older command) only sets the
    notice.  A refusal or failure always sets the notice.
    """
    kind = reply_kind(reply)
    notice = state.notice
    if kind is not ReplyKind.DONE:
        notice = f"{kind.value} {reply.command}: {reply.reason or 'unknown'}"
    if reply.command != state.awaiting or isinstance(reply.command, Stop):
        return Step(replace(state, notice=notice), ())
    new = replace(state, awaiting=None, notice=notice)
    cmd = reply.command
    # A completed grasp holds its object and a completed place let it go
    # (PROTOCOL.md §2.1: DONE ok means exactly that); the reported flag, read
    # from finger contacts, can lag the completion by a moment, and trusting it
    # sent the operator back to the objects with the object in the hand.
    holding = state.holding
    if kind is ReplyKind.DONE and isinstance(cmd, AutoGrasp):
        holding = True
    elif kind is ReplyKind.DONE and isinstance(cmd, AutoPlace):
        holding = False
    if isinstance(cmd, AutoGrasp):
        new = replace(new, held=cmd.obj if holding else None)
    elif isinstance(cmd, AutoPlace) and kind is ReplyKind.DONE and not holding:
        new = replace(new, last_placed=(state.held, cmd.box), held=None)
    if not holding:
        new = replace(new, held=None)
    return _goto(state, _reply_target(state.screen, kind, holding), new)


#: A reported marker that moved less than this (pixels, and mm on the table) since the
#: last report keeps its old value: perception jitter must not redraw the GUI's symbol
#: layer on every reply (a rebuild costs a display frame at 1080p).
JITTER_PX: Final[int] = 3
JITTER_MM: Final[int] = 5


def _steady(old: tuple[Marker, ...] | None, new: tuple[Marker, ...] | None
            ) -> tuple[Marker, ...] | None:
    """``new`` with each marker that barely moved replaced by its ``old`` value."""
    if old is None or new is None:
        return new
    before = {m.id: m for m in old}
    out = []
    for m in new:
        o = before.get(m.id)
        if o is not None and abs(o.u - m.u) <= JITTER_PX and abs(o.v - m.v) <= JITTER_PX \
                and abs(o.x_mm - m.x_mm) <= JITTER_MM and abs(o.y_mm - m.y_mm) <= JITTER_MM:
            m = o
        out.append(m)
    out_t = tuple(out)
    return old if out_t == old else out_t


def observe(state: SelectState, robot: RobotState) -> Step:
    """Take in the robot state of a reply: the markers and whether the hand holds something.

    The slots follow the new lists by id; a marker that moved no more than
    :data:`JITTER_PX` / :data:`JITTER_MM` keeps its old value.  While nothing is
    awaited, the screen follows the hand: holding something means the boxes are offered, an empty
    hand the objects (the session may begin with an object in the hand).
    """
    objects = _steady(state.objects, robot.objects)
    boxes = _steady(state.boxes, None if robot.boxes is None else tuple(
        m for m in robot.boxes if m.id <= MAX_BOX_ID))  # [A,P,n] names 1..9 only
    new = replace(
        state, objects=objects, boxes=boxes, holding=robot.holding,
        object_slots=_reslot(state.object_slots, [m.id for m in objects or ()]),
        box_slots=_reslot(state.box_slots, [m.id for m in boxes or ()]))
    if new.page >= page_count(_slots(new)):
        new = replace(new, page=0)
    if new.awaiting is None:
        if new.screen is S.OBJECTS and robot.holding:
            return _goto(new, S.BOXES)
        if new.screen is S.BOXES and not robot.holding:
            return _goto(new, S.OBJECTS, replace(new, held=None))
    return Step(new, ())


def describe_action(action: Action) -> str:
    """A short human label of ``action``."""
    if isinstance(action, PickObject):
        return f"object {action.marker.id} {AutoGrasp(action.marker.id)}"
    if isinstance(action, PickBox):
        return f"box {action.marker.id} {AutoPlace(action.marker.id)}"
    if isinstance(action, NextPage):
        return "next page"
    if isinstance(action, StopMotion):
        return "stop [S]"
    if isinstance(action, GoOn):
        return "go on"
    return "unassigned"


def role_table() -> str:
    """The block roles of every screen as a Markdown table, from :data:`ROLE_TABLE`."""
    def label(role: Role) -> str:
        if isinstance(role, Slot):
            return f"candidate {role.index + 1}"
        if isinstance(role, NextPage):
            return "next page"
        if isinstance(role, StopMotion):
            return "stop `[S]`"
        if isinstance(role, GoOn):
            return "go on"
        return "·"
    cols = [(S.OBJECTS, False), (S.OBJECTS, True), (S.GRASPING, False), (S.BOXES, False),
            (S.BOXES, True), (S.PLACING, False), (S.STOPPING, False)]
    head = [f"{s.value}{' (paged)' if p else ''}" for s, p in cols]
    lines = ["| block | " + " | ".join(head) + " |", "|---|" + "---|" * len(cols)]
    for b in BLOCKS:
        lines.append(f"| {b} | " + " | ".join(label(_role(s, p, b)) for s, p in cols) + " |")
    return "\n".join(lines) + "\n"
