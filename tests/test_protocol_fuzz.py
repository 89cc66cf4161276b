"""Property-based tests: no input crashes the parsers or moves the robot unless it is valid."""

from __future__ import annotations

import string

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from telegrasp.protocol.commands import (
    Axis,
    BodyError,
    Grasp,
    Posture,
    Release,
    Stop,
    Translate,
    parse_body,
)
from telegrasp.protocol.envelope import (
    Kind,
    Reply,
    Request,
    WireError,
    encode,
    parse_reply,
    parse_request,
)
from telegrasp.protocol.server_core import Drop, Execute, Send, ServerCore
from telegrasp.protocol.state import RobotState

KEY = b"fuzz-key-0123456789"
SID = "0123456789abcdef"

commands = st.one_of(
    st.builds(Translate, st.sampled_from(Axis), st.integers(1, 100) | st.integers(-100, -1)),
    st.builds(Grasp, st.sampled_from(Posture), st.integers(1, 3)),
    st.builds(Release, st.sampled_from(Posture)),
    st.just(Stop()),
)
states = st.builds(
    RobotState,
    x_mm=st.floats(-300, 300).map(lambda v: round(v, 1)),
    y_mm=st.floats(-300, 300).map(lambda v: round(v, 1)),
    z_mm=st.floats(-50, 500).map(lambda v: round(v, 1)),
    posture=st.sampled_from(Posture),
    grip=st.integers(0, 3),
    holding=st.booleans(),
    crushed=st.booleans(),
    busy=st.booleans(),
)
body_alphabet = "[]OTGRSxyzgpme0123456789-,+ ."
fast = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@fast
@given(commands)
def test_body_round_trip(cmd):
    assert parse_body(str(cmd)) == cmd


@fast
@given(st.text(alphabet=body_alphabet, max_size=16) | st.text(max_size=30))
def test_body_parser_only_raises_body_error(text):
    try:
        cmd = parse_body(text)
    except BodyError as exc:
        assert exc.code in ("BAD_BODY", "OUT_OF_RANGE")
    else:
        assert str(cmd) == text  # canonical: nothing accepted that is not formatted so


@fast
@given(
    st.sampled_from(Kind), st.integers(1, 10**17), states, st.sampled_from([None, "STALE", "ok"])
)
def test_reply_round_trip(kind, seq, state, result):
    if kind in (Kind.CMD, Kind.HB):
        return
    if kind is Kind.NAK:
        result = "STALE"
    elif kind is Kind.DONE:
        result = result or "ok"
    else:
        result = None
    rep = Reply(kind, SID, seq, "3fa9c01d", state, result, seq, "ok")
    assert parse_reply(str(rep)) == rep


@fast
@given(st.text(alphabet=string.printable, max_size=120))
def test_envelope_parsers_only_raise_wire_error(text):
    for parse in (parse_request, parse_reply):
        try:
            parse(text)
        except WireError:
            pass


@fast
@given(st.binary(max_size=600))
def test_random_bytes_never_crash_or_move_keyed(data):
    core = ServerCore(key=KEY)
    assert isinstance(core.receive(data, 0.0, RobotState()), Drop)


@fast
@given(st.binary(max_size=600))
def test_random_bytes_unkeyed_execute_only_valid(data):
    core = ServerCore()
    d = core.receive(data, 0.0, RobotState())
    assert isinstance(d, (Send, Execute, Drop))
    if isinstance(d, Execute):
        text = data.decode("ascii").rstrip("\r\n")
        assert text == str(d.command) or f"body={d.command}" in text


def _mutate(data: bytes, ops: list[tuple[int, int, int]]) -> bytes:
    b = bytearray(data)
    for op, pos, val in ops:
        if not b:
            break
        pos %= len(b)
        if op == 0:
            b[pos] ^= 1 << (val % 8)
        elif op == 1:
            del b[pos]
        elif op == 2:
            b.insert(pos, val % 256)
        else:
            b[pos] = val % 256
    return bytes(b)


mutations = st.lists(
    st.tuples(st.integers(0, 3), st.integers(0, 10**6), st.integers(0, 255)), min_size=1, max_size=4
)


@fast
@given(commands, mutations)
def test_mutated_signed_command_never_executes(cmd, ops):
    core = ServerCore(key=KEY, epoch="3fa9c01d")
    good = encode(Request(Kind.CMD, SID, 7, "3fa9c01d", str(cmd)), KEY)
    bad = _mutate(good, ops)
    d = core.receive(bad, 0.0, RobotState())
    if bad != good:
        assert isinstance(d, Drop)
