"""The commander shell against a live command server: lost EEG and a restarted executor.

Real sockets on loopback, the real client, FSM, decoder, GUI thread and a
virtual subject in real time; the robot is the recording double (no video,
``use_video=False``).  The outage tests run about 10 s each, the wrong key 3 s.
"""

from __future__ import annotations

import asyncio
import time

import pytest
from robot_double import RecordingRobot
from telegrasp.commander.config import CommanderConfig
from telegrasp.commander.eeg.virtual import VirtualSource
from telegrasp.commander.loop import LoopConfig, run_commander
from telegrasp.commander.operator import SimulatedOperator, Task
from telegrasp.protocol.aio import start_server
from telegrasp.protocol.commands import Posture
from telegrasp.protocol.config import NetworkConfig

TASK = Task("cube", (0.0, 100.0), 70.0, "toys", (-100.0, 200.0), 50.0, Posture.PARALLEL, 2)
KEY = b"0123456789abcdef0123"


def config(port: int) -> CommanderConfig:
    return CommanderConfig.model_validate({
        "executor": f"127.0.0.1:{port}",
        "network": {"lost_after_s": 0.6, "command_deadline_s": 0.6},
        "decoder": {"method": "cca", "steps_s": [1.0]},
        "gui": {"width": 320, "height": 180},
    })


async def _run(port: int, fault, seconds: float):
    from telegrasp.commander.gui.compositor import Compositor

    cfg = config(port)
    op = SimulatedOperator(TASK, Compositor(cfg.gui).table)
    task = asyncio.ensure_future(run_commander(
        cfg, KEY, loop_config=LoopConfig(gaze_s=1.0, motion_s=0.3), operator=op,
        use_video=False, max_s=seconds, eeg_stale_s=0.5))
    spans = await fault()
    result = await task
    return result, spans


@pytest.mark.slow
def test_no_command_is_sent_while_the_eeg_is_lost(monkeypatch):
    blocked = {"on": False}
    read = VirtualSource.read

    def gated(self, timeout: float = 1.0):
        if blocked["on"]:
            time.sleep(0.05)
            self.subject.generate(self.clock())  # the samples of the outage are lost
            return None
        return read(self, timeout)

    monkeypatch.setattr(VirtualSource, "read", gated)

    async def main():
        robot = RecordingRobot()
        server = await start_server(robot, "127.0.0.1", 0, NetworkConfig(), KEY)

        async def fault():
            await asyncio.sleep(4.0)
            blocked["on"] = True
            t0 = time.perf_counter()
            await asyncio.sleep(2.5)
            blocked["on"] = False
            return t0, time.perf_counter()

        try:
            return await _run(server.address[1], fault, 10.0)
        finally:
            server.close()
            robot.close()

    result, (t0, t1) = asyncio.run(main())
    assert any("EEG lost" in s for s in result.status_seen)
    during = [c for c in result.commands if t0 + 0.6 <= c.t <= t1]
    assert during == [], during
    assert any(c.t < t0 for c in result.commands)  # it worked before
    # and again after: the samples of the outage are a gap no window may span
    assert any(c.t > t1 + 0.5 for c in result.commands) or \
        any(t.onset > t1 for t in result.trials)


@pytest.mark.slow
def test_the_commander_waits_for_a_restarted_executor_and_goes_on():
    async def main():
        robot = RecordingRobot()
        server = await start_server(robot, "127.0.0.1", 0, NetworkConfig(), KEY)
        port = server.address[1]
        state: dict = {}

        async def fault():
            await asyncio.sleep(4.0)
            server.close()
            t0 = time.perf_counter()
            await asyncio.sleep(2.5)
            t1 = time.perf_counter()
            state["server"] = await start_server(robot, "127.0.0.1", port, NetworkConfig(), KEY)
            return t0, t1

        try:
            return await _run(port, fault, 11.0)
        finally:
            state.get("server", server).close()
            robot.close()

    result, (t0, t1) = asyncio.run(main())
    assert any("executor lost" in s for s in result.status_seen)
    # nothing new is sent once the link is known lost (lost_after_s = 0.6 s)
    assert [c for c in result.commands if t0 + 0.8 <= c.t <= t1] == []
    assert any(c.t > t1 for c in result.commands) or any(t.onset > t1 for t in result.trials)


def test_a_commander_with_the_wrong_key_cannot_move_the_robot():
    from telegrasp.commander.gui.compositor import Compositor

    async def main():
        robot = RecordingRobot()
        server = await start_server(robot, "127.0.0.1", 0, NetworkConfig(), KEY)
        try:
            cfg = config(server.address[1])
            op = SimulatedOperator(TASK, Compositor(cfg.gui).table)
            result = await run_commander(
                cfg, b"not-the-key-0123456789", loop_config=LoopConfig(gaze_s=1.0),
                operator=op, use_video=False, max_s=3.0)
            return robot, result, dict(server.core.counters.values)
        finally:
            server.close()
            robot.close()

    robot, result, counters = asyncio.run(main())
    assert robot.executed == [] and result.commands == [] and result.trials == []
    assert result.status_seen and all("executor not up yet" in s for s in result.status_seen)
    assert counters.get("dropped_AUTH", 0) > 0  # its datagrams were dropped, unanswered
