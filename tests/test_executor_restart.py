"""Faults with the real executor: ``telegrasp executor`` (PyBullet, no video) as a subprocess.

- The command link dies while the robot holds the standing cylinder (the
  commander's client vanishes without a word, as a killed process does): the
  executor's watchdog halts the motion and keeps the grip; a fresh client
  finds the object still held and the hand still, well after the timeout.
  (A killed executor started without ``--state`` loses its world; with one it
  keeps it: tests/test_executor_state_restart.py.)
- SIGTERM during a motion: the executor shuts down in order and exits 0.
- kill -9 and a restart on the same port, under a running commander: the
  link is reported lost, then back with a new epoch; nothing is sent while
  it is lost; commands work again afterwards.

Real time throughout (the physics runs paced by the wall clock); about 10 s
and 15 s.
"""

from __future__ import annotations

import asyncio
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from telegrasp.commander.operator import task_from_scenario
from telegrasp.lab.demo import ExecutorProcess, free_port_pair
from telegrasp.protocol.aio import CommandClient
from telegrasp.protocol.client_core import (
    Acked,
    Completed,
    ExecutorBack,
    ExecutorLost,
    Refused,
)
from telegrasp.protocol.commands import Axis, Grasp, Translate
from telegrasp.protocol.config import NetworkConfig
from telegrasp.protocol.state import RobotState
from telegrasp.shared.scenario import SCENARIO_DIR

KEY = b"0123456789abcdef0123"
WATCHDOG_S = 0.4
ENV = {"TELEGRASP_EXECUTOR__VIDEO_ENABLED": "false",
       "TELEGRASP_EXECUTOR__NETWORK__WATCHDOG_S": str(WATCHDOG_S)}
NET = NetworkConfig(lost_after_s=0.6, command_deadline_s=0.6)
# the executor's physics is paced by the wall clock, the watchdog and link timeouts are short
pytestmark = pytest.mark.realtime


@contextmanager
def executor(log: Path, port: int | None = None) -> Iterator[ExecutorProcess]:
    ex = ExecutorProcess(port or free_port_pair(), KEY, log, env=ENV)
    try:
        ex.wait_ready(60)
        yield ex
    finally:
        ex.stop(10)


async def _state(client: CommandClient, timeout: float = 3.0) -> RobotState:
    """The state of the newest reply (waits for the first one)."""
    t0 = time.monotonic()
    while client.core.state is None:
        if time.monotonic() - t0 > timeout:
            raise AssertionError("no reply from the executor")
        await asyncio.sleep(0.02)
    return client.core.state


async def _idle(client: CommandClient, timeout: float) -> RobotState:
    """The newest reported state once the robot is not busy (waits for that)."""
    t0 = time.monotonic()
    while (state := await _state(client, timeout)).busy:
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"the robot is still busy after {timeout} s: {state}")
        await asyncio.sleep(0.05)
    return state


async def _do(client: CommandClient, command) -> RobotState:  # noqa: ANN001
    ev = await client.request(command, until_done=True)
    assert isinstance(ev, Completed) and ev.ok, (command, ev)
    return ev.state


async def _grasp_the_cylinder(client: CommandClient) -> RobotState:
    """Translate over the standing cylinder, descend to its grasp height, grasp it."""
    task = task_from_scenario(SCENARIO_DIR / "default.toml", "standing_cylinder")
    start = await _state(client)
    x, y = task.object_xy
    for axis, dist in ((Axis.X, x - start.x_mm), (Axis.Y, y - start.y_mm),
                       (Axis.Z, task.grasp_z - start.z_mm)):
        while abs(dist) > 0.5:
            step = int(max(-100, min(100, round(dist))))
            await _do(client, Translate(axis, step))
            dist -= step
    here = await _state(client)
    assert (here.x_mm, here.y_mm, here.z_mm) == pytest.approx((x, y, task.grasp_z), abs=2.0)
    ev = await client.request(Grasp(task.posture, task.level), until_done=True)  # closes, lifts
    if isinstance(ev, Completed) and ev.reason == "GRASP_EMPTY":
        raise _SetupMissed(ev)
    assert isinstance(ev, Completed) and ev.ok, ev
    return ev.state


class _SetupMissed(Exception):
    """The grasp that sets the scene up came back empty (the watchdog is not tried)."""


@pytest.mark.slow
def test_the_watchdog_keeps_the_grasped_cylinder_held_and_sigterm_stops_in_order(
        tmp_path: Path) -> None:
    log = tmp_path / "executor.log"

    async def main(ex: ExecutorProcess) -> dict:
        out: dict = {}
        a = await CommandClient.connect("127.0.0.1", ex.port, NET, KEY)
        try:
            held = await _grasp_the_cylinder(a)
            out["held"] = held
            # carry it sideways and die in the middle of the motion, without a word
            ev = await a.request(Translate(Axis.Y, 100))
            assert isinstance(ev, Acked), ev
        finally:
            await a.close()
        t_dead = time.monotonic()
        await asyncio.sleep(WATCHDOG_S + 0.8)
        b = await CommandClient.connect("127.0.0.1", ex.port, NET, KEY)
        try:
            out["after"] = await _state(b)
            out["t_after"] = time.monotonic() - t_dead
            await asyncio.sleep(1.0)
            out["later"] = b.core.state
            # (a) SIGTERM in the middle of a motion
            ev = await b.request(Translate(Axis.X, -100))
            assert isinstance(ev, Acked), ev
            await asyncio.sleep(0.2)
            ex.proc.send_signal(signal.SIGTERM)
            out["exit"] = await asyncio.get_running_loop().run_in_executor(
                None, lambda: ex.proc.wait(20))
        finally:
            await b.close()
        return out

    # The scene's grasp in real time (wall-clock-paced physics, a process of its own)
    # now and then closes on nothing: the standing cylinder is then not where the
    # hand is.  That is the setup failing, not the watchdog; a fresh executor
    # tries again.  (In simulated time the same grasp is pinned by test_robot_grasp.)
    for attempt in range(3):
        try:
            with executor(log) as ex:
                out = asyncio.run(main(ex))
            break
        except _SetupMissed:
            if attempt == 2:
                raise
    text = log.read_text()
    held, after, later = out["held"], out["after"], out["later"]
    assert held.holding and not held.crushed and held.z_mm == pytest.approx(200.0, abs=3.0)
    # the watchdog halted the carry part-way (it would have ended at y = 100) ...
    assert "holding the robot" in text
    assert not after.busy and -1.0 <= after.y_mm < 98.0, after
    # ... and the hand keeps the cylinder: contacts still hold it, the hand does not move
    assert after.holding and after.grip == held.grip and not after.crushed
    assert after.z_mm == pytest.approx(held.z_mm, abs=3.0)
    assert later.holding and not later.busy
    assert (later.x_mm, later.y_mm, later.z_mm) == pytest.approx(
        (after.x_mm, after.y_mm, after.z_mm), abs=1.0)
    # SIGTERM: in order, exit status 0
    assert out["exit"] == 0, text[-2000:]
    assert "executor stopped" in text and "Traceback" not in text


@pytest.mark.slow
def test_the_commander_across_an_executor_kill_and_restart(tmp_path: Path) -> None:
    from telegrasp.commander.config import CommanderConfig
    from telegrasp.commander.gui.compositor import Compositor
    from telegrasp.commander.loop import LoopConfig, run_commander
    from telegrasp.commander.operator import SimulatedOperator

    port = free_port_pair()
    cfg = CommanderConfig.model_validate({
        "executor": f"127.0.0.1:{port}",
        "network": {"lost_after_s": 0.6, "command_deadline_s": 0.6},
        "decoder": {"method": "cca", "steps_s": [1.0]},
        "gui": {"width": 320, "height": 180},
    })
    task = task_from_scenario(SCENARIO_DIR / "default.toml", "standing_cylinder")
    op = SimulatedOperator(task, Compositor(cfg.gui).table)
    ex1 = ExecutorProcess(port, KEY, tmp_path / "executor1.log", env=ENV)
    ex2: ExecutorProcess | None = None

    async def main() -> tuple:
        nonlocal ex2
        aloop = asyncio.get_running_loop()
        await aloop.run_in_executor(None, ex1.wait_ready, 60.0)
        watcher = await CommandClient.connect("127.0.0.1", port, NET, KEY)
        events: list[tuple[float, object]] = []

        async def watch() -> None:
            while True:
                ev = await watcher.events.get()
                events.append((time.perf_counter(), ev))

        watching = asyncio.ensure_future(watch())
        run = asyncio.ensure_future(run_commander(
            cfg, KEY, loop_config=LoopConfig(gaze_s=1.0, motion_s=0.3), operator=op,
            use_video=False, max_s=13.0, eeg_stale_s=0.5))
        try:
            await _state(watcher, 10.0)
            epoch1 = watcher.core.epoch
            await asyncio.sleep(4.0)
            ex1.proc.kill()  # SIGKILL: no shutdown at all
            t_kill = time.perf_counter()
            await aloop.run_in_executor(None, ex1.proc.wait)
            await asyncio.sleep(2.5)
            ex2 = ExecutorProcess(port, KEY, tmp_path / "executor2.log", env=ENV)
            await aloop.run_in_executor(None, ex2.wait_ready, 60.0)
            t_up = time.perf_counter()
            result = await run
            # a command after the restart works, once the commander has stopped and the
            # motion it began last has ended (on a busy machine the commander's last
            # command can come just before its time limit)
            # (the newest state the watcher has may predate that command's start, so a
            # BUSY refusal waits for the robot again; CI saw one)
            for _ in range(3):
                await _idle(watcher, 10.0)
                done = await watcher.request(Translate(Axis.Z, -50), until_done=True)
                if not (isinstance(done, Refused) and done.reason == "BUSY"):
                    break
            return result, events, epoch1, watcher.core.epoch, t_kill, t_up, done
        finally:
            if not run.done():
                run.cancel()
            watching.cancel()
            await watcher.close()

    try:
        result, events, epoch1, epoch2, t_kill, t_up, done = asyncio.run(main())
    finally:
        ex1.stop(5)
        if ex2 is not None:
            ex2.stop(10)
    assert result.error and "time limit" in result.error
    # the watcher's link: lost after the kill, back from the new run with a new epoch
    lost = [t for t, e in events if isinstance(e, ExecutorLost)]
    back = [(t, e.restarted) for t, e in events if isinstance(e, ExecutorBack)]
    assert lost and t_kill < lost[0] < t_kill + 2.0, (t_kill, events)
    assert back and back[0][0] > t_up - 0.5 and back[0][1] is True, (t_up, back)
    assert epoch2 != epoch1
    assert isinstance(done, Completed) and done.ok, done
    # the commander: saw the loss, sent nothing meanwhile, went on
    assert any("executor lost" in s for s in result.status_seen), result.status_seen
    before = [c for c in result.commands if c.t < t_kill]
    assert before and any(c.done == "ok" for c in before)  # it worked before
    assert [c for c in result.commands if t_kill + 0.8 <= c.t <= t_up] == []
    assert any(c.t > t_up for c in result.commands) or any(t.onset > t_up for t in result.trials)
    after = [c for c in result.commands if c.t > t_up]
    assert all(not c.answer.startswith("refused EPOCH") for c in after)
