"""``telegrasp bench protocol``: round-trip and parse-rate figures over loopback UDP.

The executor side runs in its own process (as on a second host) with
:class:`InstantRobot`, which accepts every command and completes it at once,
so that the figures are the network's and the protocol's alone; the robot's
own motion time is measured by ``telegrasp bench robot``.  With
``--executor HOST:PORT`` the round trips are measured against a live executor
instead, with ``[S]`` (which never moves the robot).
"""

from __future__ import annotations

import asyncio
import multiprocessing as mp
import platform
import time
from typing import Any, Callable

from telegrasp.protocol.aio import CommandClient, start_server
from telegrasp.protocol.client_core import Acked
from telegrasp.protocol.commands import Axis, Command, Stop, Translate
from telegrasp.protocol.config import NetworkConfig
from telegrasp.protocol.envelope import Kind, Request, encode
from telegrasp.protocol.robot_port import DoneCallback, ImmediateRobot, Outcome, RobotState
from telegrasp.protocol.server_core import ServerCore
from telegrasp.shared.stats import percentiles

BENCH_KEY = b"telegrasp-bench-key-not-secret!!"


class InstantRobot(ImmediateRobot):
    """Accepts every command and reports it done at once (the benchmark's robot)."""

    def __init__(self) -> None:
        self._state = RobotState()
        self._closed = False

    def state(self) -> RobotState:
        return self._state

    def start(self, command: Command, on_done: DoneCallback) -> str | None:
        if self._closed:
            return "CLOSED"
        on_done(Outcome(True))
        return None

    def close(self) -> None:
        self._closed = True

    def hold(self) -> None:
        pass


def _serve(key: bytes | None, port_out: Any, stop: Any) -> None:
    async def main() -> None:
        server = await start_server(InstantRobot(), "127.0.0.1", 0, NetworkConfig(), key)
        port_out.send(server.address[1])
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, stop.wait)
        server.close()

    asyncio.run(main())


def _percentiles(values: list[float]) -> dict[str, float]:
    return {**percentiles(values, (50, 99), digits=4), "max": round(max(values), 4)}


class NoExecutor(RuntimeError):
    """The executor to measure did not acknowledge the first command."""


async def _round_trips(
    host: str,
    port: int,
    key: bytes | None,
    n: int,
    stop_only: bool,
    progress: Callable[[int], None],
) -> tuple[list[float], int]:
    client = await CommandClient.connect(host, port, NetworkConfig(), key)
    try:
        first = await client.request(Stop())  # learn the epoch, warm up
        if not isinstance(first, Acked):
            reason = getattr(first, "reason", type(first).__name__)
            raise NoExecutor(f"no executor answers at {host}:{port} ({reason}): is it running, "
                             "is the address right, and is the key the same on both sides?")
        rtts: list[float] = []
        failures = 0
        for i in range(n):
            cmd: Command = Stop() if stop_only else Translate(Axis.X, 10 if i % 2 else -10)
            t0 = time.perf_counter()
            ev = await client.request(cmd)
            dt = (time.perf_counter() - t0) * 1000
            if isinstance(ev, Acked):
                rtts.append(dt)
            else:
                failures += 1
            progress(1)
        return rtts, failures
    finally:
        await client.close()


def machine() -> str:
    """CPU model and core count, for the figures' provenance."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            model = next(
                line.split(":", 1)[1].strip() for line in fh if line.startswith("model name")
            )
    except (OSError, StopIteration):
        pass
    return f"{model}, {mp.cpu_count()} cores"


def parse_rate(n: int = 20000, key: bytes | None = None) -> float:
    """Datagrams per second through :meth:`ServerCore.receive` (decode, verify, parse, sequence)."""
    sid = "0123456789abcdef"
    core = ServerCore(key=key, epoch="3fa9c01d")
    data = [encode(Request(Kind.CMD, sid, i + 1, "3fa9c01d", "[O,T,x,50]"), key) for i in range(n)]
    state = RobotState()
    t0 = time.perf_counter()
    for d in data:
        core.receive(d, 0.0, state)
    return n / (time.perf_counter() - t0)


def run(
    commands: int,
    executor: tuple[str, int] | None = None,
    key: bytes | None = None,
    progress: Callable[[int], None] = lambda n: None,
) -> dict[str, Any]:
    """Measure and return the benchmark's JSON object."""
    result: dict[str, Any] = {
        "commands": commands,
        "machine": machine(),
        "python": platform.python_version(),
    }
    if executor is not None:
        rtts, fails = asyncio.run(_round_trips(*executor, key, commands, True, progress))
        result.update(
            target=f"live executor {executor[0]}:{executor[1]} ([S] only)",
            rtt_ms=_percentiles(rtts),
            failures=fails,
        )
        if key is not None:
            result["rtt_auth_ms"] = result["rtt_ms"]
    else:
        ctx = mp.get_context("spawn")
        for label, k in (("rtt_ms", None), ("rtt_auth_ms", BENCH_KEY)):
            parent, child = ctx.Pipe()
            stop = ctx.Event()
            proc = ctx.Process(target=_serve, args=(k, child, stop), daemon=True)
            proc.start()
            try:
                if not parent.poll(30):
                    raise RuntimeError("benchmark executor process did not start")
                port = parent.recv()
                rtts, fails = asyncio.run(
                    _round_trips("127.0.0.1", port, k, commands, False, progress)
                )
            finally:
                stop.set()
                proc.join(5)
                if proc.is_alive():
                    proc.kill()
            result[label] = _percentiles(rtts)
            result["failures" if k is None else "failures_auth"] = fails
        result["target"] = "executor process on loopback with an instant robot"
    result["parse_per_s"] = round(parse_rate())
    result["parse_auth_per_s"] = round(parse_rate(key=BENCH_KEY))
    return result
