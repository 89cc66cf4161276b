"""The selection operator with the real selection FSM and an autonomous robot double, in
virtual time.

The double stands for an executor with perception and a grasp planner: it
reports its candidates and boxes as markers (ids it keeps across rescans), takes
a few trials to grasp or place, can be halted with ``[S]`` (a grasp halted
before the lift leaves the object on the table, after it holds it), and drops
the grasped object from its candidates.  The operator sees only the markers,
the selection state and the reported robot state.
"""

from __future__ import annotations

import asyncio
import random
import threading
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from telegrasp.commander import fsm
from telegrasp.commander import select as sel
from telegrasp.commander.modes import SelectMode, make_mode
from telegrasp.commander.operator import SelectOperator, Task, task_from_scenario
from telegrasp.commander.trials import (
    Decided,
    Health,
    LoopConfig,
    LoopState,
    OnsetShown,
    Phase,
    PrepareTrial,
    Replied,
    SendCommand,
    SubstepShown,
    Tick,
    TrialEnded,
    step,
)
from telegrasp.protocol.commands import AutoGrasp, AutoPlace, Posture, Stop
from telegrasp.protocol.robot_port import ImmediateRobot, Outcome
from telegrasp.protocol.state import Marker, RobotState

SCENARIO = Path(__file__).resolve().parent.parent / "configs" / "scenarios" / "default.toml"
TASK = Task("standing_cylinder", (100.0, 0.0), 70.0, "kitchen", (200.0, -200.0), 50.0,
            Posture.ENVELOPE, 2)

#: The default scenario's objects and boxes as the double's perception reports them
#: (ids deliberately not in list order; table positions a few mm off, as perceived).
OBJECTS = {3: (-2, 1), 5: (103, -2), 8: (-98, 3), 11: (1, 97)}  # cube, cylinder, ..., apple
BOXES = {1: (201, 198), 2: (198, -203), 3: (-101, 202)}  # fruit, kitchen, toys


@dataclass
class AutoRobotDouble:
    """An executor with an autonomous mode, enough to judge the operator."""

    objects: dict[int, tuple[int, int]]
    boxes: dict[int, tuple[int, int]] = field(default_factory=lambda: dict(BOXES))
    motion_trials: int = 3  # a grasp or place lasts this many trials
    lift_at: int = 1  # a grasp halted with this many trials left already holds it
    report: bool = True
    held: int | None = None
    contents: dict[int, list[int]] = field(default_factory=dict)
    running: tuple[AutoGrasp | AutoPlace, int] | None = None
    x_mm: float = 0.0
    y_mm: float = 0.0

    def state(self) -> RobotState:
        def marks(d: dict[int, tuple[int, int]]) -> tuple[Marker, ...]:
            # the list order changes with every rescan: sorted by the perceived y
            return tuple(Marker(i, 320 + x // 2, 240 - y // 2, x, y)
                         for i, (x, y) in sorted(d.items(), key=lambda kv: (kv[1][1], kv[0])))
        return RobotState(x_mm=self.x_mm, y_mm=self.y_mm, holding=self.held is not None,
                          busy=self.running is not None,
                          objects=marks(self.objects) if self.report else None,
                          boxes=marks(self.boxes) if self.report else None)

    def submit(self, cmd) -> list[fsm.Reply]:
        if isinstance(cmd, Stop):
            out: list[fsm.Reply] = [fsm.CommandDone(cmd, ok=True)]
            if self.running is not None:
                running, left = self.running
                self.running = None
                if isinstance(running, AutoGrasp) and left <= self.lift_at:
                    self._pick(running.obj)
                out.append(fsm.CommandDone(running, ok=False, reason="STOPPED"))
            return out
        if not self.report:
            return [fsm.CommandRefused(cmd, "UNSUPPORTED")]
        if self.running is not None:
            return [fsm.CommandRefused(cmd, "BUSY")]
        if isinstance(cmd, AutoGrasp):
            if cmd.obj not in self.objects:
                return [fsm.CommandRefused(cmd, "NO_OBJECT")]
            if self.held is not None:
                return [fsm.CommandRefused(cmd, "BUSY")]
        elif isinstance(cmd, AutoPlace):
            if self.held is None:
                return [fsm.CommandRefused(cmd, "NOT_HOLDING")]
            if cmd.box not in self.boxes:
                return [fsm.CommandRefused(cmd, "NO_BOX")]
        else:
            raise AssertionError(f"the selection mode sent {cmd}")
        self.running = (cmd, self.motion_trials)
        return []

    def _pick(self, obj: int) -> None:
        self.x_mm, self.y_mm = self.objects.pop(obj)
        self.held = obj

    def tick(self) -> list[fsm.Reply]:
        """One trial's time passes."""
        if self.running is None:
            return []
        cmd, left = self.running
        if left > 1:
            self.running = (cmd, left - 1)
            return []
        self.running = None
        if isinstance(cmd, AutoGrasp):
            self._pick(cmd.obj)
        else:
            self.x_mm, self.y_mm = self.boxes[cmd.box]
            assert self.held is not None
            self.contents.setdefault(cmd.box, []).append(self.held)
            self.held = None
        return [fsm.CommandDone(cmd, ok=True)]


def play(error_rate: float, seed: int, objects=None, max_trials: int = 200, **double):
    """Operator + selection FSM + robot double; the decoder picks another block at
    ``error_rate`` whenever the operator looks at one (also at "go on" while the
    robot works, where one error in five is a false "stop").  ``looks`` counts the
    decisions on the choosing screens (objects, boxes)."""
    rng = random.Random(seed)
    robot = AutoRobotDouble(dict(OBJECTS if objects is None else objects), **double)
    op = SelectOperator(TASK)
    state = sel.observe(sel.initial_state(), robot.state()).state
    looks = wrong = 0

    def answer(replies):
        nonlocal state
        for r in replies:
            state = sel.observe(state, robot.state()).state
            state = sel.on_reply(state, r).state

    for trial in range(1, max_trials + 1):
        block = op.choose(state, robot.state(), float(trial))
        if op.finished:
            return op, robot, looks, wrong
        if block is None:
            decided = None
        else:
            looks += state.screen in (sel.Screen.OBJECTS, sel.Screen.BOXES)
            if rng.random() < error_rate:
                decided = rng.choice([b for b in fsm.BLOCKS if b != block])
                wrong += 1
            else:
                decided = block
        step = sel.decide(state, fsm.NoControl() if decided is None
                          else fsm.BlockDecided(decided))
        state = step.state
        op.observe(TrialEnded(trial, "block" if decided else "no_control", decided, 1.0),
                   state, robot.state())
        for e in step.emissions:
            if not isinstance(e, sel.ScreenChanged):
                answer(robot.submit(e))
        answer(robot.tick())
        state = sel.observe(state, robot.state()).state
    raise AssertionError(f"not finished in {max_trials} trials ({wrong} wrong decisions)")


CYLINDER, KITCHEN = 5, 2


def test_with_a_perfect_decoder_it_takes_two_decisions():
    op, robot, looks, wrong = play(0.0, 0)
    assert op.success, op.outcome
    assert robot.contents == {KITCHEN: [CYLINDER]} and robot.held is None
    assert looks == 2 and wrong == 0 and op.attempts == 1 and op.stops == 0
    assert op.target == CYLINDER and op.box == KITCHEN


def test_a_candidate_on_the_second_page_costs_one_more_decision():
    many = {i: (-200 + 40 * i, 150) for i in range(1, 9)}  # eight objects on a row
    many[9] = (103, -2)  # the cylinder, last: on page 2
    op, robot, looks, _ = play(0.0, 0, objects=many)
    assert op.success and robot.contents == {KITCHEN: [9]}
    assert looks == 3  # next page, the object, the box


@pytest.mark.parametrize("seed", range(8))
def test_the_operator_fixes_wrong_decisions(seed):
    op, robot, looks, wrong = play(0.25, seed)
    assert op.finished
    in_kitchen = CYLINDER in robot.contents.get(KITCHEN, [])
    if op.success:
        assert in_kitchen
    else:  # only the cylinder released into another box is beyond repair
        assert not in_kitchen and "not the kitchen box" in op.outcome
        assert any(CYLINDER in v for v in robot.contents.values())
    assert wrong > 0 or looks == 2


def test_most_runs_with_one_error_in_four_succeed():
    runs = [play(0.25, seed) for seed in range(30)]
    assert sum(op.success for op, *_ in runs) >= 24
    # the fixes were needed and made: wrong grasps halted, wrong objects put away
    assert sum(op.stops for op, *_ in runs) > 0
    assert sum(wrong for *_, wrong in runs) > 20


def test_a_wrong_grasp_is_halted_before_the_lift():
    robot = AutoRobotDouble(dict(OBJECTS))
    op = SelectOperator(TASK)
    state = sel.observe(sel.initial_state(), robot.state()).state
    wrong_block = next(b for b in fsm.BLOCKS if isinstance(sel.action_for(state, b), sel.PickObject)
                       and sel.action_for(state, b).marker.id != CYLINDER)
    step = sel.decide(state, fsm.BlockDecided(wrong_block))
    robot.submit(step.emissions[0])
    # the operator sees the wrong object's grasp running and looks at "stop"
    assert op.choose(step.state, robot.state()) == sel.NEXT_BLOCK
    stop = sel.decide(step.state, fsm.BlockDecided(sel.NEXT_BLOCK))
    assert stop.emissions[0] == Stop() and stop.state.screen is sel.Screen.STOPPING
    state = stop.state
    for r in robot.submit(Stop()):
        state = sel.on_reply(sel.observe(state, robot.state()).state, r).state
    assert state.screen is sel.Screen.OBJECTS and robot.held is None
    assert "STOPPED" in state.notice


def test_a_wrong_object_in_the_hand_is_put_away_and_the_task_goes_on():
    robot = AutoRobotDouble(dict(OBJECTS))
    robot._pick(3)  # the cube came up (a stop too late)
    op = SelectOperator(TASK)
    op.target = CYLINDER
    state = sel.observe(sel.initial_state(), robot.state()).state
    state = replace_held(state, 3)
    assert state.screen is sel.Screen.BOXES
    block = op.choose(state, robot.state())
    box = sel.action_for(state, block).marker.id
    assert box != KITCHEN and op.wrong_grasps == 1


def replace_held(state, held):
    from dataclasses import replace
    return replace(state, held=held)


def test_an_executor_without_markers_gets_nothing_and_the_operator_reports_it():
    op, robot, looks, wrong = play(0.0, 0, report=False)
    assert not op.success and "no autonomous mode" in op.outcome
    assert looks == 0 and robot.running is None and robot.contents == {}


def test_the_operator_gives_up_when_the_object_is_not_there():
    op, *_ = play(0.0, 0, objects={3: (-2, 1), 11: (1, 97)})
    assert not op.success and "not among the candidates" in op.outcome


def test_the_select_operator_refuses_the_substep_state():
    with pytest.raises(TypeError, match="selection mode"):
        SelectOperator(TASK).choose(fsm.initial_state(), RobotState())


def test_the_task_comes_from_the_scenario():
    t = task_from_scenario(SCENARIO, "standing_cylinder")
    op = SelectOperator(t)
    state = sel.observe(sel.initial_state(), AutoRobotDouble(dict(OBJECTS)).state()).state
    block = op.choose(state, RobotState())
    assert sel.action_for(state, block).marker.id == CYLINDER


# -- the trial loop's core drives the selection mode ------------------------------------------


CFG = LoopConfig(gaze_s=2.0, motion_s=1.0, decide_grace_s=1.0, reply_timeout_s=20.0,
                 gaze_shift_s=0.0)
MODE = SelectMode()


def loop_run(state, events):
    outs = []
    for now, ev in events:
        s = step(state, ev, now, CFG, mode=MODE)
        state = s.state
        outs.extend(s.outputs)
    return state, outs


def _trial(state, now, decided, robot=None):
    """One trial from the announcement: onset, then the decoder's outcome."""
    state, outs = loop_run(state, [(now, Tick(Health(), robot))])
    assert any(isinstance(o, PrepareTrial) for o in outs), outs
    state, more = loop_run(state, [(now, Tick(Health(), robot)),
                                   (now + 0.01, OnsetShown(state.trial, now + 0.01))])
    outs += more
    outcome = ("block", decided) if decided is not None else ("no_control", None)
    state, more = loop_run(state, [(now + 1.0, Decided(state.trial, *outcome))])
    return state, outs + more


def _sent(outs):
    return [o.command for o in outs if isinstance(o, SendCommand)]


def test_the_loop_keeps_running_trials_while_the_robot_grasps_so_stop_can_be_chosen():
    robot = AutoRobotDouble(dict(OBJECTS)).state()
    state = LoopState(fsm=MODE.initial_state())
    state, outs = _trial(state, 0.0, 1, robot)  # block 1: the candidate on it
    grasp = _sent(outs)
    assert len(grasp) == 1 and isinstance(grasp[0], AutoGrasp)
    assert any(isinstance(o, SubstepShown) and o.new is sel.Screen.GRASPING for o in outs)
    # no answer yet, but after the motion time a new trial is announced (stop offered)
    state, outs = _trial(state, 2.5, sel.NEXT_BLOCK, robot)
    assert _sent(outs) == [Stop()] and state.fsm.screen is sel.Screen.STOPPING
    # while stopping no trial begins until the halted grasp's end is reported
    state, outs = loop_run(state, [(5.0, Tick(Health(), robot))])
    assert not any(isinstance(o, PrepareTrial) for o in outs)
    state, outs = loop_run(state, [(5.1, Replied(fsm.CommandDone(grasp[0], False, "STOPPED"),
                                                 robot)),
                                   (5.2, Tick(Health(), robot))])
    assert state.fsm.screen is sel.Screen.OBJECTS
    assert any(isinstance(o, PrepareTrial) for o in outs)


def test_a_decision_made_for_a_screen_that_changed_during_the_trial_is_dropped():
    double = AutoRobotDouble(dict(OBJECTS))
    state = LoopState(fsm=MODE.initial_state())
    state, outs = _trial(state, 0.0, 2, double.state())
    (grasp,) = _sent(outs)
    state, _ = loop_run(state, [(2.5, Tick(Health(), double.state()))])  # trial announced
    state, _ = loop_run(state, [(2.5, Tick(Health(), double.state())),
                                (2.51, OnsetShown(state.trial, 2.51))])
    assert state.phase is Phase.GAZE and state.fsm.screen is sel.Screen.GRASPING
    double._pick(grasp.obj)  # the grasp ends during the gaze: the boxes come up
    state, outs = loop_run(state, [(3.0, Replied(fsm.CommandDone(grasp, True), double.state()))])
    assert state.fsm.screen is sel.Screen.BOXES
    # the decoder now decides block 1 (during the grasp it meant nothing): not sent
    state, outs = loop_run(state, [(3.5, Decided(state.trial, "block", 1))])
    assert _sent(outs) == [] and "decision dropped" in state.fsm.notice
    assert any(isinstance(o, TrialEnded) for o in outs)
    # the next trial is for the box screen and its decision is sent
    state, outs = _trial(state, 5.0, 1, double.state())
    assert [type(c) for c in _sent(outs)] == [AutoPlace]


def test_without_markers_the_loop_sends_nothing_and_says_why():
    robot = RobotState()  # a robot without the autonomous mode: no obj= token
    state = LoopState(fsm=MODE.initial_state())
    sent = []
    for k in range(6):
        state, outs = _trial(state, 3.0 * k, (k % 6) + 1, robot)
        sent += _sent(outs)
    assert sent == [] and state.trial == 6
    assert sel.status(state.fsm) == "executor reports no objects: it has no autonomous mode"


def test_make_mode_names_the_modes():
    assert make_mode("select").name == "select"
    assert make_mode("substep").name == "substep"
    with pytest.raises(ValueError, match="mode 'teleport' is not one of substep, select"):
        make_mode("teleport")


# -- the whole commander in the selection mode, against a live command server --------------



class AutoRobot(ImmediateRobot):
    """A command-server robot with an autonomous mode: reports markers, grasps and
    places after ``motion_s`` on a timer thread (``report=False``: a robot without it)."""

    def __init__(self, motion_s: float = 0.6, report: bool = True) -> None:
        self.double = AutoRobotDouble(dict(OBJECTS), report=report)
        self.executed: list = []
        self.motion_s = motion_s
        self._lock = threading.Lock()
        self._timer: threading.Timer | None = None
        self._done = None
        self._closed = False

    def state(self) -> RobotState:
        with self._lock:
            return self.double.state()

    def start(self, command, on_done):
        with self._lock:
            if self._closed:
                return "CLOSED"
            replies = self.double.submit(command)
            refused = [r for r in replies if isinstance(r, fsm.CommandRefused)]
            if refused:
                return refused[0].reason
            self.executed.append(command)
            if isinstance(command, Stop):
                if self._timer is not None:
                    self._timer.cancel()
                    self._timer = None
                    stopped, self._done = self._done, None
                    stopped(Outcome(False, "STOPPED"))
                on_done(Outcome(True))
                return None
            self._done = on_done

            def finish():
                with self._lock:
                    while self.double.running is not None:
                        self.double.tick()
                    done, self._done, self._timer = self._done, None, None
                if done is not None:
                    done(Outcome(True))
            self._timer = threading.Timer(self.motion_s, finish)
            self._timer.daemon = True
            self._timer.start()
            return None

    def hold(self) -> None:
        with self._lock:  # halts what runs, as a stop would, and ends it WATCHDOG
            if self._timer is None:
                return
            self._timer.cancel()
            self.double.submit(Stop())
            done, self._done, self._timer = self._done, None, None
        done(Outcome(False, "WATCHDOG"))

    def close(self) -> None:
        with self._lock:
            self._closed = True
            if self._timer is not None:
                self._timer.cancel()
            done, self._done, self._timer = self._done, None, None
        if done is not None:  # an accepted motion always ends, here with CLOSED
            done(Outcome(False, "CLOSED"))


def _live(robot: AutoRobot, seconds: float):
    from telegrasp.commander.config import CommanderConfig
    from telegrasp.commander.loop import run_commander
    from telegrasp.protocol.aio import start_server
    from telegrasp.protocol.config import NetworkConfig

    key = b"select-key-0123456789"

    async def main():
        server = await start_server(robot, "127.0.0.1", 0, NetworkConfig(), key)
        try:
            cfg = CommanderConfig.model_validate({
                "executor": f"127.0.0.1:{server.address[1]}",
                "decoder": {"method": "cca", "steps_s": [1.0]},
                "gui": {"width": 320, "height": 180},
            })
            op = SelectOperator(TASK)
            result = await run_commander(
                cfg, key, loop_config=LoopConfig(gaze_s=1.0, motion_s=0.3), operator=op,
                use_video=False, max_s=seconds, mode="select")
            return op, result
        finally:
            server.close()
            robot.close()

    return asyncio.run(main())


@pytest.mark.slow
def test_the_commander_in_selection_mode_takes_the_object_to_its_box():
    """Real sockets, client, decoder, GUI thread and virtual subject in real time."""
    robot = AutoRobot()
    op, result = _live(robot, 40.0)
    assert op.success, (op.outcome, [c.command for c in result.commands])
    assert robot.double.contents.get(KITCHEN) == [CYLINDER]
    sent = [c.command for c in result.commands]
    assert "[A,G,5]" in sent and sent[-1] == "[A,P,2]"
    assert all(c.startswith(("[A,", "[S]")) for c in sent)


def test_the_commander_in_selection_mode_sends_nothing_to_a_robot_without_markers():
    robot = AutoRobot(report=False)
    op, result = _live(robot, 20.0)
    assert result.commands == [] and robot.executed == []
    assert not op.success and "no autonomous mode" in op.outcome
    assert isinstance(result.fsm, sel.SelectState) and result.fsm.objects is None
    assert len(result.trials) >= 1


def test_the_cli_takes_a_mode_and_names_a_wrong_one():
    from telegrasp.lab.cli import app
    from typer.testing import CliRunner

    for cmd in (["commander", "--no-video", "--max-s", "0.1"], ["demo", "--out", "x"]):
        out = CliRunner().invoke(app, [*cmd, "--mode", "teleport"])
        assert out.exit_code == 2, out.output
        assert "'teleport' is not one of substep, select" in out.output
    helped = CliRunner().invoke(app, ["demo", "--help"])
    assert "--mode" in helped.output and "select" in helped.output


def test_the_operator_follows_its_object_by_id_after_it_moved():
    """A halted place dropped the cylinder 10 cm from its place: the person still
    knows it (same id); an unknown object that far away is not taken for it."""
    op = SelectOperator(TASK)
    s = sel.observe(sel.initial_state(), AutoRobotDouble(dict(OBJECTS)).state()).state
    first = op.choose(s, RobotState())
    assert sel.action_for(s, first).marker.id == CYLINDER
    moved = dict(OBJECTS)
    moved[CYLINDER] = (200, 0)
    s2 = sel.observe(s, AutoRobotDouble(moved).state()).state
    block = op.choose(s2, RobotState())
    assert sel.action_for(s2, block).marker.id == CYLINDER and not op.finished
    fresh = SelectOperator(TASK)
    assert fresh.choose(s2, RobotState()) is None and "not among" in fresh.outcome
