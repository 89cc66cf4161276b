"""The live shell and the lab's lockstep drive the same session: same decisions, same commands.

:func:`telegrasp.commander.loop.run_commander` runs a session in real time on
loopback against a command server with the recording robot double; the lab's
:class:`telegrasp.lab.taskbench.SimulatedSession` runs one in simulated time
against a lockstep version of the same double.  Both get the same seeded
virtual subject (a strong, steady one, so that its decisions do not hang on
where a window falls in the noise) and the same scripted operator, and must
decide the same blocks and send the same commands, in the same order.  About
15-25 s, most of it the live session's real time.  A last test drives the
session alone, sans-IO, with a decoder double.
"""

from __future__ import annotations

import asyncio
from typing import Any

import pytest
from robot_double import RecordingRobot
from telegrasp.commander import fsm
from telegrasp.commander.config import CommanderConfig
from telegrasp.commander.fsm import FsmState
from telegrasp.commander.loop import run_commander
from telegrasp.commander.session import CommanderSession, Operator
from telegrasp.commander.trials import LoopConfig, TrialEnded
from telegrasp.lab.taskbench import SimulatedSession
from telegrasp.protocol.aio import start_server
from telegrasp.protocol.config import NetworkConfig
from telegrasp.protocol.state import RobotState

KEY = b"0123456789abcdef0123"
#: Blocks looked at, trial by trial, in the translate substep and the posture one:
#: right, up, left, next (no command), previous (back, no command), down.
SCRIPT = (3, 1, 2, 5, 6, 4)
TIMING = LoopConfig(gaze_s=1.0, motion_s=0.3)
#: A subject whose response is large and the same in every trial.
SUBJECT = {"subject": 0, "seed": 7,
           "population": {"ssvep_uv": 40.0, "ssvep_sd_db": 0.0, "trial_gain_sd_db": 0.0}}


class ScriptedOperator(Operator[FsmState]):
    """Looks at the blocks of :data:`SCRIPT` in turn, then is done."""

    def __init__(self) -> None:
        self.left = list(SCRIPT)
        self.finished = False

    def choose(self, fsm_state: FsmState, robot: RobotState | None, now: float) -> int | None:
        if not self.left:
            self.finished = True
            return None
        return self.left.pop(0)

    def observe(self, ended: TrialEnded, fsm_state: FsmState, robot: RobotState | None) -> None:
        pass


class LockstepRobot(RecordingRobot):
    """The recording double with the simulation's clock: what the lockstep steps."""

    time = 0.0
    last_plan = None

    def run_for(self, seconds: float) -> None:
        self.time += seconds


def _config(port: int) -> CommanderConfig:
    return CommanderConfig.model_validate({
        "executor": f"127.0.0.1:{port}",
        "decoder": {"method": "cca", "steps_s": [1.0]},
        "gui": {"width": 320, "height": 180},
        "eeg": {"source": "virtual", "virtual": SUBJECT},
    })


def _live() -> tuple[list[tuple[Any, ...]], list[str], list[str]]:
    async def main() -> tuple[list[tuple[Any, ...]], list[str], list[str]]:
        robot = RecordingRobot()
        server = await start_server(robot, "127.0.0.1", 0, NetworkConfig(), KEY)
        try:
            result = await run_commander(_config(server.address[1]), KEY, loop_config=TIMING,
                                         operator=ScriptedOperator(), use_video=False,
                                         max_s=40.0)
        finally:
            server.close()
            robot.close()
        assert result.error is None, result.error
        trials = [(t.substep, t.intended, t.outcome, t.decided) for t in result.trials]
        return trials, [c.command for c in result.commands], [str(c) for c in robot.executed]

    return asyncio.run(main())


def _lockstep() -> tuple[list[tuple[Any, ...]], list[str], list[str], SimulatedSession]:
    cfg = _config(9)
    robot = LockstepRobot()
    sess = SimulatedSession(robot, cfg.decoder, cfg.eeg.virtual, ScriptedOperator(),
                            fsm.initial_state(), TIMING, eeg=cfg.eeg)
    try:
        while not sess.core.finished and sess.elapsed < 40.0:
            sess.poll()
    finally:
        sess.close()
    trials = [(t.substep, t.intended, t.outcome, t.decided) for t in sess.core.trials]
    return trials, list(sess.commands), [str(c) for c in robot.executed], sess


def test_the_live_shell_and_the_lockstep_decide_and_send_the_same() -> None:
    live_trials, live_sent, live_done = _live()
    lock_trials, lock_sent, lock_done, sess = _lockstep()
    assert isinstance(sess.core, CommanderSession)
    assert [t[1] for t in lock_trials] == list(SCRIPT)  # every scripted trial ran
    assert lock_trials == live_trials
    assert lock_sent == live_sent == lock_done == live_done
    # the right, up, left and down moves; "next" and "previous" send nothing
    assert lock_sent == ["[O,T,y,50]", "[O,T,x,-50]", "[O,T,y,-50]", "[O,T,x,50]"]
    assert all(t[2] == "block" and t[3] == t[1] for t in lock_trials)


class _Decider:
    """A decoder double: undecided until told which class (0-based) it sees."""

    class buffer:  # noqa: N801 - the attribute GazeDecider has
        @staticmethod
        def feed(chunk: object) -> None:
            pass

    latency_s = 0.14  # as GazeDecider: where its windows start after the onset

    def __init__(self) -> None:
        self.block: int | None = None

    def decide(self, onset: float, now: float, costly: frozenset[int]) -> Any:
        import numpy as np
        from telegrasp.commander.decoding.base import Decision, Outcome

        if self.block is None:
            return Decision(Outcome.UNDECIDED, None, np.zeros(0))
        return Decision(Outcome.BLOCK, self.block, np.zeros(6))


def test_the_session_says_when_it_needs_time_and_what_to_do() -> None:
    """Sans-IO: inputs and ``now`` in, effects out; the deadlines lie ahead, never behind."""
    from telegrasp.commander.modes import SubstepMode
    from telegrasp.commander.session import LookAt, Mark, ShowOnset, ShowScreen, Submit
    from telegrasp.protocol.client_core import Completed, StateUpdate

    decider = _Decider()
    s: CommanderSession[FsmState] = CommanderSession(
        SubstepMode(), decider, TIMING, operator=ScriptedOperator())  # type: ignore[arg-type]

    def tick(now: float) -> list[Any]:
        s.receive_eeg(None, now)  # type: ignore[arg-type]  # the double's buffer takes anything
        return s.handle_timer(now)

    assert s.handle_link_event(StateUpdate(RobotState()), 0.0) == []
    first = tick(0.0)
    assert first[0] == LookAt(3, 0.0) and isinstance(first[-1], ShowScreen)
    assert s.next_deadline() == TIMING.gaze_shift_s  # the onset is asked for then
    onset = tick(0.5)
    assert [type(e) for e in onset if not isinstance(e, ShowScreen)] == [ShowOnset]
    mark = s.frame_shown(1, 0.52, 0.53)[0]
    assert isinstance(mark, Mark) and mark.text.startswith("onset trial=1")
    assert s.next_deadline() == pytest.approx(1.02)  # the indicator's "on" ends 0.5 s in...
    tick(1.02)
    assert s.next_deadline() == pytest.approx(2.02)  # ... then the EEG would be stale
    decider.block = 2  # class 2 is block 3: right
    sent = [e for e in tick(1.7) if isinstance(e, Submit)]
    assert [str(e.command) for e in sent] == ["[O,T,y,50]"]
    assert isinstance(s.submitted(1, sent[0].command, 1.7)[0], Mark)
    # the result is shown until 2.0; then the session waits for the reply: the deadlines
    # ahead are the EEG's and the reply's timeout, none in the past (the shell never spins)
    tick(2.1)
    assert s.next_deadline() == pytest.approx(3.1)
    s.handle_link_event(Completed(1, sent[0].command, True, None, RobotState()), 2.2)
    assert any(isinstance(e, LookAt) and e.block == 1 for e in tick(2.2))
    assert [(t.intended, t.decided) for t in s.trials] == [(3, 3)]
