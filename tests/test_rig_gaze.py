"""The rig's gaze follower: marker text and time in, the subject's look_at calls out."""

from __future__ import annotations

import logging

import pytest
from telegrasp.commander.virtual.gaze import GazeFollower, Look


def test_cue_looks_at_the_target_half_a_second_later_and_gaze_end_looks_away() -> None:
    g = GazeFollower(6)
    assert g.feed("cue trial=1 target=3", 10.0) == [Look(2, 10.5)]
    assert g.feed("onset trial=1 substep=calibration intended=3", 12.0) == []
    assert g.feed("gaze_end trial=1", 16.0) == [Look(None, 16.0)]
    assert g.feed("feedback trial=1 target=3 chosen=3", 16.0) == []
    assert g.feed("cue trial=2 target=none", 18.0) == [Look(None, 18.5)]
    assert g.feed("end trials=2", 30.0) == [Look(None, 30.0)]


def test_intent_looks_at_its_block_from_the_marker_time() -> None:
    g = GazeFollower(6)
    assert g.feed("intent trial=1 block=6", 5.0) == [Look(5, 5.0)]
    assert g.feed("intent trial=2 block=none", 9.0) == [Look(None, 9.0)]
    assert g.feed("decision trial=2 outcome=selected block=4 intended=None gaze_s=2", 9.5) == []


def test_looks_never_go_back_in_time() -> None:
    g = GazeFollower(6)
    assert g.feed("cue trial=1 target=2", 10.0) == [Look(1, 10.5)]
    # a gaze end stamped before the cued gaze landed still comes after it
    assert g.feed("gaze_end trial=1", 10.2) == [Look(None, 10.5)]
    assert g.reset(3.0) == [Look(None, 10.5)]
    assert g.reset(20.0) == [Look(None, 20.0)]


def test_blocks_out_of_range_or_malformed_look_at_none(caplog: pytest.LogCaptureFixture) -> None:
    g = GazeFollower(3)  # an exo subject: blocks 1..3
    with caplog.at_level(logging.WARNING):
        assert g.feed("intent trial=1 block=5", 1.0) == [Look(None, 1.0)]
        assert g.feed("intent trial=2 block=5", 2.0) == [Look(None, 2.0)]
        assert g.feed("intent trial=3 block=x", 3.0) == [Look(None, 3.0)]
    assert caplog.text.count("names block 5") == 1  # said once
    assert "is not a number" in caplog.text
    assert g.feed("intent trial=4", 4.0) == []
    assert g.feed("cue trial=5", 5.0) == []
    assert g.feed("", 6.0) == []
    assert g.feed("status ok", 7.0) == []


def test_free_selection_chooses_every_block_and_says_so_once(
        caplog: pytest.LogCaptureFixture) -> None:
    g = GazeFollower(6, seed=4)
    with caplog.at_level(logging.WARNING):
        looks = [g.feed(f"cue trial={n} target=free", 10.0 * n)[0] for n in range(1, 13)]
    assert caplog.text.count("free selection") == 1
    assert all(lk.t == 10.0 * n + 0.5 for n, lk in enumerate(looks, 1))
    blocks = [lk.block for lk in looks]
    assert sorted(blocks[:6]) == sorted(blocks[6:]) == list(range(6))
    again = GazeFollower(6, seed=4)
    assert [again.feed("cue trial=1 target=free", 1.0)[0].block] == blocks[:1]


def test_cue_shift_is_a_setting_and_blocks_must_exist() -> None:
    assert GazeFollower(6, cue_shift_s=0.0).feed("cue trial=1 target=1", 2.0) == [Look(0, 2.0)]
    with pytest.raises(ValueError, match="n_blocks"):
        GazeFollower(0)
