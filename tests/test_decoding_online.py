"""Live decisions: a block from good samples, "signal bad" (never a block) from bad ones."""

from __future__ import annotations

import numpy as np
from telegrasp.commander.decoding.base import Outcome
from telegrasp.commander.decoding.cca import CCADecoder
from telegrasp.commander.decoding.online import GazeDecider
from telegrasp.commander.decoding.stopping import DynamicStopper, StoppingRule
from telegrasp.commander.eeg.base import make_chunk
from telegrasp.commander.eeg.virtual import VirtualSource
from telegrasp.commander.signal.config import FilterConfig, QualityConfig
from telegrasp.commander.signal.online import SignalBuffer
from telegrasp.commander.virtual.config import PAPER, PopulationConfig
from telegrasp.commander.virtual.stimulus import StimulusGenerator
from telegrasp.commander.virtual.subject import make_subject

STRONG = PopulationConfig(ssvep_uv=20.0, ssvep_sd_db=0.0, trial_gain_sd_db=0.0)


def _setup(damage=None):
    vs = make_subject(PAPER, STRONG, 0, 0)
    stim = StimulusGenerator(PAPER.freqs, PAPER.refresh_hz)
    src = VirtualSource(vs, stim, chunk_s=0.1)
    buf = SignalBuffer(src.info, FilterConfig(), QualityConfig())
    cca = CCADecoder(PAPER.freqs, 250.0)
    stopper = DynamicStopper(cca, StoppingRule((1.0, 2.0), (np.inf, np.inf)))
    decider = GazeDecider(buf, stopper)
    vs.look_at(4, 0.5)  # 9 Hz
    stim.onset(1.0, 4)
    t = 0.0
    i = 0
    while t < 3.5:
        c = src.read()
        if damage is not None:
            c = damage(i, c)
        if c is not None:
            buf.feed(c)
        t = float(src.now)
        i += 1
    return decider, t


def test_good_samples_give_the_attended_block() -> None:
    decider, now = _setup()
    d = decider.decide(1.0, now)
    assert d.outcome is Outcome.BLOCK and d.block == 4


def test_nan_in_window_gives_signal_bad_not_a_block() -> None:
    def nan(i, c):
        if i == 15:
            c.data[2, 1] = np.nan
        return c

    decider, now = _setup(nan)
    d = decider.decide(1.0, now)
    assert d.outcome is Outcome.SIGNAL_BAD and d.block is None and "NaN" in d.reason


def test_gap_in_window_gives_signal_bad() -> None:
    decider, now = _setup(lambda i, c: None if i == 18 else c)
    d = decider.decide(1.0, now)
    assert d.outcome is Outcome.SIGNAL_BAD and "gap" in d.reason


def test_flat_channel_gives_signal_bad() -> None:
    def flat(i, c):
        data = c.data.copy()
        data[0] = 0.001
        return make_chunk(data, c.timestamps)

    decider, now = _setup(flat)
    d = decider.decide(1.0, now)
    assert d.outcome is Outcome.SIGNAL_BAD and "flat" in d.reason


def test_stopped_source_gives_signal_bad() -> None:
    decider, now = _setup(lambda i, c: c if i < 12 else None)  # stops at 1.2 s
    d = decider.decide(1.0, now + 2.0)
    assert d.outcome is Outcome.SIGNAL_BAD and "stopped" in d.reason


def test_samples_not_there_yet_are_undecided_not_signal_bad() -> None:
    # A sender whose clock runs 2 % slow (245 Hz for a nominal 250 Hz): the span since the
    # onset holds fewer samples than nominal, and the decider called that "signal bad".
    from telegrasp.commander.eeg.base import SourceInfo

    buf = SignalBuffer(SourceInfo("amp", ("Oz", "O1", "O2"), 250.0), FilterConfig(),
                       QualityConfig())
    stopper = DynamicStopper(CCADecoder(PAPER.freqs, 250.0),
                             StoppingRule((1.0, 2.0), (np.inf, np.inf)))
    decider = GazeDecider(buf, stopper)
    rng = np.random.default_rng(0)
    outcomes = []
    for i in range(0, 1000, 25):
        ts = (i + np.arange(25)) / 245.0
        buf.feed(make_chunk(rng.standard_normal((3, 25)) * 1e-5, ts))
        d = decider.decide(0.5, float(ts[-1]))
        outcomes.append((d.outcome, d.reason))
    assert not [o for o in outcomes if o[0] is Outcome.SIGNAL_BAD], outcomes
    assert (Outcome.UNDECIDED, "not enough samples yet") in outcomes
    assert outcomes[-1][0] is not Outcome.UNDECIDED  # decided once the samples came
