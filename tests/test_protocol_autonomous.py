"""The autonomous-mode extension of the protocol: ``[A,G,id]``, ``[A,P,box]`` and markers.

Golden vectors (layers ``auto-*`` of protocol/vectors.json, rendered into
PROTOCOL.md §9), round trips of the parser and formatter, refusal of every
malformed marker token, and the bound on how many markers fit in a datagram.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from telegrasp.protocol.commands import (
    MAX_BOX_ID,
    MAX_OBJECT_ID,
    AutoGrasp,
    AutoPlace,
    BodyError,
    Posture,
    parse_body,
)
from telegrasp.protocol.envelope import (
    MAX_DATAGRAM,
    Kind,
    Reply,
    WireError,
    check_text,
    encode,
    parse_reply,
    split_mac,
    verify,
)
from telegrasp.protocol.server_core import Drop, Execute, Send, ServerCore
from telegrasp.protocol.state import Marker, RobotState

ROOT = Path(__file__).resolve().parents[1]
DOC = json.loads((ROOT / "protocol" / "vectors.json").read_text())
VECTORS = DOC["vectors"]
SID = "9f3a0c1d2e4b5a69"
KEY = b"autonomous-key-0001"


def _layer(name: str) -> list:
    return [pytest.param(v, id=v["name"]) for v in VECTORS if v["layer"] == name]


def _signed_part(vector: dict) -> str:
    if vector["key"] is None:
        return vector["datagram"]
    head = verify(vector["datagram"].encode("ascii"), vector["key"].encode())
    assert head is not None, "golden tag does not verify"
    return head.decode()


def _markers(ms: tuple[Marker, ...] | None) -> list | None:
    return None if ms is None else [[m.id, m.u, m.v, m.x_mm, m.y_mm] for m in ms]


# -- golden vectors --------------------------------------------------------------------------

def test_the_extension_has_vectors_of_every_kind():
    layers = {v["layer"] for v in VECTORS}
    assert {"auto-body", "auto-reply", "auto-server"} <= layers
    ok = [v for v in VECTORS if v["layer"] == "auto-reply" and v["expect"]["ok"]]
    assert any(v["key"] for v in ok) and len(ok) >= 6


@pytest.mark.parametrize("vector", _layer("auto-body"))
def test_body_vectors(vector):
    expect = vector["expect"]
    if expect["ok"]:
        cmd = parse_body(vector["datagram"])
        if isinstance(cmd, AutoGrasp):
            got = {"op": "auto_grasp", "obj": cmd.obj}
        else:
            assert isinstance(cmd, AutoPlace)
            got = {"op": "auto_place", "box": cmd.box}
        assert got == expect["value"]
        assert str(cmd) == vector["datagram"]
    else:
        with pytest.raises(BodyError) as err:
            parse_body(vector["datagram"])
        assert err.value.code == expect["reason"]


@pytest.mark.parametrize("vector", _layer("auto-reply"))
def test_reply_vectors(vector):
    expect = vector["expect"]
    if not expect["ok"]:
        with pytest.raises(WireError) as err:
            parse_reply(_signed_part(vector))
        assert err.value.code == expect["reason"]
        return
    rep = parse_reply(_signed_part(vector))
    s = rep.state
    got = {
        "kind": rep.kind.value, "sid": rep.sid, "seq": rep.seq, "epoch": rep.epoch,
        "result": rep.result, "pos": [s.x_mm, s.y_mm, s.z_mm], "post": s.posture.value,
        "grip": s.grip, "hold": s.holding, "crush": s.crushed, "busy": s.busy,
        "done": [rep.done_seq, rep.done_result],
        "objects": _markers(s.objects), "boxes": _markers(s.boxes),
    }
    assert got == expect["value"]
    key = vector["key"] and vector["key"].encode()
    assert encode(rep, key).decode() == vector["datagram"]


@pytest.mark.parametrize("vector", _layer("auto-server"))
def test_server_vectors(vector):
    core = ServerCore(key=vector["key"] and vector["key"].encode())
    decision = core.receive(vector["datagram"].encode("ascii"), 0.0, RobotState())
    expect = vector["expect"]
    kinds = {"execute": Execute, "send": Send, "drop": Drop}
    assert isinstance(decision, kinds[expect["decision"]]), decision
    if expect["reason"] is not None:
        assert decision.reason == expect["reason"]
    if isinstance(decision, Execute):
        assert isinstance(decision.command, (AutoGrasp, AutoPlace))
    if isinstance(decision, Send):
        rep = parse_reply(split_mac(check_text(decision.data).encode())[0].decode())
        assert rep.result == expect["reason"]


def test_protocol_md_lists_the_extension_and_its_vectors():
    text = (ROOT / "protocol" / "PROTOCOL.md").read_text()
    for heading in ("### 2.1 Autonomous-mode extension", "### 4.1 Markers"):
        assert heading in text
    for code in ("UNSUPPORTED", "NO_OBJECT", "NO_BOX", "NOT_HOLDING", "PLAN_FAILED"):
        assert f"| `{code}` |" in text, code
    missing = [v["name"] for v in VECTORS if v["layer"].startswith("auto-")
               and json.dumps(v["datagram"])[1:-1][:200] not in text]
    assert not missing, f"PROTOCOL.md lacks {missing}; run python -m telegrasp.protocol.vectors"


# -- round trips -------------------------------------------------------------------------------

def _unique_ids(max_id: int) -> st.SearchStrategy:
    # five objects and five boxes: the ten markers PROTOCOL.md §4.1 says always fit
    return st.lists(st.integers(1, max_id), unique=True, max_size=5)


def _marker_lists(max_id: int) -> st.SearchStrategy:
    return _unique_ids(max_id).flatmap(lambda ids: st.tuples(*[
        st.builds(Marker, st.just(i), st.integers(0, 639), st.integers(0, 479),
                  st.integers(-999, 999), st.integers(-999, 999)) for i in ids]))


states = st.builds(
    RobotState,
    x_mm=st.floats(-300, 300).map(lambda v: round(v, 1)),
    y_mm=st.floats(-300, 300).map(lambda v: round(v, 1)),
    z_mm=st.floats(0, 400).map(lambda v: round(v, 1)),
    posture=st.sampled_from(Posture),
    grip=st.integers(0, 3),
    holding=st.booleans(),
    crushed=st.booleans(),
    busy=st.booleans(),
    objects=st.none() | _marker_lists(MAX_OBJECT_ID),
    boxes=st.none() | _marker_lists(MAX_BOX_ID),
)
fast = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@fast
@given(st.integers(1, MAX_OBJECT_ID), st.integers(1, MAX_BOX_ID))
def test_autonomous_bodies_round_trip(obj, box):
    for cmd in (AutoGrasp(obj), AutoPlace(box)):
        assert parse_body(str(cmd)) == cmd


@fast
@given(st.integers(-999_999, 999_999))
def test_out_of_range_ids_are_refused_both_ways(n):
    for cls, hi in ((AutoGrasp, MAX_OBJECT_ID), (AutoPlace, MAX_BOX_ID)):
        letter = "G" if cls is AutoGrasp else "P"
        if 1 <= n <= hi:
            assert parse_body(f"[A,{letter},{n}]") == cls(n)
            continue
        with pytest.raises(BodyError) as err:
            cls(n)
        assert err.value.code == "OUT_OF_RANGE"
        with pytest.raises(BodyError) as err:
            parse_body(f"[A,{letter},{n}]")
        assert err.value.code == "OUT_OF_RANGE"


@fast
@given(states, st.sampled_from(list(Kind)[2:]), st.integers(1, 10**6), st.booleans())
def test_replies_with_markers_round_trip(state, kind, seq, signed):
    result = {Kind.NAK: "NO_OBJECT", Kind.DONE: "PLAN_FAILED"}.get(kind)
    rep = Reply(kind, SID, seq, "3fa9c01d", state, result, seq, "ok")
    key = KEY if signed else None
    data = encode(rep, key)
    assert len(data) <= MAX_DATAGRAM
    text = check_text(data)
    if signed:
        head = verify(data, KEY)
        assert head is not None
        text = head.decode()
    back = parse_reply(text)
    assert back == rep
    assert back.state.objects == state.objects and back.state.boxes == state.boxes


@fast
@given(st.text(alphabet="0123456789:,-", min_size=1, max_size=30))
def test_any_marker_text_is_parsed_canonically_or_refused(tail):
    """Whatever follows ``obj=``: either it parses and formats back to the same bytes,
    or it is a WireError (never another exception)."""
    base = (f"TG1 HBA sid={SID} seq=1 ep=3fa9c01d pos=0.0,0.0,200.0 post=g grip=0 hold=0 "
            f"crush=0 busy=0 done=0:-")
    text = f"{base} obj={tail}"
    try:
        rep = parse_reply(text)
    except WireError as err:
        assert err.code == "MALFORMED"
        return
    assert str(rep) == text


@pytest.mark.parametrize("tail", [
    "obj=1:2:3:4:5,1:2:3:4:5",  # an id twice
    "box=3:1:1:1:1,3:2:2:2:2",
    "obj=1:2:3:4",  # four fields
    "obj=1:2:3:4:5:6",  # six
    "obj=a:2:3:4:5",
    "obj=1:2:3:4:5 obj=2:2:3:4:5",  # the token twice
    "obj=1:2:3:4:5 box=",  # an empty box list
    "obj=-,-",
    "obj=1::3:4:5",
    "obj=1:2:3:4:5\t",
])
def test_malformed_marker_tokens_are_refused(tail):
    base = (f"TG1 HBA sid={SID} seq=1 ep=3fa9c01d pos=0.0,0.0,200.0 post=g grip=0 hold=0 "
            f"crush=0 busy=0 done=0:-")
    with pytest.raises(WireError) as err:
        parse_reply(f"{base} {tail}")
    assert err.value.code == "MALFORMED"


def test_a_malformed_marker_reply_is_dropped_by_the_client():
    """The commander's client counts such a reply as malformed; it never reaches the FSM."""
    from telegrasp.protocol.client_core import ClientCore

    core = ClientCore(0.0, sid=SID)
    bad = (f"TG1 HBA sid={SID} seq=1 ep=3fa9c01d pos=0.0,0.0,200.0 post=g grip=0 hold=0 "
           f"crush=0 busy=0 done=0:- obj=1:2:3:4:5,1:2:3:4:5")
    assert core.receive(bad.encode(), 0.1) == []
    assert core.counters["dropped_malformed"] == 1 and core.state is None


# -- size -------------------------------------------------------------------------------------

def _widest_reply(n_obj: int, n_box: int, typical: bool) -> Reply:
    """A DONE with ``n_obj`` + ``n_box`` markers at their widest inside a 640x480 frame
    and +-999 mm; every other field at its widest (``typical``: 6-digit sequence
    numbers, ``PLAN_FAILED``, positions inside the workspace)."""
    def m(i: int) -> Marker:
        return Marker(i, 639, 479, -999, -999)
    objects = tuple(m(99 - i) for i in range(n_obj))
    boxes = tuple(m(1 + i) for i in range(n_box))
    pos = (-250.0, -250.0, 400.0) if typical else (-9999.9, -9999.9, -9999.9)
    state = RobotState(*pos, Posture.ENVELOPE, 3, True, True, True, objects, boxes)
    if typical:
        return Reply(Kind.DONE, SID, 999_999, "ffffffff", state, "PLAN_FAILED", 999_999,
                     "PLAN_FAILED")
    return Reply(Kind.DONE, SID, 10**18 - 1, "ffffffff", state, "A" * 24, 10**18 - 1, "B" * 24)


def _longest(total: int, typical: bool) -> int:
    return max(len(str(_widest_reply(k, total - k, typical))) + len(" mac=") + 64
               for k in range(total + 1))


@pytest.mark.parametrize("typical, fits", [(False, 10), (True, 13)])
def test_the_documented_number_of_markers_fits_in_a_datagram(typical, fits):
    """PROTOCOL.md §4.1: 10 markers always fit, 13 in a typical reply; one more may not."""
    assert _longest(fits, typical) <= MAX_DATAGRAM
    assert _longest(fits + 1, typical) > MAX_DATAGRAM
    worst = max((_widest_reply(k, fits - k, typical) for k in range(fits + 1)),
                key=lambda r: len(str(r)))
    assert parse_reply(verify(encode(worst, KEY), KEY).decode()) == worst


def test_a_reply_with_too_many_markers_never_leaves_as_more_than_512_bytes():
    """The grammar's 16 + 16 widest markers do not fit; whatever the sender does with
    them, no datagram over 512 bytes goes out, and what goes out is valid: the
    markers that are kept are the first of each list (nearest first, §4.1)."""
    rep = _widest_reply(16, 16, typical=False)
    try:
        data = encode(rep, KEY)
    except AssertionError:
        return  # refused loudly: nothing sent
    assert len(data) <= MAX_DATAGRAM
    back = parse_reply(verify(data, KEY).decode()).state
    assert back.objects == rep.state.objects[:len(back.objects or ())]
    assert back.boxes == rep.state.boxes[:len(back.boxes or ())]


@pytest.mark.parametrize("bad", [
    Marker(1, -5, 100, 0, 0),  # left of the frame (a camera that sees a box off-screen)
    Marker(1, 100, 100, 10000, 0),  # beyond the mm field
    Marker(100, 100, 100, 0, 0),  # an id [A,G,n] cannot name
])
def test_markers_outside_the_grammar_are_left_out_not_sent(bad):
    good = Marker(2, 320, 240, 100, 0)
    rep = Reply(Kind.HBA, SID, None, "3fa9c01d", RobotState(objects=(bad, good), boxes=(bad,)))
    back = parse_reply(check_text(encode(rep)))  # the commander can still read the reply
    assert back.state.objects == (good,) and back.state.boxes == ()


def test_more_markers_than_the_grammar_allows_are_capped():
    many = tuple(Marker(i, 10, 10, 0, 0) for i in range(1, 21))
    rep = Reply(Kind.HBA, SID, None, "3fa9c01d", RobotState(boxes=many))
    back = parse_reply(check_text(encode(rep)))
    assert back.state.boxes == many[:16]
