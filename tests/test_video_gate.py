"""The decode/show gate (pure) and the server's fan-out bookkeeping (pure)."""

from __future__ import annotations

import pytest
from telegrasp.commander.video.gate import FrameGate
from telegrasp.commander.video.receiver import is_stale, reconnect_delay, unwrap_pts
from telegrasp.executor.video.encoder import KeyframeLimiter
from telegrasp.executor.video.fanout import Drop, Fanout
from telegrasp.protocol.video_stamp import Stamp


def s(seq: int, stream: int = 1) -> Stamp:
    return Stamp(stream, seq, 0)


# (damaged, irap, seq) per unit, and whether it is decoded: the rule as a table.
SCENARIOS = {
    "starts at the first keyframe": (
        [(None, False, 0), (None, False, 1), (None, True, 2), (None, False, 3)],
        [False, False, True, True],
    ),
    "damage freezes until the next keyframe": (
        [(None, True, 0), (None, False, 1), ("cut", False, 2), (None, False, 3), (None, True, 4)],
        [True, True, False, False, True],
    ),
    "a sequence gap freezes until the next keyframe": (
        [(None, True, 0), (None, False, 1), (None, False, 3), (None, False, 4), (None, True, 5)],
        [True, True, False, False, True],
    ),
    "a damaged keyframe does not count": (
        [(None, True, 0), ("crc", True, 1), (None, False, 2), (None, True, 3)],
        [True, False, False, True],
    ),
}


@pytest.mark.parametrize("name", SCENARIOS)
def test_gate_table(name: str) -> None:
    units, expected = SCENARIOS[name]
    gate = FrameGate()
    got = [gate.admit(d, k, s(q)) for d, k, q in units]
    assert got == expected


def test_gate_counts_lost_frames_and_streams() -> None:
    gate = FrameGate()
    for q in (0, 1, 5):
        gate.admit(None, q == 0, s(q))
    assert gate.counters.lost == 3
    gate.restart()
    assert gate.admit(None, False, s(0, stream=2)) is False  # new stream mid-GOP
    assert gate.admit(None, True, s(1, stream=2)) is True
    assert gate.counters.streams == 2


def test_gap_and_decode_error_need_a_keyframe() -> None:
    gate = FrameGate()
    assert gate.admit(None, True, None)
    gate.gap("lost sync")
    assert not gate.admit(None, False, None)
    assert gate.admit(None, True, None)
    gate.decode_error("bad slice")
    assert gate.need_key and "decode error" in (gate.reason or "")
    assert not gate.admit(None, False, None)


def test_decoder_corrupt_flag_is_never_shown() -> None:
    gate = FrameGate()
    gate.admit(None, True, None)
    assert gate.decoded(corrupt=False)
    assert not gate.decoded(corrupt=True)
    assert gate.counters.rejected_corrupt == 1 and gate.need_key


def test_stale_and_pts_unwrap() -> None:
    assert is_stale(None, 5.0, 0.2)
    assert not is_stale(4.9, 5.0, 0.2)
    assert is_stale(4.7, 5.0, 0.2)
    t = 1_797_000_000.123
    pts = round(t * 90_000) % (1 << 33)
    assert unwrap_pts(pts, t + 0.5) == pytest.approx(t, abs=1e-4)
    assert unwrap_pts(pts, t - 3600) == pytest.approx(t, abs=1e-4)


def test_keyframe_limiter() -> None:
    lim = KeyframeLimiter(0.25)
    assert not lim.should_force(0.0)
    lim.request()
    assert lim.should_force(0.0)
    lim.keyframe_sent(0.0, forced=True)
    lim.request()
    assert not lim.should_force(0.1)  # too soon: kept, not dropped
    assert lim.should_force(0.26)
    lim.keyframe_sent(0.3, forced=False)  # a regular keyframe serves the request
    assert not lim.should_force(1.0)
    lim.request()
    g = lim.generation
    lim.cancel(g)  # its viewer left: nothing is pending any more
    assert not lim.pending and not lim.should_force(2.0)
    lim.request()
    g = lim.generation
    lim.request()  # another viewer joined after g was read: its request stays
    lim.cancel(g)
    assert lim.pending and lim.should_force(2.0)


def test_fanout_replays_the_current_gop_to_a_joining_viewer() -> None:
    fan = Fanout(max_queue_bytes=1000, max_lag_s=0.5)
    fan.publish(b"p", key=False, now=0.0)  # before any keyframe: nothing to replay
    fan.add(1, "early", 0.0)
    assert fan.pending(1) is None
    fan.publish(b"K", key=True, now=1.0)
    fan.publish(b"q", key=False, now=1.1)
    fan.add(2, "late", 2.0)
    got = b""
    while (v := fan.pending(2)) is not None:
        got += bytes(v)
        fan.sent(2, len(v))
    assert got == b"Kq"
    assert fan.check(2.1) == [Drop(1, fan.check(2.1)[0].reason)]  # only the stalled one
    # A GOP too large for half the queue is not replayed: the viewer waits for a keyframe.
    big = Fanout(max_queue_bytes=100, max_lag_s=1.0)
    big.publish(b"K" * 80, key=True, now=0.0)
    big.add(1, "v", 0.0)
    assert big.pending(1) is None


def test_fanout_starts_viewers_at_keyframes() -> None:
    fan = Fanout(max_queue_bytes=1000, max_lag_s=1.0, gop_cache=False)
    fan.add(1, "a", 0.0)
    assert fan.publish(b"P" * 10, key=False, now=0.0) == []
    assert fan.pending(1) is None
    fan.publish(b"K" * 10, key=True, now=0.1)
    fan.publish(b"p" * 10, key=False, now=0.2)
    assert bytes(fan.pending(1)) == b"K" * 10
    fan.sent(1, 4)
    assert bytes(fan.pending(1)) == b"K" * 6
    fan.sent(1, 6)
    assert bytes(fan.pending(1)) == b"p" * 10
    fan.sent(1, 10)
    assert fan.pending(1) is None


def test_fanout_drops_viewers_that_fall_behind() -> None:
    fan = Fanout(max_queue_bytes=100, max_lag_s=0.5)
    fan.add(1, "slow", 0.0)
    fan.add(2, "fast", 0.0)
    drops = []
    for i in range(8):
        drops += fan.publish(b"x" * 20, key=i == 0, now=i * 0.01)
        while (v := fan.pending(2)) is not None:
            fan.sent(2, len(v))
    assert [d.viewer for d in drops] == [1, 1, 1]  # reported while it stays (the caller removes)
    assert "bytes unsent" in drops[0].reason
    fan2 = Fanout(max_queue_bytes=10**6, max_lag_s=0.5)
    fan2.add(1, "stuck", 0.0)
    fan2.publish(b"k", key=True, now=0.0)
    assert fan2.check(0.4) == []
    assert [d.viewer for d in fan2.check(0.6)] == [1]
    assert "behind" in fan2.check(0.6)[0].reason


def test_reconnect_delay_backs_off_only_after_fruitless_connections() -> None:
    assert reconnect_delay(0.1, 2.0, 0) == 0.1  # a stream that ended after frames
    assert [reconnect_delay(0.1, 2.0, n) for n in (1, 2, 3, 4)] == pytest.approx(
        [0.1, 0.2, 0.4, 0.8]
    )
    assert reconnect_delay(0.1, 2.0, 10) == 2.0 and reconnect_delay(0.1, 2.0, 10_000) == 2.0
    assert reconnect_delay(5.0, 2.0, 3) == 5.0  # never below the normal wait
