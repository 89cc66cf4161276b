"""The selection-mode FSM (commander/select.py): every screen x block x reply, paging, ids."""

from __future__ import annotations

import itertools
from dataclasses import replace

import pytest
from telegrasp.commander import fsm
from telegrasp.commander import select as sel
from telegrasp.commander.fsm import BlockDecided, CommandDone, CommandRefused, NoControl, ReplyKind
from telegrasp.commander.select import (
    NextPage,
    PickBox,
    PickObject,
    Screen,
    ScreenChanged,
    SelectState,
    StopMotion,
)
from telegrasp.protocol.commands import AutoGrasp, AutoPlace, Axis, Stop, Translate
from telegrasp.protocol.state import Marker, RobotState


def markers(*ids: int, base: int = 0) -> tuple[Marker, ...]:
    return tuple(Marker(i, 100 + 40 * i, 200 + base, 10 * i, -10 * i) for i in ids)


def seen(state: SelectState, objects=None, boxes=None, holding=False) -> SelectState:
    return sel.observe(state, RobotState(objects=objects, boxes=boxes, holding=holding)).state


THREE = markers(1, 2, 3)
BOXES = markers(1, 2)


def screen_state(screen: Screen, n_objects: int = 3, holding: bool | None = None) -> SelectState:
    """A state on ``screen`` as the machine would be there."""
    objs = markers(*range(1, n_objects + 1))
    h = screen in (Screen.BOXES, Screen.PLACING) if holding is None else holding
    s = seen(sel.initial_state(), objs, BOXES, holding=h)
    awaiting = {Screen.GRASPING: AutoGrasp(2), Screen.PLACING: AutoPlace(1),
                Screen.STOPPING: AutoGrasp(2)}.get(screen)
    return replace(s, screen=screen, awaiting=awaiting, held=2 if h else None)


# -- the tables --------------------------------------------------------------------------------

def test_role_table_is_complete():
    for screen, paged, block in itertools.product(Screen, (False, True), fsm.BLOCKS):
        assert (screen, paged, block) in sel.ROLE_TABLE
    assert len(sel.ROLE_TABLE) == len(Screen) * 2 * len(fsm.BLOCKS)


def test_reply_table_is_complete():
    waiting = (Screen.GRASPING, Screen.PLACING, Screen.STOPPING)
    for screen, kind, holding in itertools.product(waiting, ReplyKind, (False, True)):
        target = sel.REPLY_TABLE[(screen, kind, holding)]
        assert target is (Screen.BOXES if holding else Screen.OBJECTS)
    for screen in (Screen.OBJECTS, Screen.BOXES):
        with pytest.raises(sel.SelectTableError):
            sel._reply_target(screen, ReplyKind.DONE, False)


def test_unknown_block_raises_and_changes_nothing():
    s = screen_state(Screen.OBJECTS)
    for bad in (0, 7, -1):
        with pytest.raises(sel.SelectTableError, match="blocks are 1..6"):
            sel.decide(s, BlockDecided(bad))


# -- every screen x block ------------------------------------------------------------------------

EXPECT_UNPAGED = {
    # block -> (what it does on the object screen with three candidates 1, 2, 3)
    1: PickObject(THREE[0]), 2: PickObject(THREE[1]), 3: PickObject(THREE[2]),
    4: fsm.Unassigned(), 5: fsm.Unassigned(), 6: fsm.Unassigned(),
}


@pytest.mark.parametrize("screen, block", list(itertools.product(Screen, fsm.BLOCKS)),
                         ids=lambda v: getattr(v, "value", v))
def test_every_screen_and_block(screen, block):
    s = screen_state(screen)
    step = sel.decide(replace(s, notice="old"), BlockDecided(block))
    assert step.state.notice is None  # a decision clears the notice
    action = sel.action_for(s, block)
    if screen is Screen.OBJECTS:
        assert action == EXPECT_UNPAGED[block]
        if isinstance(action, PickObject):
            cmd = AutoGrasp(action.marker.id)
            assert step.emissions == (cmd, ScreenChanged(Screen.OBJECTS, Screen.GRASPING))
            assert step.state.screen is Screen.GRASPING and step.state.awaiting == cmd
        else:
            assert step.emissions == () and step.state == replace(s, notice=None)
    elif screen is Screen.BOXES:
        want = {1: PickBox(BOXES[0]), 2: PickBox(BOXES[1])}.get(block, fsm.Unassigned())
        assert action == want
        if isinstance(action, PickBox):
            cmd = AutoPlace(action.marker.id)
            assert step.emissions == (cmd, ScreenChanged(Screen.BOXES, Screen.PLACING))
            assert step.state.awaiting == cmd and step.state.held == 2
        else:
            assert step.emissions == ()
    elif screen in (Screen.GRASPING, Screen.PLACING):
        if block == sel.NEXT_BLOCK:
            assert action == StopMotion()
            assert step.emissions == (Stop(), ScreenChanged(screen, Screen.STOPPING))
            # still waiting for the halted motion's own end
            assert step.state.awaiting == s.awaiting
        else:
            want = sel.GoOn() if block == sel.GO_ON_BLOCK else fsm.Unassigned()
            assert action == want and step.emissions == ()
            assert step.state == replace(s, notice=None)
    else:  # STOPPING: nothing to do but wait
        assert action == fsm.Unassigned() and step.emissions == ()


@pytest.mark.parametrize("screen", list(Screen), ids=lambda s: s.value)
def test_no_control_sends_nothing(screen):
    s = replace(screen_state(screen), notice="refused")
    step = sel.decide(s, NoControl())
    assert step.emissions == () and step.state == replace(s, notice=None)


# -- every screen x reply ------------------------------------------------------------------------

REPLIES = {
    "done": lambda c: CommandDone(c, ok=True),
    "failed": lambda c: CommandDone(c, ok=False, reason="PLAN_FAILED"),
    "stopped": lambda c: CommandDone(c, ok=False, reason="STOPPED"),
    "refused": lambda c: CommandRefused(c, "NO_OBJECT"),
    "lost": lambda c: CommandDone(c, ok=False, reason="LOST"),
}


@pytest.mark.parametrize("screen, reply, holding", list(itertools.product(
    Screen, REPLIES, (False, True))), ids=lambda v: getattr(v, "value", str(v)))
def test_every_screen_and_reply(screen, reply, holding):
    s = screen_state(screen, holding=holding)
    cmd = s.awaiting or AutoGrasp(3)  # on a choosing screen: a stray reply
    step = sel.on_reply(s, REPLIES[reply](cmd))
    failed = reply != "done"
    if failed:
        assert step.state.notice is not None and str(cmd) in step.state.notice
    else:
        assert step.state.notice is None
    if s.awaiting is None:  # not awaited: only the notice changes
        assert step.emissions == ()
        assert step.state == replace(s, notice=step.state.notice)
        return
    # a completed grasp holds, a completed place does not, whatever the (possibly
    # lagging) reported flag says; otherwise the flag decides
    if reply == "done":
        holding = isinstance(cmd, AutoGrasp)
    target = Screen.BOXES if holding else Screen.OBJECTS
    assert step.state.screen is target and step.state.awaiting is None
    assert step.emissions == ((ScreenChanged(screen, target),) if target is not screen else ())
    if isinstance(cmd, AutoGrasp):
        assert step.state.held == (cmd.obj if holding else None)
    if isinstance(cmd, AutoPlace) and reply == "done":
        assert step.state.last_placed == (s.held, cmd.box)


def test_a_completed_grasp_goes_to_the_boxes_even_if_the_hold_flag_lags():
    """Seen in bench select: the DONE of [A,G,7] carried hold=0 for a moment; the
    operator was sent back to the objects and chose the object in the hand again."""
    s = screen_state(Screen.GRASPING, holding=False)
    step = sel.on_reply(s, CommandDone(s.awaiting, ok=True))
    assert step.state.screen is Screen.BOXES and step.state.held == s.awaiting.obj


def test_reply_to_the_stop_itself_changes_nothing_but_the_notice():
    s = screen_state(Screen.STOPPING)
    step = sel.on_reply(s, CommandDone(Stop(), ok=True))
    assert step.state == s and step.emissions == ()
    step = sel.on_reply(s, CommandDone(AutoGrasp(2), ok=False, reason="STOPPED"))
    assert step.state.screen is Screen.OBJECTS and "STOPPED" in step.state.notice


def test_a_grasp_halted_after_the_lift_goes_on_to_the_boxes():
    s = screen_state(Screen.STOPPING, holding=False)
    s = seen(s, THREE, BOXES, holding=True)  # the DONE's state: it holds the object
    step = sel.on_reply(s, CommandDone(AutoGrasp(2), ok=False, reason="STOPPED"))
    assert step.state.screen is Screen.BOXES and step.state.held == 2


def test_a_place_that_ends_ok_records_what_went_where():
    s = screen_state(Screen.PLACING)
    assert s.held == 2
    s = seen(s, THREE, BOXES, holding=False)
    step = sel.on_reply(s, CommandDone(AutoPlace(1), ok=True))
    assert step.state.last_placed == (2, 1) and step.state.held is None
    assert step.state.screen is Screen.OBJECTS


# -- no markers --------------------------------------------------------------------------------

def test_no_markers_reported_sends_nothing_and_says_why():
    s = seen(sel.initial_state(), None, None)
    assert sel.status(s) == "executor reports no objects: it has no autonomous mode"
    assert all(isinstance(a, fsm.Unassigned) for a in sel.assignments(s))
    for b in fsm.BLOCKS:
        assert sel.decide(s, BlockDecided(b)).emissions == ()
    empty = seen(s, (), BOXES)
    assert sel.status(empty) == "no objects on the table"
    assert sel.status(seen(s, THREE, BOXES)) is None
    holding = seen(s, THREE, None, holding=True)
    assert holding.screen is Screen.BOXES and "no boxes" in sel.status(holding)
    for b in fsm.BLOCKS:
        assert sel.decide(holding, BlockDecided(b)).emissions == ()


def test_box_ids_above_nine_are_not_offered():
    s = seen(sel.initial_state(), THREE, markers(1, 12), holding=True)
    assert [m.id for m in s.boxes] == [1]
    assert sel.assignments(s)[0] == PickBox(markers(1)[0])


def test_the_screen_follows_the_hand_while_nothing_is_awaited():
    s = seen(sel.initial_state(), THREE, BOXES, holding=True)
    assert s.screen is Screen.BOXES
    s = seen(s, THREE, BOXES, holding=False)
    assert s.screen is Screen.OBJECTS
    # while a grasp runs the screen stays (the hand closes and lifts on its own)
    g = sel.decide(s, BlockDecided(1)).state
    assert seen(g, THREE, BOXES, holding=True).screen is Screen.GRASPING


# -- paging ------------------------------------------------------------------------------------

def test_nine_candidates_over_five_blocks_and_next_page():
    nine = markers(*range(1, 10))
    s = seen(sel.initial_state(), nine, BOXES)
    assert sel.page_count(s.object_slots) == 2
    first = sel.assignments(s)
    # blocks 1, 2, 3, 4, 6 carry candidates 1..5; block 5 is "next page"
    assert [a.marker.id for a in first if isinstance(a, PickObject)] == [1, 2, 3, 4, 5]
    assert first[0].marker.id == 1 and first[5].marker.id == 5
    assert first[4] == NextPage()
    step = sel.decide(s, BlockDecided(5))
    assert step.emissions == () and step.state.page == 1
    second = sel.assignments(step.state)
    assert [a.marker.id if isinstance(a, PickObject) else a for a in second] == \
        [6, 7, 8, 9, NextPage(), fsm.Unassigned()]
    assert sel.block_of(step.state, 8) == 3 and sel.block_of(step.state, 2) is None
    assert sel.page_of(step.state, 2) == 0 and sel.page_of(step.state, 9) == 1
    # choosing on page 2 grasps that candidate
    got = sel.decide(step.state, BlockDecided(4))
    assert got.emissions[0] == AutoGrasp(9)
    # "next page" wraps around
    assert sel.decide(step.state, BlockDecided(5)).state.page == 0


def test_six_candidates_fit_without_paging():
    s = seen(sel.initial_state(), markers(*range(1, 7)), BOXES)
    acts = sel.assignments(s)
    assert all(isinstance(a, PickObject) for a in acts)
    assert acts[4].marker.id == 6 and acts[5].marker.id == 5  # block 5 is the last slot


def test_the_page_resets_when_the_screen_changes_and_when_pages_vanish():
    s = seen(sel.initial_state(), markers(*range(1, 10)), BOXES)
    s = sel.decide(s, BlockDecided(5)).state
    assert s.page == 1
    assert sel.decide(s, BlockDecided(1)).state.page == 0  # on to the grasp screen
    shrunk = seen(s, markers(1, 2, 3), BOXES)
    assert shrunk.page == 0


# -- assignment follows ids --------------------------------------------------------------------

def test_assignments_follow_ids_not_list_positions():
    s = seen(sel.initial_state(), markers(4, 7, 9, 12), BOXES)
    before = {a.marker.id: b for b, a in zip(fsm.BLOCKS, sel.assignments(s), strict=True)
              if isinstance(a, PickObject)}
    assert before == {4: 1, 7: 2, 9: 3, 12: 4}
    # a rescan after the grasp of 7: the list comes in another order, positions moved
    rescan = (markers(12, base=5) + markers(4, base=3) + markers(9, base=-2))
    s2 = seen(s, rescan, BOXES)
    after = {a.marker.id: b for b, a in zip(fsm.BLOCKS, sel.assignments(s2), strict=True)
             if isinstance(a, PickObject)}
    assert after == {4: 1, 9: 3, 12: 4}
    assert isinstance(sel.action_for(s2, 2), fsm.Unassigned)  # 7's block is empty now
    # the marker drawn is the new one (its new pixel position)
    assert sel.action_for(s2, 4).marker == markers(12, base=5)[0]
    # a new object takes the first empty slot
    s3 = seen(s2, rescan + markers(20), BOXES)
    assert sel.action_for(s3, 2).marker.id == 20
    assert sel.block_of(s3, 12) == 4


def test_ids_keep_their_page_and_close_up_when_all_fit_again():
    s = seen(sel.initial_state(), markers(*range(1, 10)), BOXES)
    s = seen(s, markers(1, 2, 3, 4, 5, 6, 8, 9), BOXES)  # 7 gone: a hole on page 2
    assert sel.page_of(s, 8) == 1 and s.object_slots[6] is None
    s = seen(s, markers(1, 2, 3, 4, 6, 9), BOXES)  # six left: they fit on one page
    assert s.object_slots == (1, 2, 3, 4, 6, 9)
    assert sel.page_count(s.object_slots) == 1


def test_full_select_grasp_place_cycle():
    s = seen(sel.initial_state(), THREE, BOXES)
    step = sel.decide(s, BlockDecided(2))
    assert step.emissions[0] == AutoGrasp(2)
    s = seen(step.state, markers(1, 3), BOXES, holding=True)  # rescan: 2 is in the hand
    step = sel.on_reply(s, CommandDone(AutoGrasp(2), ok=True))
    assert step.state.screen is Screen.BOXES and step.state.held == 2
    step = sel.decide(step.state, BlockDecided(2))
    assert step.emissions[0] == AutoPlace(2)
    s = seen(step.state, markers(1, 3), BOXES, holding=False)
    step = sel.on_reply(s, CommandDone(AutoPlace(2), ok=True))
    assert step.state.screen is Screen.OBJECTS and step.state.last_placed == (2, 2)
    assert sel.block_of(step.state, 3) == 3 and sel.block_of(step.state, 1) == 1


def test_a_substep_command_reply_is_only_a_notice():
    s = screen_state(Screen.GRASPING)
    step = sel.on_reply(s, CommandRefused(Translate(Axis.X, 50), "BUSY"))
    assert step.state.screen is Screen.GRASPING and "BUSY" in step.state.notice


def test_describe_action():
    assert sel.describe_action(PickObject(THREE[0])) == "object 1 [A,G,1]"
    assert sel.describe_action(PickBox(BOXES[1])) == "box 2 [A,P,2]"
    assert sel.describe_action(NextPage()) == "next page"
    assert sel.describe_action(StopMotion()) == "stop [S]"
    assert sel.describe_action(sel.GoOn()) == "go on"
    assert sel.describe_action(fsm.Unassigned()) == "unassigned"


def test_perception_jitter_does_not_change_the_state():
    s = seen(sel.initial_state(), THREE, BOXES)
    jittered = tuple(Marker(m.id, m.u + 2, m.v - 3, m.x_mm + 4, m.y_mm - 5) for m in THREE)
    again = seen(s, jittered, BOXES)
    assert again == s  # nothing to redraw
    moved = tuple(Marker(m.id, m.u + 20, m.v, m.x_mm + 40, m.y_mm) for m in THREE)
    assert seen(s, moved, BOXES).objects == moved


def test_docs_show_the_role_table_generated_from_the_tables():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "select.md").read_text()
    shown = doc.split("<!-- roles:begin -->\n")[1].split("<!-- roles:end -->")[0]
    assert shown == sel.role_table(), "docs/select.md is stale: paste select.role_table()"
