"""The trial loop's pure core in virtual time: trials, commands, waits, lost links."""

from __future__ import annotations

import pytest
from telegrasp.commander import fsm
from telegrasp.commander.fsm import Substep
from telegrasp.commander.gui.compositor import TrialPhase
from telegrasp.commander.modes import SubstepMode
from telegrasp.commander.trials import (
    BeginTrial,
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
    next_deadline,
    step,
    trial_view,
)
from telegrasp.protocol.commands import Axis, Grasp, Posture, Translate

CFG = LoopConfig(gaze_s=2.0, motion_s=1.0, decide_grace_s=1.0, reply_timeout_s=10.0,
                 gaze_shift_s=0.0)
UP = Health()
NO_EXEC = Health(executor=False)
NO_EEG = Health(eeg=False, eeg_reason="no samples for 1.2 s")
MODE = SubstepMode()
START = fsm.initial_state()


def run(state: LoopState, events: list[tuple[float, object]], cfg: LoopConfig = CFG):
    """Feed (now, event) pairs; returns the final state and all outputs."""
    outs = []
    for now, ev in events:
        s = step(state, ev, now, cfg, MODE)  # type: ignore[arg-type]
        state = s.state
        outs.extend(s.outputs)
    return state, outs


def started(now: float = 0.0) -> LoopState:
    """A loop whose first trial's onset was shown at ``now + 0.02``."""
    s, outs = run(LoopState(START), [(now, Tick(UP)), (now, Tick(UP)),
                                (now + 0.02, OnsetShown(1, now + 0.02))])
    assert outs == [PrepareTrial(1, fsm.initial_state()), BeginTrial(1, fsm.initial_state())]
    assert s.phase is Phase.GAZE and s.onset == pytest.approx(now + 0.02)
    return s


def test_first_tick_with_links_up_begins_a_trial_and_its_onset_starts_the_gaze():
    s = started()
    view = trial_view(s, 0.1, CFG)
    assert view.phase is TrialPhase.ONSET and view.onset == pytest.approx(0.02)
    assert trial_view(s, 1.0, CFG).phase is TrialPhase.GAZE
    # past the window without a decision the indicator still says "ing"
    assert trial_view(s, 2.5, CFG).phase is TrialPhase.GAZE


def test_the_onset_comes_gaze_shift_s_after_the_trial_is_announced():
    cfg = LoopConfig(gaze_s=2.0, gaze_shift_s=0.5)
    s, outs = run(LoopState(START), [(0.0, Tick(UP)), (0.3, Tick(UP))], cfg)
    assert outs == [PrepareTrial(1, fsm.initial_state())] and s.phase is Phase.PREPARE
    assert next_deadline(s, cfg) == pytest.approx(0.5)
    s, outs = run(s, [(0.5, Tick(UP))], cfg)
    assert outs == [BeginTrial(1, fsm.initial_state())]
    # a link lost while the eyes move: back to waiting, no onset
    s, outs = run(LoopState(START), [(0.0, Tick(UP)), (0.2, Tick(NO_EEG)), (0.6, Tick(NO_EEG))],
                  cfg)
    assert [type(o) for o in outs] == [PrepareTrial] and s.phase is Phase.WAITING


def test_nothing_starts_while_a_link_is_down():
    s, outs = run(LoopState(START), [(0.0, Tick(NO_EXEC)), (1.0, Tick(NO_EEG))])
    assert outs == [] and s.phase is Phase.WAITING
    assert "executor lost" in (NO_EXEC.status() or "")
    assert "EEG lost (no samples" in (NO_EEG.status() or "")
    assert UP.status() is None


def test_a_decided_block_sends_the_table_command_and_the_next_trial_waits_for_the_reply():
    s = started()
    s, outs = run(s, [(0.7, Decided(1, "block", 3))])  # block 3 = screen right = +y
    cmd = Translate(Axis.Y, 50)
    assert outs == [TrialEnded(1, "block", 3, pytest.approx(0.68)), SendCommand(cmd)]
    assert s.phase is Phase.MOTION and s.fsm.awaiting == cmd
    assert trial_view(s, 0.8, CFG).decided == 3
    # the motion time has passed but the robot has not answered: no new trial
    s, outs = run(s, [(2.0, Tick(UP))])
    assert outs == [] and s.phase is Phase.MOTION
    assert next_deadline(s, CFG) == pytest.approx(1.7)
    s, outs = run(s, [(2.1, Replied(fsm.CommandDone(cmd, ok=True))), (2.12, Tick(UP))])
    assert outs == [PrepareTrial(2, s.fsm)] and s.trial == 2 and s.phase is Phase.PREPARE


def test_result_is_shown_for_motion_s_even_when_the_reply_is_quick():
    s = started()
    s, _ = run(s, [(0.7, Decided(1, "block", 3))])
    s, outs = run(s, [(0.9, Replied(fsm.CommandDone(Translate(Axis.Y, 50), ok=True))),
                      (1.5, Tick(UP))])
    assert outs == [] and s.phase is Phase.MOTION
    s, outs = run(s, [(1.71, Tick(UP))])
    assert isinstance(outs[0], PrepareTrial)


def test_next_step_changes_substep_without_a_command():
    s = started()
    s, outs = run(s, [(0.7, Decided(1, "block", 5))])
    assert outs[1:] == [SubstepShown(Substep.TRANSLATE, Substep.POSTURE)]
    assert not any(isinstance(o, SendCommand) for o in outs)
    s, outs = run(s, [(1.8, Tick(UP))])
    assert outs == [PrepareTrial(2, s.fsm)] and s.fsm.substep is Substep.POSTURE


@pytest.mark.parametrize("outcome", ["no_control", "signal_bad"])
def test_no_control_and_bad_signal_send_nothing(outcome):
    s = started()
    s, outs = run(s, [(0.7, Decided(1, outcome, None, "gap of 12 samples"))])
    assert [type(o) for o in outs] == [TrialEnded]
    if outcome == "signal_bad":
        assert "gap of 12 samples" in (s.fsm.notice or "")
    s, outs = run(s, [(1.8, Tick(UP))])
    assert isinstance(outs[0], PrepareTrial)


def test_a_link_lost_during_the_gaze_abandons_the_trial_and_its_decision_sends_nothing():
    s = started()
    s, outs = run(s, [(0.5, Tick(NO_EXEC)), (0.7, Decided(1, "block", 3))])
    assert outs == [] and s.phase is Phase.WAITING and s.fsm.awaiting is None
    # back: a fresh trial, whose number differs, so a late onset of the old one is ignored
    s, outs = run(s, [(3.0, Tick(UP)), (3.01, OnsetShown(1, 3.01))])
    assert outs == [PrepareTrial(2, s.fsm)] and s.phase is Phase.PREPARE
    s, outs = run(s, [(3.02, Tick(UP)), (3.03, OnsetShown(1, 3.03))])
    assert outs == [BeginTrial(2, s.fsm)] and s.phase is Phase.STARTING
    s, _ = run(s, [(3.04, OnsetShown(2, 3.04))])
    assert s.phase is Phase.GAZE


def test_an_undecided_trial_is_given_up_after_the_window_and_grace():
    s = started()
    s, outs = run(s, [(2.9, Tick(UP))])
    assert outs == []
    s, outs = run(s, [(3.1, Tick(UP))])
    assert [type(o) for o in outs] == [TrialEnded] and outs[0].outcome == "undecided"
    s, outs = run(s, [(3.12, Tick(UP))])
    assert isinstance(outs[0], PrepareTrial)


def test_the_grasp_waits_for_the_ascent_and_moves_to_the_box_substep():
    state = LoopState(phase=Phase.GAZE, fsm=fsm.FsmState(Substep.GRIP_FORCE, Posture.ENVELOPE),
                      trial=7, onset=10.0, health=UP)
    s, outs = run(state, [(10.7, Decided(7, "block", 1))])  # block 1 = middle = level 2
    grasp = Grasp(Posture.ENVELOPE, 2)
    assert SendCommand(grasp) in outs and s.fsm.substep is Substep.ASCENDING
    s, outs = run(s, [(14.0, Tick(UP))])
    assert outs == []  # the robot ascends on its own
    s, outs = run(s, [(15.0, Replied(fsm.CommandDone(grasp, ok=True))), (15.02, Tick(UP))])
    assert SubstepShown(Substep.ASCENDING, Substep.TO_BOX) in outs
    assert isinstance(outs[-1], PrepareTrial) and s.fsm.substep is Substep.TO_BOX


def test_a_reply_that_never_comes_is_reported_failed_after_the_timeout():
    s = started()
    s, _ = run(s, [(0.7, Decided(1, "block", 3))])
    s, outs = run(s, [(10.5, Tick(UP))])
    assert outs == []
    s, outs = run(s, [(10.8, Tick(UP))])
    assert s.fsm.awaiting is None and "NO_REPLY" in (s.fsm.notice or "")
    assert isinstance(outs[-1], PrepareTrial)


def test_a_stalled_onset_is_asked_for_again():
    s, outs = run(LoopState(START), [(0.0, Tick(UP)), (0.0, Tick(UP)), (2.5, Tick(UP))])
    assert [type(o) for o in outs] == [PrepareTrial, BeginTrial, PrepareTrial]
    assert [o.trial for o in outs if isinstance(o, PrepareTrial)] == [1, 2]


def test_loop_config_rejects_bad_values():
    with pytest.raises(ValueError, match="gaze_s must be > 0"):
        LoopConfig(gaze_s=0)
    with pytest.raises(ValueError, match="motion_s"):
        LoopConfig(motion_s=-1)


def test_links_that_were_never_up_are_not_called_lost():
    h = Health(executor=False, video=False, connected=False)
    assert h.status() == "executor not up yet; video not up yet: waiting, nothing is sent"
    assert not h.ok and Health().ok
