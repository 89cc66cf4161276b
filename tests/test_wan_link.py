"""The impaired link: its model, its relay on loopback, and the namespaces it joins."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from telegrasp.lab.wan.impair import MIN_RTO_S, Direction, Impairment, StreamDirection
from telegrasp.lab.wan.netns import available, two_hosts
from telegrasp.lab.wan.relay import TcpRelay, UdpRelay


def _send_many(d: Direction, n: int, gap_s: float = 0.001, size: int = 200) -> list[list[float]]:
    return [d.send(i * gap_s, size) for i in range(n)]


def test_delay_jitter_and_independent_loss_have_their_rates():
    imp = Impairment(delay_ms=25, jitter_ms=5, loss=0.02)
    got = _send_many(Direction(imp, seed=1), 20000)
    lost = sum(1 for g in got if not g)
    assert 0.015 < lost / 20000 < 0.025
    lat = np.array([g[0] - i * 0.001 for i, g in enumerate(got) if g]) * 1e3
    assert lat.mean() == pytest.approx(25, abs=0.3) and lat.std() == pytest.approx(5, abs=0.3)
    assert lat.min() >= 0


def test_bursty_loss_keeps_the_rate_and_comes_in_runs():
    got = _send_many(Direction(Impairment(loss=0.02, burst=True, burst_len=4), seed=2), 50000)
    lost = np.array([not g for g in got])
    assert 0.014 < lost.mean() < 0.026
    runs, n = [], 0
    for x in lost:
        if x:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    assert 3.0 < np.mean(runs) < 5.0  # independent losses at 2 % would average 1.02


def test_duplicates_reordering_and_the_same_seed_the_same_link():
    imp = Impairment(delay_ms=10, duplicate=0.05, reorder=0.1, reorder_ms=20)
    a = _send_many(Direction(imp, seed=3), 5000)
    assert 0.04 < sum(len(g) == 2 for g in a) / 5000 < 0.06
    firsts = [g[0] for g in a]
    overtaken = sum(1 for i in range(1, len(firsts)) if firsts[i] < firsts[i - 1])
    assert overtaken > 100  # a held-back packet is overtaken by the next ones
    assert _send_many(Direction(imp, seed=3), 5000) == a


def test_a_bandwidth_cap_spaces_packets_and_a_full_queue_drops():
    d = Direction(Impairment(rate_mbit=10, queue_ms=50), seed=0)
    got = [d.send(0.0, 1250) for _ in range(100)]  # 1 ms of wire each, all at once
    arrived = [g[0] for g in got if g]
    assert np.diff(arrived) == pytest.approx(0.001)
    assert 50 <= len(arrived) <= 52  # 50 ms of queue


def test_the_stream_view_delivers_in_order_and_a_loss_holds_what_follows():
    s = StreamDirection(Impairment(delay_ms=25, jitter_ms=3, loss=0.01), seed=4)
    times = [s.send(i * 0.001, 1448) for i in range(20000)]
    assert all(b >= a for a, b in zip(times, times[1:], strict=False))
    lat = np.array(times) - np.arange(20000) * 0.001
    assert lat.min() >= 0.0
    assert s.fast_s == pytest.approx(0.075)
    assert lat.max() >= 0.025 + s.fast_s - 0.01  # head-of-line blocking behind a loss
    assert np.median(lat) < 0.060
    # a retransmission lost too waits for the timeout
    worst = StreamDirection(Impairment(delay_ms=5, loss=0.5), seed=1)
    lat2 = np.array([worst.send(i * 0.01, 100) - i * 0.01 for i in range(300)])
    assert lat2.max() >= 0.005 + worst.fast_s + MIN_RTO_S - 0.001


async def _udp_echo() -> tuple[asyncio.DatagramTransport, int]:
    class Echo(asyncio.DatagramProtocol):
        def connection_made(self, t):  # type: ignore[no-untyped-def]
            self.t = t

        def datagram_received(self, data, addr):  # type: ignore[no-untyped-def]
            self.t.sendto(data, addr)

    t, _ = await asyncio.get_running_loop().create_datagram_endpoint(
        Echo, local_addr=("127.0.0.1", 0))
    return t, t.get_extra_info("sockname")[1]


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def test_the_udp_relay_delays_both_ways_and_loses():
    echo, port = await _udp_echo()
    front = _free_port(socket.SOCK_DGRAM)
    relay = UdpRelay(("127.0.0.1", front), ("127.0.0.1", port),
                     Impairment(delay_ms=20), Impairment(delay_ms=20, loss=0.3), seed=5)
    await relay.start()
    loop = asyncio.get_running_loop()
    got: asyncio.Queue[bytes] = asyncio.Queue()

    class Client(asyncio.DatagramProtocol):
        def datagram_received(self, data, addr):  # type: ignore[no-untyped-def]
            got.put_nowait(data)

    t, _ = await loop.create_datagram_endpoint(Client, remote_addr=("127.0.0.1", front))
    rtts, answered = [], 0
    try:
        for i in range(40):
            t0 = time.perf_counter()
            t.sendto(f"{i}".encode())
            try:
                await asyncio.wait_for(got.get(), 0.5)
                rtts.append(time.perf_counter() - t0)
                answered += 1
            except TimeoutError:
                pass
    finally:
        t.close()
        relay.close()
        echo.close()
    assert min(rtts) >= 0.040 - 0.002  # 20 ms each way, never early
    assert np.median(rtts) < 0.040 + 0.100
    assert 15 <= answered <= 37  # about 30 % of the answers lost
    assert relay.stats["down"].lost == 40 - answered


async def test_the_tcp_relay_carries_every_byte_in_order_through_loss():
    data = np.random.default_rng(0).bytes(400_000)
    received = bytearray()
    done = asyncio.Event()

    async def sink(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        while chunk := await r.read(65536):
            received.extend(chunk)
        done.set()
        w.close()

    server = await asyncio.start_server(sink, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    front = _free_port(socket.SOCK_STREAM)
    imp = Impairment(delay_ms=10, jitter_ms=2, loss=0.02, rate_mbit=50)
    relay = TcpRelay(("127.0.0.1", front), ("127.0.0.1", port), imp, imp, seed=6)
    await relay.start()
    try:
        _, w = await asyncio.open_connection("127.0.0.1", front)
        t0 = time.perf_counter()
        w.write(data)
        await w.drain()
        w.close()
        await asyncio.wait_for(done.wait(), 30)
        took = time.perf_counter() - t0
    finally:
        relay.close()
        server.close()
    assert bytes(received) == data
    assert took >= 400_000 * 8 / 50e6  # the cap: 64 ms at least
    assert relay.stats["up"].packets >= -(-400_000 // 1448)  # in segments of at most 1448


pytestmark_ns = pytest.mark.skipif(available() is not None,
                                   reason=f"no network namespaces here: {available()}")


@pytestmark_ns
def test_two_hosts_reach_each_other_only_through_the_relay_and_vanish_after():
    with two_hosts() as h:
        echo = subprocess.Popen(h.run_in(h.executor_ns, [
            sys.executable, "-c",
            "import socket; s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); "
            f"s.bind(('{h.executor_ip}', 47900)); print('up', flush=True)\n"
            "while True:\n d, a = s.recvfrom(2048); s.sendto(d, a)"]),
            stdout=subprocess.PIPE, text=True)
        relay = subprocess.Popen(h.run_in(h.relay_ns, [
            sys.executable, "-m", "telegrasp.lab.wan.relay", "--listen",
            h.relay_commander_side_ip, "--upstream", h.executor_ip, "--udp", "47900",
            "--rtt-ms", "30"]), stdout=subprocess.PIPE, text=True)
        try:
            assert echo.stdout is not None and echo.stdout.readline().strip() == "up"
            assert relay.stdout is not None and "relay ready" in relay.stdout.readline()
            probe = ("import socket, time; s = socket.socket(socket.AF_INET, "
                     "socket.SOCK_DGRAM); s.settimeout(1.0); t = time.perf_counter(); "
                     "s.sendto(b'x', ('{ip}', 47900)); s.recvfrom(10); "
                     "print(round((time.perf_counter() - t) * 1000, 1))")
            via = subprocess.run(h.run_in(h.commander_ns, [
                sys.executable, "-c", probe.format(ip=h.relay_commander_side_ip)]),
                capture_output=True, text=True, timeout=20)
            assert via.returncode == 0, via.stderr
            assert float(via.stdout) >= 29.0  # the relay's 30 ms round trip
            direct = subprocess.run(h.run_in(h.commander_ns, [
                sys.executable, "-c", probe.format(ip=h.executor_ip)]),
                capture_output=True, text=True, timeout=20)
            assert direct.returncode != 0  # no route to the executor but the relay
        finally:
            for p in (echo, relay):
                p.terminate()
                p.wait(timeout=10)
        names = (h.commander_ns, h.relay_ns, h.executor_ns)
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not any(n in listed for n in names)


@pytestmark_ns
@pytest.mark.slow
@pytest.mark.realtime
def test_bench_wan_carries_commands_once_in_order_and_the_video_across_the_link(tmp_path):
    from telegrasp.lab.wan.bench import run_wan

    r = run_wan(rtt_ms=40, jitter_ms=4, loss=0.02, rate_mbit=10, seconds=12, seed=3,
                command_every_s=1.0, cut_after_s=8.0, work=tmp_path)
    assert r["topology"].startswith("two network namespaces")
    c = r["commands"]
    assert c["sent"] >= 6 and c["acked"] == c["sent"]
    assert c["executed_once"] and c["in_order"]
    assert c["ack_ms"]["p50"] >= 40 - 1  # the relay's round trip, never less
    v = r["video_latency_ms"]
    assert r["video"]["frames"] > 60 and v["p50"] >= 20 - 1  # one way: half the RTT
    cut = c["link_cut"]
    assert cut["watchdog_held"]  # the executor held the robot when the link died
    assert cut["executor_lost_after_cut_s"] is not None
    assert cut["executor_lost_after_cut_s"] < 2.0  # lost_after_s is 1 s
    up = r["relay"]["udp:47800"]["up"]  # everything went through the relay, delayed
    # heartbeats (5 a second) and the commands until the cut, about 9 s after the probe
    # started, less its start-up (a few seconds on a loaded machine): 50 were seen in CI
    assert up["packets"] >= 25 + c["sent"] and up["delay_ms"]["p50"] >= 20 - 1
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert "tgc-" not in listed and "tge-" not in listed


@pytest.mark.slow
@pytest.mark.realtime
def test_bench_wan_falls_back_to_loopback_and_says_so(tmp_path, monkeypatch):
    from telegrasp.lab.wan import bench

    monkeypatch.setattr(bench, "available", lambda: "pretend: not root")
    r = bench.run_wan(rtt_ms=20, jitter_ms=0, loss=0.0, rate_mbit=None, seconds=8, seed=1,
                      command_every_s=1.0, work=tmp_path)
    assert r["topology"] == "loopback (no network namespaces: pretend: not root)"
    c = r["commands"]
    assert c["acked"] == c["sent"] >= 4 and c["executed_once"] and c["in_order"]
    assert c["ack_ms"]["p50"] >= 20 - 1
    assert r["clock_offset_error_ms"] is not None and r["clock_offset_error_ms"] < 5


@pytestmark_ns
@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.timeout(600)
def test_the_demo_finishes_the_task_across_50_ms_and_2_percent_loss(tmp_path):
    import json as _json

    from telegrasp.lab.cli import app
    from typer.testing import CliRunner

    # The whole task is stochastic (a wrong "release" drops the object outside its box;
    # bench task's best setting succeeds in 90 % of runs): as in test_demo.py, one retry
    # keeps the test about the link carrying the task, and both runs are shown; two runs
    # of at most 200 s (about 50 s when it works) fit the 600 s timeout.
    failed = []
    for attempt in range(2):
        out = tmp_path / f"run{attempt}"
        res = CliRunner().invoke(app, ["demo", "--wan", "50,0.02", "--out", str(out),
                                       "--max-s", "200", "--json", str(out / "s.json")])
        summary = _json.loads((out / "s.json").read_text()) if (out / "s.json").exists() \
            else None
        assert summary is not None, res.output
        assert summary["wan"]["topology"].startswith("two network namespaces")
        if summary["success"]:
            break
        failed.append({k: summary.get(k) for k in ("outcome", "trials", "wrong_decisions",
                                                   "command_list")})
    assert summary["success"], failed
    assert res.exit_code == 0
    assert summary["executor_clock"]["samples"] > 10
