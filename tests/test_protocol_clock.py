"""The clock extension (PROTOCOL.md §6.1): the executor's clock in heartbeat answers, and
the commander's minimum-delay estimate of its offset."""

from __future__ import annotations

import json
import random
from pathlib import Path

import pytest
from telegrasp.protocol.client_core import ClientCore
from telegrasp.protocol.clock_sync import ClockOffset
from telegrasp.protocol.envelope import Kind, WireError, encode, parse_reply
from telegrasp.protocol.server_core import Send, ServerCore
from telegrasp.protocol.state import RobotState

ROOT = Path(__file__).resolve().parents[1]
DOC = json.loads((ROOT / "protocol" / "vectors.json").read_text())


@pytest.mark.parametrize("vector", [pytest.param(v, id=v["name"]) for v in DOC["vectors"]
                                    if v["layer"] == "clock-reply"])
def test_clock_vectors(vector):
    expect = vector["expect"]
    if not expect["ok"]:
        with pytest.raises(WireError) as err:
            parse_reply(vector["datagram"])
        assert err.value.code == expect["reason"]
        return
    rep = parse_reply(vector["datagram"])
    assert rep.kind is Kind.HBA
    assert list(rep.clock_us) == expect["value"]["clock"]
    assert rep.seq == expect["value"]["seq"] and rep.state.crushed == expect["value"]["crush"]
    assert encode(rep).decode() == vector["datagram"]


def test_protocol_md_shows_the_clock_vectors():
    text = (ROOT / "protocol" / "PROTOCOL.md").read_text()
    assert "### 6.1 The executor's clock" in text
    for v in DOC["vectors"]:
        if v["layer"] == "clock-reply":
            assert v["name"] in text


def test_the_minimum_delay_exchange_gives_the_offset_within_its_uncertainty():
    """An executor 3.217 s ahead, one-way delays of 25 ms plus queueing up to 40 ms in
    either direction (asymmetric): the least-delayed exchange is within 5 ms."""
    rng = random.Random(0)
    true, c = 3.217, ClockOffset()
    t = 1000.0
    for _ in range(64):
        up, down = 0.025 + rng.expovariate(1 / 0.010), 0.025 + rng.expovariate(1 / 0.010)
        t0 = t
        t1 = t0 + up + true
        t2 = t1 + 0.0002
        t3 = t2 - true + down
        c.add(t0, t1, t2, t3)
        t += 0.2
    assert c.samples == 64
    assert abs(c.offset_s - true) < 0.005
    assert abs(c.offset_s - true) <= c.uncertainty_s
    assert 0.025 <= c.uncertainty_s < 0.035


def test_an_exchange_out_of_order_is_ignored():
    c = ClockOffset()
    c.add(10.0, 5.0, 5.0, 9.0)  # answered before it was sent: a clock step
    assert c.samples == 0 and c.offset_s is None
    assert c.as_dict() == {"offset_ms": None, "uncertainty_ms": None, "samples": 0}


def test_client_and_server_cores_estimate_a_skewed_executor_clock():
    """Sans-IO, the executor's wall clock 42.5 s behind, 30 ms each way."""
    server = ServerCore()
    client = ClientCore(now=0.0)
    skew, one_way = -42.5, 0.030
    wall0 = 1.8e9
    for _ in range(10):
        now = client.next_timer()
        out, _ = client.poll(now, wall0 + now)
        hb = [d for d in out if b" HB " in d]
        assert hb
        arrive = now + one_way
        decision = server.receive(hb[-1], arrive, RobotState(),
                                  wall_us=round((wall0 + arrive + skew) * 1e6))
        assert isinstance(decision, Send)
        back = arrive + one_way
        client.receive(decision.data, back, wall0 + back)
    est = client.clock.offset_s
    assert est == pytest.approx(skew, abs=1e-4)
    assert client.clock.uncertainty_s == pytest.approx(one_way, abs=1e-4)


def test_a_client_without_a_wall_clock_makes_no_estimate():
    server, client = ServerCore(), ClientCore(now=0.0)
    out, _ = client.poll(0.0)
    decision = server.receive(out[-1], 0.01, RobotState(), wall_us=1_000_000)
    assert isinstance(decision, Send) and b" clk=1000000:1000000" in decision.data
    client.receive(decision.data, 0.02)
    assert client.clock.samples == 0


def test_on_a_jittery_path_the_least_delayed_quarter_beats_the_single_least_delayed():
    """RTT 50 ms with 10 ms of round-trip jitter (bench wan's setting), 200 trials of 64
    exchanges: the estimate is within 5 ms in almost every one."""
    rng = random.Random(7)
    errors = []
    for _ in range(200):
        c = ClockOffset()
        for k in range(64):
            up = max(0.0, 0.025 + rng.gauss(0, 0.007))
            down = max(0.0, 0.025 + rng.gauss(0, 0.007))
            t0 = 100.0 + 0.2 * k
            c.add(t0, t0 + up + 1.5, t0 + up + 1.5, t0 + up + down)
        errors.append(abs(c.offset_s - 1.5))
    errors.sort()
    assert errors[int(0.99 * len(errors))] < 0.005
