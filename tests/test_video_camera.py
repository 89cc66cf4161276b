"""The camera on a PyBullet scene, the render-to-stream pipeline, and the config models."""

from __future__ import annotations

import time

import numpy as np
import pybullet as p
import pytest
from pydantic import ValidationError
from telegrasp.commander.video.config import VideoReceiverConfig
from telegrasp.executor.video.camera import Camera
from telegrasp.executor.video.config import CameraConfig, VideoConfig
from telegrasp.executor.video.devscene import DevSimulation


@pytest.fixture
def sim() -> DevSimulation:
    s = DevSimulation()
    s.build()  # this thread renders, so this thread loads EGL
    yield s
    s.close()


def test_camera_renders_the_scene_at_stream_size(sim: DevSimulation) -> None:
    cam = Camera(sim.client_id, CameraConfig(), (640, 480))
    img = cam.render()
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    assert img.std() > 10  # not a blank frame
    # The gripper stand-in moves between renders: the images differ where it is.
    for _ in range(120):
        sim.step()
    img2 = cam.render()
    changed = np.abs(img.astype(int) - img2.astype(int)).max(axis=2) > 30
    assert 20 < changed.sum() < 0.2 * changed.size


def test_camera_sees_the_laser_dot(sim: DevSimulation) -> None:
    cfg = CameraConfig(render_width=640, render_height=480)
    cam = Camera(sim.client_id, cfg)
    for _ in range(240):  # the dot leaves the cube at the centre and lands on the table
        sim.step()
    with_dot = cam.render()
    p.resetBasePositionAndOrientation(
        sim.scene.dot, (0, 0, -5), (0, 0, 0, 1), physicsClientId=sim.client_id
    )
    without = cam.render()
    diff = np.abs(with_dot.astype(int) - without.astype(int)).max(axis=2) > 40
    ys, xs = np.nonzero(diff)
    assert diff.sum() > 3
    assert (with_dot[ys, xs, 0].astype(int) - with_dot[ys, xs, 2]).mean() > 60  # it is red


def test_camera_needs_a_connected_client() -> None:
    with pytest.raises(ValueError, match="not connected"):
        Camera(987, CameraConfig())


def test_pipeline_renders_on_the_physics_thread_only_when_watched() -> None:
    from telegrasp.commander.video.receiver import VideoReceiver
    from telegrasp.executor.video.pipeline import VideoPipeline

    sim = DevSimulation()
    pipe = VideoPipeline(VideoConfig(), CameraConfig(), ("127.0.0.1", 0))
    pipe.start()
    pipe.attach(sim)
    sim.start()
    try:
        time.sleep(0.3)
        assert pipe.stats()["render"]["rendered"] == 0  # nobody watches
        rx = VideoReceiver(VideoReceiverConfig(), pipe.address)
        rx.start()
        try:
            end = time.monotonic() + 15
            while rx.latest() is None and time.monotonic() < end:
                time.sleep(0.02)
            frame = rx.latest()
            assert frame is not None and frame.rgb.shape == (480, 640, 3)
            st = pipe.stats()
            assert st["render"]["rendered"] >= 1 and st["render"]["render_ms"]["p50"] > 0
            assert st["server"]["accepted"] == 1
        finally:
            rx.close()
    finally:
        sim.close()
        pipe.close()


def test_config_models_validate_and_resolve() -> None:
    assert VideoConfig().resolve_bind("127.0.0.1:47800") == ("127.0.0.1", 47801)
    assert VideoConfig(bind="0.0.0.0:9000").resolve_bind("127.0.0.1:47800") == ("0.0.0.0", 9000)
    assert VideoConfig(bind="").resolve_bind("127.0.0.1:47800") is None
    assert "keyint=15:min-keyint=15:scenecut=0:bframes=0" in VideoConfig(keyint=15).x265_params()
    with pytest.raises(ValidationError, match="odd"):
        VideoConfig(width=641)
    with pytest.raises(ValidationError, match="rtsp://"):
        VideoConfig(rtsp_url="http://x/y")
    with pytest.raises(ValidationError, match="extra"):
        VideoConfig(fsp=30)
    with pytest.raises(ValidationError, match="far_m"):
        CameraConfig(near_m=2.0, far_m=1.0)
    rx = VideoReceiverConfig()
    assert rx.resolve("10.0.0.2:47800") == ("10.0.0.2", 47801)
    assert VideoReceiverConfig(url="tcp://h:5").resolve("x:1") == ("h", 5)
    with pytest.raises(ValidationError, match="only tcp"):
        VideoReceiverConfig(url="rtsp://h:5/x")
    with pytest.raises(ValidationError, match="silence_reconnect_s"):
        VideoReceiverConfig(stale_after_s=3.0, silence_reconnect_s=2.0)
    for model in (CameraConfig, VideoConfig, VideoReceiverConfig):
        assert model.model_config["frozen"] and model.model_config["extra"] == "forbid"
        assert all(f.description for f in model.model_fields.values()), model
