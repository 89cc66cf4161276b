"""PyBulletRobot's threading contract (the one test with a real-time thread)."""

from __future__ import annotations

import threading

import pytest
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.pybullet_robot import PyBulletRobot
from telegrasp.protocol.commands import Axis, Stop, Translate
from telegrasp.protocol.robot_port import Outcome
from telegrasp.shared.scenario import Scenario


class _Done:
    """Collects on_done calls and the threads they came from."""

    def __init__(self) -> None:
        self.outcomes: list[Outcome] = []
        self.threads: list[str] = []
        self.event = threading.Event()

    def __call__(self, outcome: Outcome) -> None:
        self.outcomes.append(outcome)
        self.threads.append(threading.current_thread().name)
        self.event.set()


def test_threading_contract():
    robot = PyBulletRobot(RobotConfig(), Scenario())
    try:
        assert robot.state().z_mm == pytest.approx(200, abs=1)
        done = _Done()
        seen_in_callback = []
        original = done.__call__

        def recording(outcome: Outcome) -> None:
            # what the command server reads when it builds the completion reply
            seen_in_callback.append(robot.state())
            original(outcome)

        assert robot.execute(Translate(Axis.X, 50), recording) is None
        assert robot.state().busy  # the snapshot is updated before execute returns
        assert robot.execute(Translate(Axis.Y, 50), _Done()) == "BUSY"
        assert done.event.wait(5.0)
        assert done.outcomes[0].ok
        assert done.threads == ["pybullet-physics"]
        # the completion sees the final state, not the one from before the motion ended
        assert not seen_in_callback[0].busy
        assert seen_in_callback[0].x_mm == pytest.approx(50, abs=2)
        assert not robot.state().busy
        assert robot.state().x_mm == pytest.approx(50, abs=2)

        # Refusal: nothing moves and on_done is never called.
        refused = _Done()
        for _ in range(4):
            if robot.execute(Translate(Axis.X, 100), refused) == "WORKSPACE":
                break
            refused.event.wait(5.0)
            refused.event.clear()
        n_before = len(refused.outcomes)
        assert robot.execute(Translate(Axis.X, 100), refused) == "WORKSPACE"

        # Stop is accepted and ends a running move with STOPPED; hold does the same
        # with WATCHDOG.
        move, stop = _Done(), _Done()
        assert robot.execute(Translate(Axis.X, -100), move) is None
        assert robot.execute(Stop(), stop) is None
        assert stop.event.wait(2.0) and move.event.wait(2.0)
        assert move.outcomes[0].reason == "STOPPED" and stop.outcomes[0].ok
        move2 = _Done()
        assert robot.execute(Translate(Axis.Y, 50), move2) is None
        robot.hold()
        assert move2.event.wait(2.0)
        assert move2.outcomes[0].reason == "WATCHDOG"

        # A periodic hook runs on the physics thread with the client id.
        seen: list[tuple[int, str]] = []
        robot.add_periodic(60.0, lambda cid, t: seen.append(
            (cid, threading.current_thread().name)))
        robot.call(lambda sim: sim.run_for(0.0))
        deadline = threading.Event()
        deadline.wait(0.3)
        assert seen and all(name == "pybullet-physics" for _, name in seen)
        for outcomes in (done.outcomes, move.outcomes, move2.outcomes, stop.outcomes):
            assert len(outcomes) == 1  # exactly once
        assert len(refused.outcomes) == n_before
    finally:
        robot.close()
    assert robot.execute(Translate(Axis.X, 50), _Done()) == "CLOSED"
    robot.close()  # idempotent


def test_egl_rendering_from_the_periodic_hook():
    import numpy as np
    import pybullet as p
    from telegrasp.executor.robot.sim import Simulation

    frames: list[np.ndarray] = []
    view = p.computeViewMatrix([0.5, -0.4, 0.5], [0, 0, 0.05], [0, 0, 1])
    proj = p.computeProjectionMatrixFOV(60, 4 / 3, 0.02, 3.0)

    def render(cid: int, _t: float) -> None:
        _, _, rgba, _, _ = p.getCameraImage(
            160, 120, view, proj, renderer=p.ER_BULLET_HARDWARE_OPENGL,
            flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=cid)
        frames.append(np.asarray(rgba, dtype=np.uint8).reshape(120, 160, 4))

    with Simulation(RobotConfig(render=True), Scenario()) as sim:
        sim.add_periodic(30.0, render)
        sim.run_for(0.2)
    assert 5 <= len(frames) <= 7
    img = frames[-1][:, :, :3].astype(int)
    assert img.std() > 10  # a scene (table, arm), not a blank buffer
