"""The golden vectors of protocol/vectors.json: the wire form, pinned.

The same file is rendered into PROTOCOL.md, so the spec and the tests cannot
drift apart (test_protocol_md_lists_every_vector).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from telegrasp.protocol.commands import BodyError, Grasp, Release, Stop, Translate, parse_body
from telegrasp.protocol.envelope import (
    WireError,
    check_text,
    encode,
    parse_reply,
    parse_request,
    split_mac,
    verify,
)
from telegrasp.protocol.server_core import Drop, Execute, Send, ServerCore
from telegrasp.protocol.state import RobotState

ROOT = Path(__file__).resolve().parents[1]
DOC = json.loads((ROOT / "protocol" / "vectors.json").read_text())
KEY = DOC["key"].encode()
VECTORS = DOC["vectors"]


def _by_layer(layer: str) -> list[dict]:
    return [pytest.param(v, id=v["name"]) for v in VECTORS if v["layer"] == layer]


def _body_value(cmd) -> dict:
    if isinstance(cmd, Translate):
        return {"op": "translate", "axis": cmd.axis.value, "mm": cmd.mm}
    if isinstance(cmd, Grasp):
        return {"op": "grasp", "posture": cmd.posture.value, "level": cmd.level}
    if isinstance(cmd, Release):
        return {"op": "release", "posture": cmd.posture.value}
    assert isinstance(cmd, Stop)
    return {"op": "stop"}


def _signed_part(vector: dict) -> str:
    data = vector["datagram"].encode("ascii")
    if vector["key"] is None:
        return vector["datagram"]
    head = verify(data, vector["key"].encode())
    assert head is not None, "golden tag does not verify"
    return head.decode()


@pytest.mark.parametrize("vector", _by_layer("body"))
def test_body_vectors(vector):
    expect = vector["expect"]
    if expect["ok"]:
        cmd = parse_body(vector["datagram"])
        assert _body_value(cmd) == expect["value"]
        assert str(cmd) == vector["datagram"]
    else:
        with pytest.raises(BodyError) as err:
            parse_body(vector["datagram"])
        assert err.value.code == expect["reason"]


@pytest.mark.parametrize("vector", _by_layer("request"))
def test_request_vectors(vector):
    expect = vector["expect"]
    if expect["ok"]:
        req = parse_request(_signed_part(vector))
        got = {
            "kind": req.kind.value,
            "sid": req.sid,
            "seq": req.seq,
            "epoch": req.epoch,
            "body": req.body,
        }
        assert got == expect["value"]
        assert encode(req, vector["key"] and vector["key"].encode()).decode() == vector["datagram"]
    else:
        with pytest.raises(WireError) as err:
            parse_request(_signed_part(vector))
        assert err.value.code == expect["reason"]


@pytest.mark.parametrize("vector", _by_layer("reply"))
def test_reply_vectors(vector):
    expect = vector["expect"]
    if expect["ok"]:
        rep = parse_reply(_signed_part(vector))
        s = rep.state
        got = {
            "kind": rep.kind.value,
            "sid": rep.sid,
            "seq": rep.seq,
            "epoch": rep.epoch,
            "result": rep.result,
            "pos": [s.x_mm, s.y_mm, s.z_mm],
            "post": s.posture.value,
            "grip": s.grip,
            "hold": s.holding,
            "crush": s.crushed,
            "busy": s.busy,
            "done": [rep.done_seq, rep.done_result],
        }
        assert got == expect["value"]
        assert encode(rep, vector["key"] and vector["key"].encode()).decode() == vector["datagram"]
    else:
        with pytest.raises(WireError) as err:
            parse_reply(_signed_part(vector))
        assert err.value.code == expect["reason"]


@pytest.mark.parametrize("vector", _by_layer("server"))
def test_server_vectors(vector):
    core = ServerCore(key=vector["key"] and vector["key"].encode())
    decision = core.receive(vector["datagram"].encode("utf-8"), 0.0, RobotState())
    expect = vector["expect"]
    kinds = {"execute": Execute, "send": Send, "drop": Drop}
    assert isinstance(decision, kinds[expect["decision"]]), decision
    if expect["reason"] is not None:
        assert decision.reason == expect["reason"]
    if isinstance(decision, Send):
        # every refusal is itself a well-formed reply naming the reason
        rep = parse_reply(split_mac(check_text(decision.data).encode())[0].decode())
        assert rep.result == expect["reason"]


def test_protocol_md_lists_every_vector():
    text = (ROOT / "protocol" / "PROTOCOL.md").read_text()
    missing = [v["name"] for v in VECTORS if json.dumps(v["datagram"])[1:-1][:200] not in text]
    assert not missing, (
        f"PROTOCOL.md lacks vectors: {missing}; run python -m telegrasp.protocol.vectors"
    )
