"""The substep FSM: every substep x every block x every reply, and the paper's walk."""

from __future__ import annotations

import itertools

import pytest
from telegrasp.commander import fsm
from telegrasp.commander.fsm import (
    BLOCKS,
    BlockDecided,
    CommandDone,
    CommandRefused,
    FsmState,
    FsmTableError,
    NoControl,
    ReplyKind,
    Substep,
    SubstepChanged,
    decide,
    initial_state,
    on_reply,
)
from telegrasp.protocol.commands import Axis, Grasp, Posture, Release, Translate

S = Substep
G, P, M, E = Posture.THREE_FINGER, Posture.PARALLEL, Posture.PINCH, Posture.ENVELOPE

# The specification, written out independently of fsm.BLOCK_TABLE: what a
# decision on each block emits, given the posture chosen before.  None means
# nothing is emitted; a Substep means only that substep change.
# The default camera looks from the table's +x, -y corner: screen up is -x,
# screen right is +y.
def _spec(substep: Substep, block: int, posture: Posture):
    t = Translate
    table = {
        S.TRANSLATE: {1: t(Axis.X, -50), 2: t(Axis.Y, -50), 3: t(Axis.Y, 50), 4: t(Axis.X, 50),
                      5: S.POSTURE, 6: None},
        S.POSTURE: {1: Release(G), 2: Release(P), 3: Release(M), 4: Release(E),
                    5: S.DESCEND, 6: S.TRANSLATE},
        S.DESCEND: {1: None, 2: None, 3: S.GRIP_FORCE, 4: None, 5: t(Axis.Z, -50),
                    6: S.POSTURE},
        S.GRIP_FORCE: {1: Grasp(posture, 2), 2: Grasp(posture, 1), 3: Grasp(posture, 2),
                       4: Grasp(posture, 3), 5: None, 6: S.DESCEND},
        S.ASCENDING: dict.fromkeys(BLOCKS),
        S.TO_BOX: {1: t(Axis.X, -100), 2: t(Axis.Y, -100), 3: t(Axis.Y, 100), 4: t(Axis.X, 100),
                   5: Release(posture), 6: None},
        S.RELEASING: dict.fromkeys(BLOCKS),
    }
    return table[substep][block]


@pytest.mark.parametrize(
    ("substep", "block", "posture"),
    list(itertools.product(Substep, BLOCKS, Posture)),
)
def test_every_substep_block_and_posture(substep: Substep, block: int, posture: Posture) -> None:
    state = FsmState(substep=substep, posture=posture, notice="old notice")
    step = decide(state, BlockDecided(block))
    want = _spec(substep, block, posture)
    assert step.state.notice is None, "a new decision clears the notice"
    if want is None:
        assert step.emissions == ()
        assert step.state == FsmState(substep=substep, posture=posture)
    elif isinstance(want, Substep):
        assert step.emissions == (SubstepChanged(substep, want),)
        assert step.state.substep is want
        assert step.state.awaiting is None
    elif isinstance(want, Grasp):
        assert step.emissions == (want, SubstepChanged(substep, S.ASCENDING))
        assert step.state.substep is S.ASCENDING and step.state.awaiting == want
    elif isinstance(want, Release) and substep is S.TO_BOX:
        assert step.emissions == (want, SubstepChanged(substep, S.RELEASING))
        assert step.state.substep is S.RELEASING and step.state.awaiting == want
    elif isinstance(want, Release):  # pre-shape: the chosen posture changes
        assert step.emissions == (want,)
        assert step.state.substep is substep
        assert step.state.posture is want.posture and step.state.awaiting == want
    else:
        assert step.emissions == (want,)
        assert step.state.substep is substep and step.state.awaiting == want
    # Every emitted command is valid Table 2 text that round-trips.
    from telegrasp.protocol.commands import parse_body

    for e in step.emissions:
        if not isinstance(e, SubstepChanged):
            assert parse_body(str(e)) == e


def test_table_is_complete_and_unknown_blocks_raise() -> None:
    assert set(fsm.BLOCK_TABLE) == set(itertools.product(Substep, BLOCKS))
    assert set(fsm.REPLY_TABLE) == set(itertools.product(Substep, ReplyKind))
    for bad in (0, 7, -1):
        with pytest.raises(FsmTableError, match=f"block {bad}"):
            decide(initial_state(), BlockDecided(bad))


def test_no_control_sends_nothing_in_every_substep() -> None:
    for substep in Substep:
        state = FsmState(substep=substep, notice="x")
        step = decide(state, NoControl())
        assert step.emissions == () and step.state == FsmState(substep=substep)


def test_tail_head_and_middle_of_the_force_arrow() -> None:
    levels = {b: a.level for b, a in enumerate(fsm.assignments(S.GRIP_FORCE), 1)
              if isinstance(a, fsm.GraspAt)}
    # Tail = minimum, head = maximum, the two in between = moderate (§2.3.2).
    assert sorted(levels.values()) == [1, 2, 2, 3]


# Replies: (substep, kind) -> substep after a reply to the awaited command.
REPLY_SPEC = {
    (S.ASCENDING, ReplyKind.DONE): S.TO_BOX,
    (S.ASCENDING, ReplyKind.FAILED): S.DESCEND,
    (S.ASCENDING, ReplyKind.REFUSED): S.GRIP_FORCE,
    (S.RELEASING, ReplyKind.DONE): S.TRANSLATE,
    (S.RELEASING, ReplyKind.FAILED): S.TO_BOX,
    (S.RELEASING, ReplyKind.REFUSED): S.TO_BOX,
}


def _reply(kind: ReplyKind, command):
    if kind is ReplyKind.REFUSED:
        return CommandRefused(command, "BUSY")
    return CommandDone(command, ok=kind is ReplyKind.DONE, reason=None if kind is ReplyKind.DONE
                       else "GRASP_EMPTY")


@pytest.mark.parametrize(("substep", "kind", "awaited"),
                         list(itertools.product(Substep, ReplyKind, (True, False))))
def test_every_substep_and_reply(substep: Substep, kind: ReplyKind, awaited: bool) -> None:
    command = Grasp(P, 1)
    other = Translate(Axis.X, 50)
    state = FsmState(substep=substep, posture=P, awaiting=command)
    step = on_reply(state, _reply(kind, command if awaited else other))
    target = REPLY_SPEC.get((substep, kind), substep) if awaited else substep
    assert step.state.substep is target
    assert step.state.posture is P
    assert step.state.awaiting == (None if awaited else command)
    if target is substep:
        assert step.emissions == ()
    else:
        assert step.emissions == (SubstepChanged(substep, target),)
    if kind is ReplyKind.DONE:
        assert step.state.notice is None
    else:
        shown = str(command if awaited else other)
        assert step.state.notice is not None and shown in step.state.notice
        assert ("BUSY" if kind is ReplyKind.REFUSED else "GRASP_EMPTY") in step.state.notice


def test_refused_move_keeps_the_operator_in_place() -> None:
    step = decide(initial_state(), BlockDecided(3))
    (cmd,) = step.emissions
    after = on_reply(step.state, CommandRefused(cmd, "WORKSPACE"))
    assert after.state.substep is S.TRANSLATE and after.emissions == ()
    assert after.state.notice == "refused [O,T,y,50]: WORKSPACE"


def _drive(state: FsmState, *blocks: int) -> tuple[FsmState, list]:
    out: list = []
    for b in blocks:
        step = decide(state, BlockDecided(b))
        state = step.state
        out.extend(step.emissions)
    return state, out


def test_the_whole_task_of_figure_8() -> None:
    """Translate, pick a posture, descend three times, grasp, ascend, to box, release."""
    state, out = _drive(initial_state(), 2, 1, 5, 4, 5, 5, 5, 5, 3, 2)
    assert [str(e) for e in out if not isinstance(e, SubstepChanged)] == [
        "[O,T,y,-50]", "[O,T,x,-50]", "[O,R,e,0]", "[O,T,z,-50]", "[O,T,z,-50]", "[O,T,z,-50]",
        "[O,G,e,1]",
    ]
    assert state.substep is S.ASCENDING
    grasp = state.awaiting
    assert grasp == Grasp(E, 1)
    # Decisions while the robot ascends do nothing.
    same, nothing = _drive(state, *BLOCKS)
    assert nothing == [] and same == state
    state = on_reply(state, CommandDone(grasp, ok=True)).state
    assert state.substep is S.TO_BOX
    state, out = _drive(state, 3, 3, 5)
    assert [str(e) for e in out if not isinstance(e, SubstepChanged)] == [
        "[O,T,y,100]", "[O,T,y,100]", "[O,R,e,0]"]
    assert state.substep is S.RELEASING
    step = on_reply(state, CommandDone(Release(E), ok=True))
    assert step.state.substep is S.TRANSLATE
    assert step.emissions == (SubstepChanged(S.RELEASING, S.TRANSLATE),)


def test_failed_grasp_returns_to_descend_and_previous_reaches_translate() -> None:
    state = FsmState(substep=S.GRIP_FORCE, posture=M)
    state, _ = _drive(state, 4)
    state = on_reply(state, CommandDone(Grasp(M, 3), ok=False, reason="GRASP_EMPTY")).state
    assert state.substep is S.DESCEND
    state, out = _drive(state, 6, 6)
    assert state.substep is S.TRANSLATE
    assert out == [SubstepChanged(S.DESCEND, S.POSTURE), SubstepChanged(S.POSTURE, S.TRANSLATE)]


def test_table_follows_the_camera_view() -> None:
    """A camera at the table's -y edge (right = +x, up = +y) gets the same screen layout."""
    axes = fsm.ScreenAxes.parse("+x", "+y")
    table = fsm.block_table(axes)
    moves = {b: decide(initial_state(), BlockDecided(b), table).emissions for b in (1, 2, 3, 4)}
    assert moves == {1: (Translate(Axis.Y, 50),), 2: (Translate(Axis.X, -50),),
                     3: (Translate(Axis.X, 50),), 4: (Translate(Axis.Y, -50),)}
    for b in (1, 2, 3, 4):  # the arrow drawn is the block's place on the screen
        assert fsm.action_for(S.TRANSLATE, b, table).direction == ["up", "left", "right",
                                                                   "down"][b - 1]
    for bad, match in ((("+z", "+y"), "screen right '\\+z'"), (("+x", "-x"), "different axes"),
                       (("x", "+y"), "not one of")):
        with pytest.raises(ValueError, match=match):
            fsm.ScreenAxes.parse(*bad)


def test_stale_reply_does_not_move_the_machine() -> None:
    state, _ = _drive(FsmState(substep=S.GRIP_FORCE), 2)
    # The completion of an older translation arrives during the ascent.
    step = on_reply(state, CommandDone(Translate(Axis.Z, -50), ok=True))
    assert step.state == state and step.emissions == ()


def test_diagram_is_generated_from_the_tables() -> None:
    text = fsm.mermaid_diagram()
    assert text.startswith("stateDiagram-v2\n")
    for (substep, _block), action in fsm.BLOCK_TABLE.items():
        if isinstance(action, fsm.Goto):
            assert f"{substep.value} --> {action.target.value} :" in text
    for (substep, _kind), target in fsm.REPLY_TABLE.items():
        if target is not substep:
            assert f"{substep.value} --> {target.value} :" in text
    assert "reply failed" in text


def test_readme_diagram_is_the_generated_one() -> None:
    """If the README shows the substep diagram, it is exactly `telegrasp fsm-diagram`'s."""
    from pathlib import Path

    readme = Path(__file__).resolve().parents[1] / "README.md"
    text = readme.read_text(encoding="utf-8") if readme.exists() else ""
    start = text.find("```mermaid\nstateDiagram-v2")
    if start < 0:
        pytest.skip("README.md has no substep state diagram yet")
    body = text[start + len("```mermaid\n"):]
    body = body[: body.index("```")]
    assert body == fsm.mermaid_diagram(), "regenerate it: telegrasp fsm-diagram --fenced"


def test_gui_doc_shows_the_generated_table_and_diagram() -> None:
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "gui.md").read_text(encoding="utf-8")
    assert fsm.assignment_table() in doc, "regenerate: telegrasp fsm-diagram --table"
    assert "```mermaid\n" + fsm.mermaid_diagram() + "```" in doc, \
        "regenerate: telegrasp fsm-diagram --fenced"
