"""The camera renders in the encoder process from the world's visual state.

The physics thread captures a small float vector at each video tick
(``Simulation.visual_state``); the encoder process keeps a replica of the scene
(``RobotView``), poses it and renders.  What is checked: the replica shows what
the simulation shows (joints, objects, a crushed cup, the laser dot), the stream
of a real robot arrives rendered in the encoder process with the physics thread
rendering nothing, and a replica that cannot be built falls back to rendering
on the physics thread.
"""

from __future__ import annotations

import pickle
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pybullet as p
import pytest
from telegrasp.commander.video.config import VideoReceiverConfig
from telegrasp.commander.video.receiver import DecodedFrame, VideoReceiver
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.pybullet_robot import PyBulletRobot
from telegrasp.executor.robot.sim import RobotView, RobotViewSpec, Simulation
from telegrasp.executor.video.camera import Camera
from telegrasp.executor.video.config import CameraConfig, VideoConfig
from telegrasp.executor.video.pipeline import VideoPipeline
from telegrasp.executor.video.render import RenderSource, StateRenderer


def wait_for(cond: Callable[[], bool], timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return bool(cond())


def _on_one_thread(fn: Callable[[], Any]) -> Any:
    """Run ``fn`` on a fresh thread (each EGL context belongs to the thread that loaded
    it) and return its result."""
    out: list[Any] = []
    err: list[BaseException] = []

    def run() -> None:
        try:
            out.append(fn())
        except BaseException as exc:
            err.append(exc)

    t = threading.Thread(target=run)
    t.start()
    t.join(120)
    if err:
        raise err[0]
    return out[0]


def test_the_replica_shows_what_the_simulation_shows() -> None:
    def check() -> dict[str, Any]:
        cfg = RobotConfig(render=True)
        sim = Simulation(cfg)
        # the recipe travels to the encoder process pickled
        view: RobotView = pickle.loads(pickle.dumps(RobotViewSpec(cfg, sim.scenario))).build()
        try:
            sim.teleport((40.0, -30.0, 120.0))
            sim.run_for(0.2)
            # crush the first object as the hand would (its body is swapped)
            name = next(iter(sim.objects))
            sim._scene.squash_object(name, (1.0, 0.0, 0.0))
            sim.run_for(0.05)
            state = sim.visual_state()
            t0 = time.perf_counter()
            for _ in range(50):
                sim.visual_state()
            capture_ms = (time.perf_counter() - t0) / 50 * 1e3
            view.apply(pickle.loads(pickle.dumps(state)))
            sc, vc = sim.client_id, view.client_id
            movable = sim._scene.joints.movable
            q_sim = [s[0] for s in p.getJointStates(sim.robot, movable, physicsClientId=sc)]
            q_view = [s[0] for s in p.getJointStates(view._scene.robot, movable,
                                                     physicsClientId=vc)]
            poses = {}
            for n, ob in sim.objects.items():
                a = p.getBasePositionAndOrientation(ob.body, physicsClientId=sc)
                b = p.getBasePositionAndOrientation(view._scene.objects[n].body,
                                                    physicsClientId=vc)
                poses[n] = (np.r_[a[0], a[1]], np.r_[b[0], b[1]])
            cam = CameraConfig()
            img_sim = Camera(sc, cam).render()
            img_view = Camera(vc, cam).render()
            with pytest.raises(ValueError, match="expected"):
                view.apply(state[:-1])
            return {"q": (q_sim, q_view), "poses": poses, "crushed": view.object_crushed(name),
                    "images": (img_sim, img_view), "size": (state.shape, view.size),
                    "capture_ms": capture_ms}
        finally:
            view.close()
            sim.close()

    r = _on_one_thread(check)
    assert r["size"][0] == (r["size"][1],)
    assert r["size"][1] * 8 < 4096  # a few hundred bytes, not a frame
    np.testing.assert_allclose(*r["q"], atol=1e-9)
    for a, b in r["poses"].values():
        np.testing.assert_allclose(a, b, atol=1e-9)
    assert r["crushed"]
    img_sim, img_view = r["images"]
    assert img_sim.shape == img_view.shape == (480, 640, 3)
    # The same scene, posed alike: the same picture (the laser dot included).
    assert np.abs(img_sim.astype(int) - img_view.astype(int)).mean() < 1.0


class _FailingSpec:
    """A scene that cannot be built (no renderer, say)."""

    def build(self) -> Any:
        raise RuntimeError("no EGL here")


def test_a_renderer_that_cannot_build_its_scene_says_so() -> None:
    submitted: list[Any] = []
    r = StateRenderer(_FailingSpec(), CameraConfig(), (640, 480),
                      lambda rgb, t: submitted.append(t))
    r.start()
    try:
        assert wait_for(lambda: r.state == "failed", 10.0)
        r.offer(np.zeros(3), time.time())
        assert r.stats()["error"] == "RuntimeError: no EGL here"
        assert not submitted
    finally:
        r.close()


def _stream(robot: PyBulletRobot, video: VideoConfig, n: int
            ) -> tuple[list[DecodedFrame], dict[str, Any], VideoPipeline]:
    pipe = VideoPipeline(video, CameraConfig(), ("127.0.0.1", 0))
    pipe.start()
    rx = VideoReceiver(VideoReceiverConfig(), pipe.address)
    shown: list[DecodedFrame] = []
    rx.add_listener(shown.append)
    try:
        pipe.attach(robot)  # type: ignore[arg-type]
        rx.start()
        assert wait_for(lambda: len(shown) >= n, 60.0), pipe.stats()
        stats = pipe.stats()
    finally:
        rx.close()
        pipe.close()
    return shown, stats, pipe


def test_the_stream_is_rendered_in_the_encoder_process() -> None:
    robot = PyBulletRobot(RobotConfig(render=True))
    try:
        t_start = time.time()
        shown, stats, pipe = _stream(robot, VideoConfig(), 20)
        # The same scene rendered on the physics thread, for comparison.
        here = robot.call(lambda sim: Camera(sim.client_id, CameraConfig()).render(), 30.0)
    finally:
        robot.close()
    assert stats["render"]["where"] == "encoder process"
    assert stats["render"]["rendered"] == 0  # the physics thread rendered nothing
    assert stats["render"]["states_sent"] >= 20
    assert stats["renderer"]["state"] == "rendering"
    assert stats["renderer"]["rendered"] >= 20
    assert pipe.render_samples_ms() == []
    last = shown[-1]
    # The stamp is the instant the state was captured on the physics thread.
    assert t_start < last.capture_time <= last.receive_time
    assert np.abs(last.rgb.astype(int) - np.asarray(here).astype(int)).mean() < 6


def test_a_replica_that_cannot_be_built_falls_back_to_the_physics_thread(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    robot = PyBulletRobot(RobotConfig(render=True))
    source = robot.render_source()
    monkeypatch.setattr(robot, "render_source",
                        lambda: RenderSource(_FailingSpec(), source.capture))
    try:
        shown, stats, _ = _stream(robot, VideoConfig(), 10)
    finally:
        robot.close()
    assert stats["render"]["where"] == "physics thread"
    assert stats["render"]["rendered"] >= 10
    assert stats["renderer"]["state"] == "failed"
    assert len(shown) >= 10


def test_render_process_off_renders_on_the_physics_thread() -> None:
    robot = PyBulletRobot(RobotConfig(render=True))
    try:
        shown, stats, _ = _stream(robot, VideoConfig(render_process=False), 10)
    finally:
        robot.close()
    assert stats["render"]["where"] == "physics thread"
    assert stats["render"]["rendered"] >= 10 and stats["render"]["states_sent"] == 0
    assert "renderer" not in stats
