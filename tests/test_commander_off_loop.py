"""Decoding never holds up the command link: the commander's heartbeats keep going while the
decoder works, because the session's filtering and decoding run off the event loop."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from robot_double import RecordingRobot
from telegrasp.commander.config import CommanderConfig
from telegrasp.commander.decoding.online import GazeDecider
from telegrasp.commander.gui.compositor import Compositor
from telegrasp.commander.loop import LoopConfig, run_commander
from telegrasp.commander.operator import SimulatedOperator, Task
from telegrasp.protocol.aio import CommandClient, start_server
from telegrasp.protocol.commands import Posture
from telegrasp.protocol.config import NetworkConfig

TASK = Task("cube", (0.0, 100.0), 70.0, "toys", (-100.0, 200.0), 50.0, Posture.PARALLEL, 2)
KEY = b"0123456789abcdef0123"
#: How long each decision takes here: pure Python, so it holds the GIL as long as Python
#: lets one thread run (the switch interval), like a decoder's Python-heavy parts.
SLOW_S = 0.6


@pytest.mark.realtime
def test_heartbeats_keep_going_while_the_decoder_works(monkeypatch: pytest.MonkeyPatch) -> None:
    decide = GazeDecider.decide
    decisions: list[float] = []

    def slow_decide(self, onset, now, costly=frozenset()):  # type: ignore[no-untyped-def]
        end = time.perf_counter() + SLOW_S
        x = 0.0
        while time.perf_counter() < end:
            x += 1.0
        decisions.append(time.perf_counter())
        return decide(self, onset, now, costly)

    monkeypatch.setattr(GazeDecider, "decide", slow_decide)
    sent: list[float] = []
    connect = CommandClient.connect.__func__  # type: ignore[attr-defined]

    async def recording_connect(cls, *args, **kwargs):  # type: ignore[no-untyped-def]
        client = await connect(cls, *args, **kwargs)
        transport = client._transport
        send = transport.sendto

        def sendto(data, *addr):  # type: ignore[no-untyped-def]
            sent.append(time.perf_counter())
            return send(data, *addr)

        transport.sendto = sendto
        return client

    monkeypatch.setattr(CommandClient, "connect", classmethod(recording_connect))

    async def main() -> None:
        robot = RecordingRobot()
        server = await start_server(robot, "127.0.0.1", 0, NetworkConfig(), KEY)
        cfg = CommanderConfig.model_validate({
            "executor": f"127.0.0.1:{server.address[1]}",
            "decoder": {"method": "cca", "steps_s": [1.0, 2.0]},
            "gui": {"width": 320, "height": 180},
            "markers": {"enabled": False},
        })
        op = SimulatedOperator(TASK, Compositor(cfg.gui).table)
        try:
            await run_commander(cfg, KEY, loop_config=LoopConfig(gaze_s=2.0, motion_s=0.3),
                                operator=op, use_video=False, max_s=6.0)
        finally:
            server.close()
            robot.close()

    asyncio.run(main())
    assert len(decisions) >= 3, "the slow decoder was hardly asked: nothing was tested"
    gaps = np.diff(sent)
    heartbeat_s = NetworkConfig().heartbeat_s
    # every heartbeat period has a datagram, decoding or not (0.2 s + a wide margin for a
    # loaded 2-core machine, well below the 0.6 s each decision takes)
    assert len(sent) > 6.0 / heartbeat_s / 2
    assert gaps.max() < heartbeat_s + 0.2, (gaps.max(), len(decisions))
