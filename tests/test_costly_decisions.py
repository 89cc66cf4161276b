"""Costly decisions: a block whose action cannot be undone needs a surer decision.

In the box substep the release block drops the object wherever the hand is;
a wrong release there ends the task.  The stopper holds such a block to
stricter margins (learned at a higher target accuracy): below them it keeps
gazing, and at the longest window it decides "no control" (nothing is sent,
the operator looks again) rather than risk it.
"""

from __future__ import annotations

import numpy as np
import pytest
from telegrasp.commander import fsm
from telegrasp.commander.decoding.base import Outcome
from telegrasp.commander.decoding.stopping import DynamicStopper, StoppingRule
from telegrasp.commander.fsm import Substep
from telegrasp.commander.modes import SubstepMode, costly_blocks


class _Fixed:
    """A decoder double whose scores are set by the test."""

    rate = 250.0
    calibrated = False

    def __init__(self, scores: list[float]) -> None:
        self.scores = np.asarray(scores, float)

    def decision_function(self, window: np.ndarray) -> np.ndarray:
        return self.scores


def _stopper(scores: list[float], strict: tuple[float, ...] | None) -> DynamicStopper:
    return DynamicStopper(_Fixed(scores), StoppingRule((0.5, 1.0), (0.05, 0.0), None, strict))


WIN_EARLY = np.zeros((9, 130))  # past the first step only
WIN_LAST = np.zeros((9, 250))  # the longest window


def test_an_ordinary_block_is_decided_at_the_ordinary_margin():
    s = _stopper([0.5, 0.4, 0.1], strict=(0.3, 0.2))
    d = s.decide(WIN_EARLY, costly=frozenset({1}))
    assert d.outcome is Outcome.BLOCK and d.block == 0


def test_a_costly_block_below_its_strict_margin_keeps_gazing_then_sends_nothing():
    s = _stopper([0.5, 0.4, 0.1], strict=(0.3, 0.2))
    early = s.decide(WIN_EARLY, costly=frozenset({0}))
    assert early.outcome is Outcome.UNDECIDED and "costly" in early.reason
    last = s.decide(WIN_LAST, costly=frozenset({0}))
    assert last.outcome is Outcome.NO_CONTROL and "costly" in last.reason


def test_a_sure_costly_block_is_decided():
    s = _stopper([0.9, 0.4, 0.1], strict=(0.3, 0.2))
    d = s.decide(WIN_EARLY, costly=frozenset({0}))
    assert d.outcome is Outcome.BLOCK and d.block == 0


def test_without_strict_margins_costly_blocks_are_like_any_other():
    s = _stopper([0.5, 0.4, 0.1], strict=None)
    assert s.decide(WIN_EARLY, costly=frozenset({0})).outcome is Outcome.BLOCK


def test_a_rule_needs_one_strict_margin_per_step():
    with pytest.raises(ValueError, match="strict margin per step"):
        _stopper([0.5, 0.4], strict=(0.3,))


def test_the_release_over_the_box_substep_is_the_costly_block():
    state = fsm.FsmState(substep=Substep.TO_BOX)
    blocks = costly_blocks(state)
    assert blocks and all(isinstance(fsm.action_for(Substep.TO_BOX, b, fsm.BLOCK_TABLE),
                                     fsm.ReleaseHeld) for b in blocks)
    assert SubstepMode().costly(state) == blocks
    for sub in Substep:
        if sub is not Substep.TO_BOX:
            assert costly_blocks(fsm.FsmState(substep=sub)) == frozenset()


def test_build_stopper_learns_strict_margins_from_the_calibration(tmp_path):
    from telegrasp.commander.decoding.config import DecoderConfig, build_stopper
    from telegrasp.commander.virtual.config import PRESETS, VirtualSubjectConfig
    from telegrasp.lab.demo import calibrate_virtual, gaze_steps

    v = VirtualSubjectConfig(subject=0, seed=0)
    cal = calibrate_virtual(v, tmp_path / "cal.npz", trials=36)
    p = PRESETS[v.preset]
    steps = gaze_steps(2.0)
    on = build_stopper(DecoderConfig(method="tdca", steps_s=steps, calibration=cal),
                       np.array(p.freqs), float(p.rate), tuple(p.ch_names))
    off = build_stopper(DecoderConfig(method="tdca", steps_s=steps, calibration=cal,
                                      costly_accuracy=None),
                        np.array(p.freqs), float(p.rate), tuple(p.ch_names))
    assert off.rule.strict_margins is None
    strict = on.rule.strict_margins
    assert strict is not None and len(strict) == len(steps)
    # at least as strict as the ordinary thresholds wherever both are finite
    for a, b in zip(strict[:-1], on.rule.margins[:-1], strict=True):
        assert a >= b or not np.isfinite(b)
    assert np.isfinite(strict[-1])  # a costly block can always be chosen at the end


def test_in_the_selection_mode_the_box_blocks_are_costly():
    from telegrasp.commander import select
    from telegrasp.commander.modes import SelectMode
    from telegrasp.protocol.state import Marker, RobotState

    mode = SelectMode()
    st = mode.initial_state()
    robot = RobotState(objects=(Marker(1, 100, 100, 0, 0),),
                       boxes=(Marker(1, 300, 100, 200, 200), Marker(2, 400, 100, 200, -200)))
    st = mode.observe(st, robot).state
    assert st.screen is select.Screen.OBJECTS and mode.costly(st) == frozenset()
    st = select.SelectState(**{**{f: getattr(st, f) for f in st.__dataclass_fields__},
                               "screen": select.Screen.BOXES})
    blocks = mode.costly(st)
    assert len(blocks) == 2
    assert all(isinstance(select.action_for(st, b), select.PickBox) for b in blocks)
