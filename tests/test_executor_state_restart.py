"""``telegrasp executor --state PATH`` killed with SIGKILL mid-carry and started again.

A real executor process (PyBullet, no video, a key) grasps the standing
cylinder for a client that stays connected throughout, as a commander does;
the executor is killed with SIGKILL while it carries the cylinder sideways,
and started again with the same state file.  The client sees the executor
lost, then back with a new epoch; the first reply after that says the hand
holds the cylinder (``hold=1``) at the same grip, with the arm part-way along
the carry, where it was; the carry that was running is reported
``EXECUTOR_RESTARTED`` and is not resumed; the next move carries the
cylinder with the hand; and neither a datagram recorded before the kill nor
the carry sent again with the new epoch runs.

Real time throughout (the physics is paced by the wall clock); about 15 s.
"""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from telegrasp.commander.operator import task_from_scenario
from telegrasp.executor.checkpoint import MadeFor, StateDoc, StateStore
from telegrasp.executor.config import ExecutorConfig
from telegrasp.lab.demo import free_port_pair
from telegrasp.protocol.aio import CommandClient
from telegrasp.protocol.client_core import Acked, Completed, ExecutorBack, ExecutorLost
from telegrasp.protocol.commands import Axis, Grasp, Translate
from telegrasp.protocol.config import NetworkConfig
from telegrasp.protocol.envelope import Kind, Request, encode, parse_reply, split_mac
from telegrasp.protocol.state import RobotState
from telegrasp.shared.scenario import SCENARIO_DIR, load_scenario

KEY = b"0123456789abcdef0123"
NET = NetworkConfig(lost_after_s=0.6, command_deadline_s=0.6)
CYLINDER = "standing_cylinder"
# wall-clock-paced physics and short link timeouts: alone on the CPU
pytestmark = pytest.mark.realtime


class _Executor:
    """``telegrasp executor --state PATH`` in a child process, its output in a log file."""

    def __init__(self, port: int, state: Path, log: Path) -> None:
        self.log = log
        cmd = [sys.executable, "-m", "telegrasp.lab", "executor", "--bind",
               f"127.0.0.1:{port}", "--no-video", "--state", str(state), "--log-level", "info"]
        env = {**os.environ, "TELEGRASP_KEY": KEY.decode()}
        self._out = open(log, "wb")  # noqa: SIM115 - closed in close()
        self.proc = subprocess.Popen(cmd, stdout=self._out, stderr=subprocess.STDOUT, env=env)

    def wait_ready(self, timeout_s: float = 90.0) -> None:
        t0 = time.monotonic()
        while "executor ready" not in self.log.read_text(errors="replace"):
            if self.proc.poll() is not None or time.monotonic() - t0 > timeout_s:
                raise RuntimeError(self.log.read_text(errors="replace")[-2000:])
            time.sleep(0.1)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        self._out.close()


class _SetupMissed(Exception):
    """The grasp that sets the scene up came back empty (the restart is not tried)."""


async def _state(client: CommandClient, timeout: float = 5.0) -> RobotState:
    t0 = time.monotonic()
    while client.core.state is None:
        if time.monotonic() - t0 > timeout:
            raise AssertionError("no reply from the executor")
        await asyncio.sleep(0.02)
    return client.core.state


async def _grasp_the_cylinder(client: CommandClient) -> RobotState:
    """Over the standing cylinder, down to its grasp height, grasp it (the ascent lifts it)."""
    task = task_from_scenario(SCENARIO_DIR / "default.toml", CYLINDER)
    start = await _state(client)
    x, y = task.object_xy
    for axis, dist in ((Axis.X, x - start.x_mm), (Axis.Y, y - start.y_mm),
                       (Axis.Z, task.grasp_z - start.z_mm)):
        while abs(dist) > 0.5:
            step = int(max(-100, min(100, round(dist))))
            ev = await client.request(Translate(axis, step), until_done=True)
            assert isinstance(ev, Completed) and ev.ok, ev
            dist -= step
    ev = await client.request(Grasp(task.posture, task.level), until_done=True)
    if isinstance(ev, Completed) and ev.reason == "GRASP_EMPTY":
        raise _SetupMissed(ev)
    assert isinstance(ev, Completed) and ev.ok and ev.state.holding, ev
    return ev.state


def _load(path: Path) -> StateDoc:
    doc = StateStore(path, MadeFor.of(ExecutorConfig(), load_scenario(
        SCENARIO_DIR / "default.toml"))).load()
    assert doc is not None
    return doc


def _exchange(port: int, data: bytes, wait_s: float) -> bytes | None:
    """Send one datagram from a socket of its own; its answer, or None."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(wait_s)
        s.sendto(data, ("127.0.0.1", port))
        try:
            return s.recv(2048)
        except TimeoutError:
            return None


# Known race on a loaded machine: the carry can finish before the kill lands, and the
# saved world then has no running motion to resume (failed once in CI, 2026-12-23).
@pytest.mark.xfail(strict=False, reason="the carry may end before the kill on a loaded "
                   "machine (running is None in the saved world)")
def test_a_killed_executor_restarts_with_the_cylinder_still_in_the_hand(
        tmp_path: Path) -> None:
    state_file = tmp_path / "world.json"
    port = free_port_pair()
    running: list[_Executor] = []

    def start(n: int) -> _Executor:
        ex = _Executor(port, state_file, tmp_path / f"executor{n}.log")
        running.append(ex)
        ex.wait_ready()
        return ex

    async def main() -> dict:
        loop = asyncio.get_running_loop()
        out: dict = {}
        ex1 = await loop.run_in_executor(None, start, 1)
        client = await CommandClient.connect("127.0.0.1", port, NET, KEY)
        events: list[object] = []

        async def watch() -> None:
            while True:
                events.append(await client.events.get())

        watching = asyncio.ensure_future(watch())
        try:
            out["held"] = await _grasp_the_cylinder(client)
            out["epoch1"], out["sid"] = client.core.epoch, client.core.sid
            carry = await client.request(Translate(Axis.Y, 100))
            assert isinstance(carry, Acked), carry
            out["carry"] = carry
            # mid-carry (the move takes 0.75 s, then settles), a checkpoint or two into it
            await asyncio.sleep(0.7)
            ex1.proc.kill()  # SIGKILL: no shutdown, no last checkpoint
            await loop.run_in_executor(None, ex1.proc.wait)
            out["file"] = _load(state_file)
            await loop.run_in_executor(None, start, 2)
            t0 = time.monotonic()
            while not any(isinstance(e, ExecutorBack) for e in events):
                assert time.monotonic() - t0 < 10, events
                await asyncio.sleep(0.02)
            out["first"] = client.core.state  # the first reply after the restart
            out["epoch2"] = client.core.epoch
            await asyncio.sleep(0.5)
            out["settled"] = client.core.state
            out["before_move"] = _load(state_file)
            # neither a datagram recorded before the kill nor the carry sent again with
            # the new epoch runs
            seq = carry.seq
            old = encode(Request(Kind.CMD, client.core.sid, seq, out["epoch1"],
                                 "[O,T,y,100]"), KEY)
            out["old_answer"] = await loop.run_in_executor(None, _exchange, port, old, 0.5)
            again = encode(Request(Kind.CMD, client.core.sid, seq, out["epoch2"],
                                   "[O,T,y,100]"), KEY)
            out["again_answer"] = await loop.run_in_executor(None, _exchange, port, again, 0.5)
            await asyncio.sleep(0.2)
            out["after_replays"] = client.core.state
            # the commander goes on: the next move carries the cylinder
            done = await client.request(Translate(Axis.X, -50), until_done=True)
            out["done"] = done
            await asyncio.sleep(0.3)  # the checkpoint after the move
            out["after_move"] = _load(state_file)
            out["events"] = list(events)
        finally:
            watching.cancel()
            await client.close()
        return out

    for attempt in range(3):
        state_file.unlink(missing_ok=True)
        try:
            out = asyncio.run(main())
            break
        except _SetupMissed:
            if attempt == 2:
                raise
        finally:
            for ex in running:
                ex.close()
            running.clear()

    held, file, first = out["held"], out["file"], out["first"]
    assert held.holding and held.grip == 2 and held.z_mm == pytest.approx(200.0, abs=3.0)
    # the file the kill left: the cylinder held, the carry under way
    assert file.world.held_object == CYLINDER and file.world.facts.holding
    assert file.protocol.epoch == out["epoch1"]
    # ... and the carry's sequence number among the marks (its world has seen it)
    assert file.protocol.sessions[out["sid"]][0] == out["carry"].seq
    assert file.world.running == "[O,T,y,100]"
    # the client saw the executor lost, then back with a new epoch
    kinds = [type(e).__name__ for e in out["events"]]
    lost = kinds.index("ExecutorLost")
    back = next(i for i, e in enumerate(out["events"]) if isinstance(e, ExecutorBack))
    assert lost < back and out["events"][back].restarted, kinds
    assert out["epoch2"] != out["epoch1"] and isinstance(out["events"][lost], ExecutorLost)
    ended = [e for e in out["events"] if isinstance(e, Completed) and e.seq == out["carry"].seq]
    assert len(ended) == 1 and ended[0].reason == "EXECUTOR_RESTARTED", ended
    # the first reply after the restart: hold=1 at the same grip, the arm part-way along
    # the carry (where it was), at the carry's height
    assert first.holding and first.grip == held.grip and first.posture is held.posture, first
    assert 0.0 < first.y_mm < 99.0 and first.x_mm == pytest.approx(held.x_mm, abs=3.0), first
    assert first.z_mm == pytest.approx(held.z_mm, abs=3.0), first
    settled = out["settled"]
    assert settled.holding and not settled.busy
    assert settled.y_mm == pytest.approx(first.y_mm, abs=25.0)  # braked, not carried on
    # the replays ran nothing: EPOCH for the old run's datagram, silence for the repeat
    old = out["old_answer"]
    assert old is not None and parse_reply(split_mac(old)[0].decode()).result == "EPOCH"
    assert out["again_answer"] is None
    after = out["after_replays"]
    assert (after.x_mm, after.y_mm) == pytest.approx((settled.x_mm, settled.y_mm), abs=1.0)
    # the next move carries the cylinder with the hand
    done = out["done"]
    assert isinstance(done, Completed) and done.ok and done.state.holding, done
    p0 = out["before_move"].world.objects[CYLINDER].position
    p1 = out["after_move"].world.objects[CYLINDER].position
    moved = [(b - a) * 1000 for a, b in zip(p0, p1, strict=True)]
    assert moved == pytest.approx([-50.0, 0.0, 0.0], abs=5.0), moved
    assert p1[2] * 1000 > 120.0  # in the air (on the table its centre is at 50 mm)
    hand = (done.state.x_mm, done.state.y_mm)
    assert ((p1[0] * 1000 - hand[0]) ** 2 + (p1[1] * 1000 - hand[1]) ** 2) ** 0.5 < 80.0
    assert "Traceback" not in (tmp_path / "executor2.log").read_text()

