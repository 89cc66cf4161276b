"""The simulated operator with the real FSM and a kinematic robot double, in virtual time.

The double moves the gripper as the executor does (5 cm / 10 cm steps, the
automatic ascent after a grasp) and holds the object only when the grasp is
made above it, low enough, with the right posture and level; it never tells
the operator where the object is except through the reported state.
"""

from __future__ import annotations

import random
from dataclasses import replace
from pathlib import Path

import pytest
from telegrasp.commander import fsm
from telegrasp.commander.fsm import Substep
from telegrasp.commander.operator import SimulatedOperator, Task, task_from_scenario
from telegrasp.commander.trials import TrialEnded
from telegrasp.protocol.commands import Grasp, Posture, Release, Translate
from telegrasp.protocol.state import RobotState

SCENARIO = Path(__file__).resolve().parent.parent / "configs" / "scenarios" / "default.toml"
TASK = Task("standing_cylinder", (100.0, 0.0), 70.0, "kitchen", (200.0, -200.0), 50.0,
            Posture.ENVELOPE, 2)


class RobotDouble:
    """Kinematics of the executor's robot, enough to judge the operator's choices."""

    def __init__(self, task: Task) -> None:
        self.task = task
        self.state = RobotState()
        self.object_xy = task.object_xy
        self.in_box = False

    def execute(self, cmd) -> fsm.Reply:
        s = self.state
        if isinstance(cmd, Translate):
            pos = {"x": s.x_mm, "y": s.y_mm, "z": s.z_mm}
            pos[cmd.axis.value] += cmd.mm
            if abs(pos["x"]) > 250 or abs(pos["y"]) > 250 or not 0 < pos["z"] <= 400:
                return fsm.CommandRefused(cmd, "WORKSPACE")
            self.state = replace(s, x_mm=pos["x"], y_mm=pos["y"], z_mm=pos["z"])
            return fsm.CommandDone(cmd, ok=True)
        if isinstance(cmd, Release):
            if s.holding:
                self.object_xy = (s.x_mm, s.y_mm)
                bx, by = self.task.box_xy
                self.in_box = abs(s.x_mm - bx) <= 85 and abs(s.y_mm - by) <= 85
            self.state = replace(s, posture=cmd.posture, holding=False, grip=0)
            return fsm.CommandDone(cmd, ok=True)
        assert isinstance(cmd, Grasp)
        ox, oy = self.object_xy
        ok = (abs(s.x_mm - ox) <= 20 and abs(s.y_mm - oy) <= 20
              and abs(s.z_mm - self.task.grasp_z) <= 30 and cmd.posture is self.task.posture
              and cmd.level == self.task.level and not self.in_box)
        self.state = replace(s, z_mm=200.0, holding=ok, grip=cmd.level if ok else 0)
        return fsm.CommandDone(cmd, ok=ok, reason=None if ok else "GRASP_EMPTY")


def play(task: Task, error_rate: float, seed: int, max_trials: int = 300):
    """Operator + FSM + robot double; the decoder picks another block at ``error_rate``."""
    rng = random.Random(seed)
    op = SimulatedOperator(task, fsm.BLOCK_TABLE)
    robot = RobotDouble(task)
    state = fsm.initial_state()
    wrong = 0
    for trial in range(1, max_trials + 1):
        block = op.choose(state, robot.state, float(trial))
        if op.finished:
            return op, robot, trial - 1, wrong
        if block is None:
            assert state.substep not in (Substep.ASCENDING, Substep.RELEASING)
            decided = None
        elif rng.random() < error_rate:
            decided = rng.choice([b for b in fsm.BLOCKS if b != block])
            wrong += 1
        else:
            decided = block
        step = fsm.decide(state, fsm.NoControl() if decided is None
                          else fsm.BlockDecided(decided))
        state = step.state
        op.observe(TrialEnded(trial, "block" if decided else "no_control", decided, 1.0),
                   state, robot.state)
        for e in step.emissions:
            if not isinstance(e, fsm.SubstepChanged):
                state = fsm.on_reply(state, robot.execute(e)).state
    raise AssertionError(f"task not finished in {max_trials} trials ({wrong} wrong decisions)")


def test_with_a_perfect_decoder_the_task_takes_the_minimum_number_of_trials():
    op, robot, trials, wrong = play(TASK, 0.0, 0)
    assert op.success and robot.in_box and not robot.state.holding
    # 2 moves + next, pre-shape + next, 3 descents + next, grasp, 3 moves + release
    assert trials == 14 and wrong == 0


@pytest.mark.parametrize("seed", range(8))
def test_the_operator_fixes_wrong_decisions(seed):
    op, robot, trials, wrong = play(TASK, 0.25, seed)
    assert op.finished
    if op.success:
        assert robot.in_box
    else:  # only a wrong "release" over the wrong place can end it early
        assert not robot.in_box and "outside" in op.outcome
    assert wrong > 0 or trials == 14


def test_most_runs_with_one_error_in_four_succeed():
    results = [play(TASK, 0.25, seed)[0].success for seed in range(20)]
    assert sum(results) >= 15


def test_task_from_the_scenario_file():
    t = task_from_scenario(SCENARIO, "standing_cylinder")
    assert t.object_xy == (100.0, 0.0) and t.box_name == "kitchen"
    assert t.box_xy == (200.0, -200.0) and t.grasp_z == 70.0
    assert (t.posture, t.level) == (Posture.ENVELOPE, 2)
    cup = task_from_scenario(SCENARIO, "paper_cup")
    assert cup.level == 1  # fragile: minimum force
    with pytest.raises(KeyError, match="no object 'teapot'"):
        task_from_scenario(SCENARIO, "teapot")


def test_operator_goes_back_when_a_wrong_next_left_it_off_the_object():
    op = SimulatedOperator(TASK)
    state = fsm.FsmState(Substep.POSTURE)
    assert op.choose(state, RobotState(x_mm=50.0)) == 6  # "previous" back to translate
    state = fsm.FsmState(Substep.GRIP_FORCE, Posture.ENVELOPE)
    assert op.choose(state, RobotState(x_mm=100.0, z_mm=150.0,
                                       posture=Posture.ENVELOPE)) == 6  # back to descend
    # the posture is wrong in descend: go back and choose it
    state = fsm.FsmState(Substep.DESCEND, Posture.PINCH)
    assert op.choose(state, RobotState(x_mm=100.0, posture=Posture.PINCH)) == 6


def test_operator_moves_toward_the_object_through_the_screen_mapping():
    op = SimulatedOperator(TASK)
    # the default camera: screen up = -x, so +x is the bottom block (4)
    assert op.choose(fsm.FsmState(), RobotState()) == 4
    assert op.choose(fsm.FsmState(), RobotState(x_mm=100.0)) == 5  # over it: next
    assert op.choose(fsm.FsmState(Substep.ASCENDING), RobotState()) is None


def test_a_lagging_holding_flag_does_not_make_the_operator_drop_the_object():
    op = SimulatedOperator(TASK)
    state = fsm.FsmState(Substep.TO_BOX, Posture.ENVELOPE)
    empty = RobotState(x_mm=100.0, posture=Posture.ENVELOPE)
    # the first look at an empty hand right after the grasp: keep going to the box
    # (-y 10 cm, block 2, and +x 10 cm, block 4, bring it equally close: the lower wins)
    assert op.choose(state, empty) == 2
    assert op.choose(state, replace(empty, holding=True)) == 2
    assert op.choose(state, empty) == 2
    # an empty hand seen twice running: it slipped out, release to start over
    assert op.choose(state, empty) == 5


def test_the_operator_gives_up_after_max_grasps():
    op = SimulatedOperator(TASK, max_grasps=2)
    state = fsm.FsmState(Substep.GRIP_FORCE, Posture.ENVELOPE)
    low = RobotState(x_mm=100.0, z_mm=50.0, posture=Posture.ENVELOPE)
    assert op.choose(state, low) == 1 and op.choose(state, low) == 1  # level 2: block 1
    assert op.choose(state, low) is None
    assert op.finished and not op.success and "gave up after 2 grasps" in op.outcome
