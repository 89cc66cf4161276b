"""Every object of the scene is drawn on the robot's camera.

PyBullet's EGL renderer (the video stream's and the depth camera's) cannot read a
mesh given inline as vertices and indices: the paper cup, the one object built that
way, was missing from the operator's video ("issue extracting mesh from COLLADA/STL
file" on stderr, and not one pixel changed when it was moved away).  Its visual
shape now comes from an OBJ file.
"""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.sim import RobotViewSpec
from telegrasp.executor.video.camera import Camera
from telegrasp.executor.video.config import CameraConfig
from telegrasp.shared.scenario import SCENARIO_DIR, load_scenario


@pytest.fixture(scope="module")
def view():
    v = RobotViewSpec(RobotConfig(), load_scenario(SCENARIO_DIR / "default.toml")).build()
    try:
        # the defect is the EGL renderer's (TinyRenderer drew the cup): the test needs EGL
        assert v._scene.egl is not None and v._scene.egl >= 0, "EGL plugin not loaded"
        yield v, Camera(v.client_id, CameraConfig(render_width=320, render_height=240),
                        (320, 240))
    finally:
        v.close()


@pytest.mark.parametrize("name", [o.name for o in load_scenario(
    SCENARIO_DIR / "default.toml").objects])
def test_each_object_is_drawn_on_the_camera(view, name: str) -> None:
    v, camera = view
    body = v._scene.objects[name].body
    c = v.client_id
    pose = p.getBasePositionAndOrientation(body, physicsClientId=c)
    with_it = camera.render().astype(int)
    p.resetBasePositionAndOrientation(body, [5.0, 5.0, -5.0], pose[1], physicsClientId=c)
    try:
        without = camera.render().astype(int)
    finally:
        p.resetBasePositionAndOrientation(body, pose[0], pose[1], physicsClientId=c)
    changed = int((np.abs(with_it - without).sum(axis=-1) > 30).sum())
    assert changed > 30, f"{name}: {changed} pixels change when it is taken away"
