"""The substep state machine of the tele-grasp (Kim et al. 2023, Figs. 4 and 8).

Pure and table-driven: no I/O, no clock, no threads.  Two tables are the whole
behaviour:

* :data:`BLOCK_TABLE` maps ``(substep, block)`` to the :class:`Action` a
  decision on that block performs (send a Table 2 command, change substep,
  pre-shape, grasp, release, or nothing for an unassigned block);
* :data:`REPLY_TABLE` maps ``(substep, reply kind)`` to the substep the
  machine moves to when the executor answers the command it is waiting for
  (a refused move, the end of the automatic ascent, a failed grasp).

A key missing from either table raises :class:`FsmTableError`; nothing falls
through to a default.  The GUI's symbols (:mod:`telegrasp.commander.gui`) and the
README's state diagram (:func:`mermaid_diagram`) are generated from the same
tables.

Block assignment
----------------
Blocks are numbered 1..6 as on the screen and keep their place and frequency
in every substep (``configs/blocks.toml``): 1 top, 2 left, 3 right, 4 bottom of
a diamond in the middle of the screen, 5 upper right, 6 upper left.

The four diamond blocks move the gripper in the direction of the screen they
sit in (block 1 "up" on the screen, i.e. away from the camera; block 3 to the
right of the picture), so the arrow an operator looks at is the motion the
video will show.  Which table axis that is depends on where the executor's
camera stands: :class:`ScreenAxes` holds the mapping (by default that of the
executor's default camera, which looks at the table from its +x, -y corner:
screen right is +y, screen up is -x) and :func:`block_table` builds the table
for it; :data:`BLOCK_TABLE` is the one for the default camera.

==========  ===========  ===========  ===========  ==============  ===========
block       translate    posture      descend      grip force      to box
==========  ===========  ===========  ===========  ==============  ===========
1 top       up 50 mm     three-finger ·            level 2 (mid)   up 100 mm
2 left      left 50 mm   parallel     ·            level 1 (tail)  left 100 mm
3 right     right 50 mm  pinch        next         level 2 (mid)   right 100 mm
4 bottom    down 50 mm   envelope     ·            level 3 (head)  down 100 mm
5 up-right  next         next         z -50 mm     ·               release
6 up-left   ·            previous     previous     previous        ·
==========  ===========  ===========  ===========  ==============  ===========

(``·`` = unassigned: drawn dotted, a decision on it sends nothing.)  The
descend block is the upper-right one, as in the paper (§2.2).  The clockwise
force arrow runs left → top → right → bottom, so its tail (minimum force) is at
block 2, its head (maximum) at block 4 and blocks 1 and 3 lie in the middle.
Grip force has a "previous" block (the paper's flowchart allows going back only
during the 3D movement; without it an operator who entered the substep too high
above the object could only grasp air).  While the hand grasps and ascends on
its own (``ASCENDING``) and while it releases (``RELEASING``) every block is
unassigned.

Executor replies
----------------
The machine remembers the last command it emitted (``awaiting``).  A reply to
that command moves it per :data:`REPLY_TABLE`; a reply to any other (older)
command changes only the notice shown to the operator.  The grasp's reply
arrives when the automatic ascent has ended:

* done, ok           → ``TO_BOX``;
* done, failed       → ``DESCEND`` (the hand went up empty: descend again, or
  go back to posture / translate);
* refused            → ``GRIP_FORCE`` (nothing moved: choose again).

The release's reply: ok → ``TRANSLATE`` (next object); failed or refused →
``TO_BOX``.  A lost link is reported by the caller as
``CommandDone(command, ok=False, reason="LOST")``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace
from typing import Final, Mapping, Union

from telegrasp.protocol.commands import Axis, Command, Grasp, Posture, Release, Translate

#: Number of flickering blocks; blocks are numbered 1..N_BLOCKS.
N_BLOCKS: Final[int] = 6
BLOCKS: Final[tuple[int, ...]] = tuple(range(1, N_BLOCKS + 1))


#: Step sizes of Kim et al. §2.3.1: 5 cm to reach the object, 10 cm to the box.
APPROACH_STEP_MM: Final[int] = 50
BOX_STEP_MM: Final[int] = 100
DESCEND_STEP_MM: Final[int] = 50


class FsmTableError(KeyError):
    """A (substep, block) or (substep, reply) pair that the tables do not define."""


class Substep(enum.Enum):
    """The substeps of Fig. 8, plus the two states that wait for the robot."""

    TRANSLATE = "translate"
    POSTURE = "posture"
    DESCEND = "descend"
    GRIP_FORCE = "grip_force"
    ASCENDING = "ascending"
    TO_BOX = "to_box"
    RELEASING = "releasing"


class ReplyKind(enum.Enum):
    """How the executor answered a command."""

    DONE = "done"
    FAILED = "failed"
    REFUSED = "refused"


# --------------------------------------------------------------------------
# Actions: the values of BLOCK_TABLE.


# Each action knows what it does to a state (``apply``), so performing a table
# entry is one call, not a chain of type tests.  ``state`` has its notice
# already cleared.


@dataclass(frozen=True, slots=True)
class Send:
    """Send a fixed command (a translation or the descent).

    ``direction`` is where the motion goes on the screen ("up", "down",
    "left", "right"; "lower" for the descent); the GUI's arrow points there.
    """

    command: Translate
    direction: str

    def apply(self, state: FsmState) -> Step:
        return Step(replace(state, awaiting=self.command), (self.command,))


@dataclass(frozen=True, slots=True)
class Goto:
    """Change substep ("next step" / "previous step"); sends nothing."""

    target: Substep
    label: str

    def apply(self, state: FsmState) -> Step:
        return _goto(state, self.target)


@dataclass(frozen=True, slots=True)
class PreShape:
    """Choose a posture: the hand pre-shapes, ``[O,R,P,0]``."""

    posture: Posture

    def apply(self, state: FsmState) -> Step:
        shape = Release(self.posture)
        return Step(replace(state, posture=self.posture, awaiting=shape), (shape,))


@dataclass(frozen=True, slots=True)
class GraspAt:
    """Grasp in the chosen posture at grip ``level``; the robot then ascends."""

    level: int

    def apply(self, state: FsmState) -> Step:
        grasp = Grasp(state.posture, self.level)
        step = _goto(state, Substep.ASCENDING, replace(state, awaiting=grasp))
        return Step(step.state, (grasp, *step.emissions))


@dataclass(frozen=True, slots=True)
class ReleaseHeld:
    """Open the hand into the chosen posture's open shape over the box."""

    def apply(self, state: FsmState) -> Step:
        release = Release(state.posture)
        step = _goto(state, Substep.RELEASING, replace(state, awaiting=release))
        return Step(step.state, (release, *step.emissions))


@dataclass(frozen=True, slots=True)
class Unassigned:
    """A block with no command in this substep (drawn dotted)."""

    def apply(self, state: FsmState) -> Step:
        return Step(state, ())


Action = Union[Send, Goto, PreShape, GraspAt, ReleaseHeld, Unassigned]


# --------------------------------------------------------------------------
# Inputs.


@dataclass(frozen=True, slots=True)
class BlockDecided:
    """The decoder chose ``block`` (1..N_BLOCKS)."""

    block: int


@dataclass(frozen=True, slots=True)
class NoControl:
    """The decoder found no block attended ("no control"): nothing is sent."""


@dataclass(frozen=True, slots=True)
class CommandRefused:
    """The executor refused ``command`` (it did not move); ``reason`` is its code."""

    command: Command
    reason: str


@dataclass(frozen=True, slots=True)
class CommandDone:
    """The motion of ``command`` ended; ``ok`` false with a ``reason`` if it failed.

    For a grasp this arrives after the automatic ascent.
    """

    command: Command
    ok: bool
    reason: str | None = None


Decision = Union[BlockDecided, NoControl]
Reply = Union[CommandRefused, CommandDone]


# --------------------------------------------------------------------------
# Outputs.


@dataclass(frozen=True, slots=True)
class SubstepChanged:
    """The GUI must show ``new`` (its symbols, indicator colour and caption)."""

    old: Substep
    new: Substep


Emission = Union[Translate, Grasp, Release, SubstepChanged]


@dataclass(frozen=True, slots=True)
class FsmState:
    """Everything the machine remembers.

    Attributes
    ----------
    substep : Substep
        The substep shown.
    posture : Posture
        The posture chosen last (used by grasp and release).
    awaiting : Command or None
        The last command emitted whose reply has not arrived.
    notice : str or None
        A short message for the operator (a refusal or failure), cleared by the
        next decision.
    """

    substep: Substep = Substep.TRANSLATE
    posture: Posture = Posture.THREE_FINGER
    awaiting: Command | None = None
    notice: str | None = None


@dataclass(frozen=True, slots=True)
class Step:
    """The result of one input: the new state and what it emits, in order.

    ``emissions`` is empty for an unassigned block, a "no control" outcome or
    a reply that changes nothing.
    """

    state: FsmState
    emissions: tuple[Emission, ...]


# --------------------------------------------------------------------------
# Screen directions and table axes.

#: Screen directions of the moves, as (dx, dy) with y pointing down the screen.
SCREEN_VECTOR: Final[Mapping[str, tuple[int, int]]] = {
    "right": (1, 0), "left": (-1, 0), "up": (0, -1), "down": (0, 1), "lower": (0, 1),
}


@dataclass(frozen=True, slots=True)
class ScreenAxes:
    """Which table axis, and which sign, a move to the screen's right and up is.

    Attributes
    ----------
    right, up : tuple of (Axis, int)
        The table axis (x or y) and sign (+1 or -1) of a move that the camera
        shows going right, and going up (away from the camera).
    """

    right: tuple[Axis, int] = (Axis.Y, 1)
    up: tuple[Axis, int] = (Axis.X, -1)

    def __post_init__(self) -> None:
        for name, (axis, sign) in (("right", self.right), ("up", self.up)):
            if axis not in (Axis.X, Axis.Y) or sign not in (1, -1):
                raise ValueError(f"screen {name} must be +x, -x, +y or -y, got {sign:+d}{axis}")
        if self.right[0] is self.up[0]:
            raise ValueError(f"screen right and up must be different axes, both are "
                             f"{self.right[0].value}")

    @classmethod
    def parse(cls, right: str, up: str) -> ScreenAxes:
        """From text such as ``("+y", "-x")``.

        Raises
        ------
        ValueError
            Naming the text that is not one of +x, -x, +y, -y.
        """
        def one(name: str, text: str) -> tuple[Axis, int]:
            t = text.strip().lower()
            if len(t) != 2 or t[0] not in "+-" or t[1] not in "xy":
                raise ValueError(f"screen {name} {text!r} is not one of +x, -x, +y, -y")
            return Axis(t[1]), 1 if t[0] == "+" else -1
        return cls(one("right", right), one("up", up))

    def move(self, direction: str, mm: int) -> Send:
        """The translation of ``mm`` millimetres toward screen ``direction``."""
        axis, sign = {"right": self.right, "up": self.up,
                      "left": (self.right[0], -self.right[1]),
                      "down": (self.up[0], -self.up[1])}[direction]
        return Send(Translate(axis, sign * mm), direction)


#: The mapping for the executor's default camera (executor/video/config.py).
DEFAULT_AXES: Final[ScreenAxes] = ScreenAxes()


# --------------------------------------------------------------------------
# The tables.

S = Substep
_U = Unassigned()

BlockTable = Mapping[tuple[Substep, int], Action]


def block_table(axes: ScreenAxes = DEFAULT_AXES) -> BlockTable:
    """The (substep, block) -> action table for a camera whose view ``axes`` describes."""
    m = axes.move
    return {
        # 1. translate: four directions by 5 cm, "next" on the upper-right block.
        (S.TRANSLATE, 1): m("up", APPROACH_STEP_MM),
        (S.TRANSLATE, 2): m("left", APPROACH_STEP_MM),
        (S.TRANSLATE, 3): m("right", APPROACH_STEP_MM),
        (S.TRANSLATE, 4): m("down", APPROACH_STEP_MM),
        (S.TRANSLATE, 5): Goto(S.POSTURE, "next"),
        (S.TRANSLATE, 6): _U,
        # 2. posture: the same four blocks pre-shape the hand.
        (S.POSTURE, 1): PreShape(Posture.THREE_FINGER),
        (S.POSTURE, 2): PreShape(Posture.PARALLEL),
        (S.POSTURE, 3): PreShape(Posture.PINCH),
        (S.POSTURE, 4): PreShape(Posture.ENVELOPE),
        (S.POSTURE, 5): Goto(S.DESCEND, "next"),
        (S.POSTURE, 6): Goto(S.TRANSLATE, "previous"),
        # 3. descend: the upper-right block lowers the hand 5 cm.
        (S.DESCEND, 1): _U,
        (S.DESCEND, 2): _U,
        (S.DESCEND, 3): Goto(S.GRIP_FORCE, "next"),
        (S.DESCEND, 4): _U,
        (S.DESCEND, 5): Send(Translate(Axis.Z, -DESCEND_STEP_MM), "lower"),
        (S.DESCEND, 6): Goto(S.POSTURE, "previous"),
        # 4. grip force: clockwise arrow left (tail) -> top -> right -> bottom (head).
        (S.GRIP_FORCE, 1): GraspAt(2),
        (S.GRIP_FORCE, 2): GraspAt(1),
        (S.GRIP_FORCE, 3): GraspAt(2),
        (S.GRIP_FORCE, 4): GraspAt(3),
        (S.GRIP_FORCE, 5): _U,
        (S.GRIP_FORCE, 6): Goto(S.DESCEND, "previous"),
        # 5. the robot grasps and ascends on its own: no block does anything.
        **{(S.ASCENDING, b): _U for b in BLOCKS},
        # 6. to box: four directions by 10 cm, release on the upper-right block.
        (S.TO_BOX, 1): m("up", BOX_STEP_MM),
        (S.TO_BOX, 2): m("left", BOX_STEP_MM),
        (S.TO_BOX, 3): m("right", BOX_STEP_MM),
        (S.TO_BOX, 4): m("down", BOX_STEP_MM),
        (S.TO_BOX, 5): ReleaseHeld(),
        (S.TO_BOX, 6): _U,
        # 7. the hand opens over the box: no block does anything.
        **{(S.RELEASING, b): _U for b in BLOCKS},
    }


#: The table for the executor's default camera.
BLOCK_TABLE: Final[BlockTable] = block_table()

#: Substep after a reply to the awaited command, per (substep, kind).
REPLY_TABLE: Final[Mapping[tuple[Substep, ReplyKind], Substep]] = {
    # Moves and pre-shapes: stay where the operator is; a refusal is shown.
    **{(s, k): s for s in (S.TRANSLATE, S.POSTURE, S.DESCEND, S.GRIP_FORCE, S.TO_BOX)
       for k in ReplyKind},
    # The grasp (its reply comes after the automatic ascent).
    (S.ASCENDING, ReplyKind.DONE): S.TO_BOX,
    (S.ASCENDING, ReplyKind.FAILED): S.DESCEND,
    (S.ASCENDING, ReplyKind.REFUSED): S.GRIP_FORCE,
    # The release over the box.
    (S.RELEASING, ReplyKind.DONE): S.TRANSLATE,
    (S.RELEASING, ReplyKind.FAILED): S.TO_BOX,
    (S.RELEASING, ReplyKind.REFUSED): S.TO_BOX,
}


def action_for(substep: Substep, block: int, table: BlockTable = BLOCK_TABLE) -> Action:
    """The action of ``block`` in ``substep`` (in ``table``).

    Raises
    ------
    FsmTableError
        When the table has no entry (an unknown block number, say).
    """
    try:
        return table[(substep, block)]
    except KeyError:
        raise FsmTableError(
            f"no action for block {block!r} in substep {substep.value!r} "
            f"(blocks are {BLOCKS[0]}..{BLOCKS[-1]})"
        ) from None


def assignments(substep: Substep, table: BlockTable = BLOCK_TABLE) -> tuple[Action, ...]:
    """The actions of blocks 1..N_BLOCKS in ``substep`` (what the GUI draws)."""
    return tuple(action_for(substep, b, table) for b in BLOCKS)


def _reply_target(substep: Substep, kind: ReplyKind) -> Substep:
    try:
        return REPLY_TABLE[(substep, kind)]
    except KeyError:
        raise FsmTableError(
            f"no reply transition for {kind.value!r} in {substep.value!r}"
        ) from None


# --------------------------------------------------------------------------
# The transition functions.


def _goto(state: FsmState, target: Substep, new: FsmState | None = None) -> Step:
    """Move to ``target`` from ``state``; ``new`` carries other changes already made."""
    new = replace(new if new is not None else state, substep=target)
    if target is state.substep:
        return Step(new, ())
    return Step(new, (SubstepChanged(state.substep, target),))


def initial_state() -> FsmState:
    """The state at start: translate, three-finger posture, nothing awaited."""
    return FsmState()


def decide(state: FsmState, decision: Decision, table: BlockTable = BLOCK_TABLE) -> Step:
    """Apply one decoder outcome.

    Parameters
    ----------
    state : FsmState
        The current state.
    decision : BlockDecided or NoControl
        The decided block (1..N_BLOCKS) or "no control".
    table : mapping, optional
        The block table (:func:`block_table` for the executor's camera).

    Returns
    -------
    Step
        The new state and its emissions (a command, a substep change, both, or
        nothing).

    Raises
    ------
    FsmTableError
        For a block number the table does not know.
    """
    if isinstance(decision, NoControl):
        return Step(replace(state, notice=None), ())
    return action_for(state.substep, decision.block, table).apply(replace(state, notice=None))


def reply_kind(reply: Reply) -> ReplyKind:
    """Classify an executor reply."""
    if isinstance(reply, CommandRefused):
        return ReplyKind.REFUSED
    return ReplyKind.DONE if reply.ok else ReplyKind.FAILED


def on_reply(state: FsmState, reply: Reply) -> Step:
    """Apply one executor reply.

    A reply to the awaited command moves the machine per
    :data:`REPLY_TABLE`; a reply to another command only updates the notice.
    A refusal or failure always sets the notice (``"refused [O,T,x,50]:
    WORKSPACE"``) so the operator sees why nothing moved.
    """
    kind = reply_kind(reply)
    notice = state.notice
    if kind is not ReplyKind.DONE:
        reason = reply.reason or "unknown"
        notice = f"{kind.value} {reply.command}: {reason}"
    if reply.command != state.awaiting:
        return Step(replace(state, notice=notice), ())
    target = _reply_target(state.substep, kind)
    return _goto(state, target, replace(state, awaiting=None, notice=notice))


# --------------------------------------------------------------------------
# Descriptions (GUI captions, the README's diagram).


def describe_action(action: Action) -> str:
    """A short human label of ``action`` (``"+x 5 cm"``, ``"grasp level 2"``...)."""
    if isinstance(action, Send):
        cmd = action.command
        return f"{action.direction} {abs(cmd.mm) / 10:g} cm {cmd}"
    if isinstance(action, Goto):
        return f"{action.label} step"
    if isinstance(action, PreShape):
        return f"pre-shape {action.posture.name.lower()} {Release(action.posture)}"
    if isinstance(action, GraspAt):
        return f"grasp level {action.level} [O,G,P,{action.level}]"
    if isinstance(action, ReleaseHeld):
        return "release [O,R,P,0]"
    return "unassigned"


def mermaid_diagram(table: BlockTable = BLOCK_TABLE) -> str:
    """The substep state diagram as Mermaid text, generated from the tables.

    Substep changes become arrows labelled with the blocks that cause them;
    commands that keep the substep become self-loops; reply transitions are
    labelled with the reply.
    """
    edges: dict[tuple[Substep, Substep], list[str]] = {}
    for (substep, block), action in table.items():
        if isinstance(action, Unassigned):
            continue
        if isinstance(action, Goto):
            target = action.target
        elif isinstance(action, GraspAt):
            target = Substep.ASCENDING
        elif isinstance(action, ReleaseHeld):
            target = Substep.RELEASING
        else:
            target = substep
        edges.setdefault((substep, target), []).append(f"block {block} {describe_action(action)}")
    for (substep, kind), target in REPLY_TABLE.items():
        if target is not substep:
            edges.setdefault((substep, target), []).append(f"reply {kind.value}")
    lines = ["stateDiagram-v2", f"    [*] --> {initial_state().substep.value}"]
    for (src, dst), labels in edges.items():
        lines.append(f"    {src.value} --> {dst.value} : {'<br/>'.join(labels)}")
    return "\n".join(lines) + "\n"


def assignment_table(table: BlockTable = BLOCK_TABLE) -> str:
    """The block assignment of every substep as a Markdown table, from ``table``."""
    shown = [s for s in Substep if any(not isinstance(action_for(s, b, table), Unassigned)
                                       for b in BLOCKS)]
    lines = ["| block | " + " | ".join(s.value.replace("_", " ") for s in shown) + " |",
             "|---|" + "---|" * len(shown)]
    for b in BLOCKS:
        cells = [describe_action(action_for(s, b, table)) for s in shown]
        cells = ["·" if c == "unassigned" else c.replace("[", "`[").replace("]", "]`")
                 for c in cells]
        lines.append(f"| {b} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
