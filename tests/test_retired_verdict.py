"""A verdict that comes after its session left the LRU table still counts.

With a key, a session pushed out of the LRU table keeps its high-water marks
in a second table (PROTOCOL.md §7.1).  When that happens while its command's
verdict is pending, the verdict must still be cached for the retransmissions
of that command, and its completion recorded for ``done=``: otherwise every
retransmission is dropped as a duplicate and the commander reports the
command lost although it ran.
"""

from __future__ import annotations

from telegrasp.protocol.envelope import Kind, Request, encode, parse_reply, split_mac
from telegrasp.protocol.server_core import Execute, Send, ServerCore
from telegrasp.protocol.state import RobotState

KEY = b"0123456789abcdefghijklmnopqrstuv"
A, B = "aaaaaaaaaaaaaaaa", "bbbbbbbbbbbbbbbb"


def _cmd(core: ServerCore, sid: str, seq: int, body: str = "[O,T,x,30]") -> bytes:
    return encode(Request(Kind.CMD, sid, seq, core.epoch, body), KEY)


def _reply(data: bytes):  # noqa: ANN202
    return parse_reply(split_mac(data)[0].decode("ascii"))


def _retired_while_pending() -> ServerCore:
    core = ServerCore(key=KEY, max_sessions=1)
    st = RobotState()
    assert isinstance(core.receive(_cmd(core, A, 1), 0.0, st), Execute)
    # another commander's command pushes A out of the table while A's verdict is pending
    assert isinstance(core.receive(_cmd(core, B, 1, "[S]"), 0.01, st), Execute)
    assert core.counters["sessions_retired"] == 1
    return core


def test_a_retransmission_gets_the_verdict_of_a_retired_session():
    core = _retired_while_pending()
    ack = core.executed(A, 1, None, RobotState())
    again = core.receive(_cmd(core, A, 1), 0.1, RobotState(x_mm=30))
    assert isinstance(again, Send), again  # before: Drop("DUPLICATE"), for ever
    assert again.data == ack  # the cached reply, byte for byte
    assert _reply(again.data).kind is Kind.ACK


def test_a_retired_session_records_its_completion():
    core = _retired_while_pending()
    core.executed(A, 1, None, RobotState())
    done = _reply(core.completed(A, 1, True, None, RobotState()))
    assert (done.done_seq, done.done_result) == (1, "ok")
    # the session comes back with its next command: its replies carry the completion
    assert isinstance(core.receive(_cmd(core, A, 2), 0.2, RobotState()), Execute)
    ack = _reply(core.executed(A, 2, None, RobotState()))
    assert (ack.done_seq, ack.done_result) == (1, "ok")


def test_a_refusal_of_a_retired_session_is_cached_too():
    core = _retired_while_pending()
    nak = core.executed(A, 1, "STALLED", RobotState())
    again = core.receive(_cmd(core, A, 1), 0.1, RobotState())
    assert isinstance(again, Send) and again.data == nak
