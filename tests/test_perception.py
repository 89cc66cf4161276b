"""Perception without object models: every object of the default scene is found
near its true place (ground truth from the simulation, for the test only), the
robot and the boxes are not reported, ids survive rescans, and the pure parts
(back-projection, self-filter, id matching, model completion) do what they say.
"""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
from telegrasp.executor.perception.cloud import back_project, linear_depth, project
from telegrasp.executor.perception.model import build_model
from telegrasp.executor.perception.segment import Shape, match_ids, robot_mask
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.sim import Simulation


def _true_centre(sim: Simulation, name: str) -> np.ndarray:
    """Footprint centre (x, y) of an object's collision geometry, m (ground truth)."""
    body = sim.objects[name].body
    c = sim.client_id
    data = p.getCollisionShapeData(body, -1, physicsClientId=c)
    if data and data[0][2] == p.GEOM_MESH:
        _, verts = p.getMeshData(body, -1, physicsClientId=c)
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=c)
        rot = np.asarray(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        world = np.asarray(verts) @ rot.T + pos
        return (world[:, :2].min(axis=0) + world[:, :2].max(axis=0)) / 2
    lo, hi = p.getAABB(body, -1, physicsClientId=c)
    return (np.asarray(lo[:2]) + np.asarray(hi[:2])) / 2


@pytest.fixture(scope="module")
def scene():
    sim = Simulation(RobotConfig())
    sim.run_for(0.5)  # objects at rest, the settle rescan done
    yield sim
    sim.close()


def test_finds_every_object_near_its_true_position(scene):
    cands = scene.scanner.candidates
    truth = {n: _true_centre(scene, n) for n in scene.objects}
    assert len(cands) == len(truth), [(c.id, c.x_mm, c.y_mm) for c in cands]
    for name, xy in truth.items():
        err = min(np.hypot(c.x_mm - xy[0] * 1000, c.y_mm - xy[1] * 1000) for c in cands)
        assert err < 15.0, f"{name}: nearest candidate {err:.1f} mm away"


def test_reports_neither_robot_nor_boxes(scene):
    gc = scene.grasp_centre() * 1000
    base = np.asarray(scene.config.base_mm)
    for c in scene.scanner.candidates:
        assert np.hypot(c.x_mm - gc[0], c.y_mm - gc[1]) > 30 or c.model.top < 0.15
        assert np.hypot(c.x_mm - base[0], c.y_mm - base[1]) > 120
        for b in scene.scenario.boxes:
            inside = (abs(c.x_mm - b.position_mm[0]) < b.size_mm[0] / 2
                      and abs(c.y_mm - b.position_mm[1]) < b.size_mm[1] / 2)
            assert not inside, f"candidate {c.id} is box {b.name}"
    report = scene.scanner.last_report
    assert report.robot_points > 1000 and report.fixture_points > 1000


def test_the_hand_down_at_the_table_is_not_an_object():
    with Simulation(RobotConfig()) as sim:
        sim.run_for(0.5)
        count = len(sim.scanner.candidates)
        sim.teleport((-200.0, -200.0, 35.0))  # fingertips a few mm above the table
        sim.rescan()
        assert len(sim.scanner.candidates) == count
        for c in sim.scanner.candidates:
            assert np.hypot(c.x_mm + 200, c.y_mm + 200) > 60, c


def test_markers_in_state_pixels_on_the_stream(scene):
    st = scene.state()
    assert st.objects is not None and len(st.objects) == len(scene.scanner.candidates)
    assert st.boxes is not None and [b.id for b in st.boxes] == [1, 2, 3]
    # Box ids follow the scenario's box order (PROTOCOL.md §2.1).
    assert [(b.x_mm, b.y_mm) for b in st.boxes] == [
        tuple(round(v) for v in b.position_mm) for b in scene.scenario.boxes]
    for m in st.objects + st.boxes:
        assert 0 <= m.u < 640 and 0 <= m.v < 480


def test_ids_stable_across_rescans_and_an_arm_move(scene):
    before = {c.id: (c.x_mm, c.y_mm) for c in scene.scanner.candidates}
    scene.teleport((0.0, 150.0, 250.0))
    scene.rescan()
    after = {c.id: (c.x_mm, c.y_mm) for c in scene.scanner.candidates}
    assert set(after) == set(before)
    # The arm over the table hides other parts of the objects; a centre may
    # move by up to a few centimetres (the apple's by about 2), within the
    # match radius that keeps its id.
    for i, xy in before.items():
        assert np.hypot(*(np.subtract(after[i], xy))) < 30.0


def test_disabled_mode_reports_nothing_and_refuses():
    from telegrasp.protocol.commands import AutoGrasp

    cfg = RobotConfig(autonomous={"enabled": False})
    with Simulation(cfg) as sim:
        assert sim.state().objects is None and sim.state().boxes is None
        assert sim.start(AutoGrasp(1)) == "UNSUPPORTED"


def test_back_projection_inverts_projection():
    view = p.computeViewMatrix([0.7, -0.4, 0.6], [0, 0, 0.1], [0, 0, 1])
    proj = p.computeProjectionMatrixFOV(55, 4 / 3, 0.05, 6.0)
    pts = np.array([[0.0, 0.0, 0.0], [0.1, -0.05, 0.03], [-0.2, 0.1, 0.1]])
    uv = project(pts, view, proj, (64, 48))
    # A synthetic depth buffer holding those points at their pixels.
    from telegrasp.executor.perception.cloud import gl_matrix

    clip = np.c_[pts, np.ones(3)] @ (gl_matrix(proj) @ gl_matrix(view)).T
    d = (clip[:, 2] / clip[:, 3] + 1) / 2
    buf = np.ones((48, 64))
    ij = np.floor(uv).astype(int)
    buf[ij[:, 1], ij[:, 0]] = d
    back = back_project(buf, view, proj)[ij[:, 1], ij[:, 0]]
    # Pixel quantisation: within a pixel's footprint (~1.5 cm at 64 px).
    assert np.abs(back - pts).max() < 0.02
    assert np.isnan(back_project(np.ones((4, 4)), view, proj)).all()
    assert linear_depth(np.array([0.0]), 0.05, 6.0)[0] == pytest.approx(0.05)


def test_robot_mask_box_and_cylinder():
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 0, 0]
    shapes = [Shape("box", (0.1, 0.1, 0.1), pose), Shape("cylinder", (0.2, 0.05), np.eye(4))]
    pts = np.array([[1.0, 0, 0], [1.06, 0, 0], [0, 0.04, 0.09], [0, 0.07, 0], [0.5, 0, 0]])
    assert robot_mask(pts, shapes, 0.0).tolist() == [True, False, True, False, False]
    assert robot_mask(pts, shapes, 0.02).tolist() == [True, True, True, True, False]


def test_match_ids_keeps_nearest_and_fills_free():
    prev = {1: np.array([0.0, 0.0]), 2: np.array([0.1, 0.0])}
    ids = match_ids(prev, [np.array([0.101, 0.0]), np.array([0.5, 0.5]), np.array([0.0, 0.01])],
                    0.04)
    assert ids == [2, 3, 1]


def test_match_ids_new_ids_avoid_every_previous_id():
    # Id 1's object went away (grasped); a new object must not take its
    # number in the next scan, or an [A,G,1] from the last reply would grasp it.
    prev = {1: np.array([0.0, 0.0]), 2: np.array([0.1, 0.0])}
    assert match_ids(prev, [np.array([0.1, 0.0]), np.array([0.3, 0.3])], 0.04) == [2, 3]
    # Only when every other id is in use are ids of vanished objects reused.
    prev = {i: np.array([0.1 * i, 0.0]) for i in range(1, 4)}
    assert match_ids(prev, [np.array([0.2, 0.0]), np.array([5.0, 5.0]), np.array([6.0, 6.0])],
                     0.04, max_id=4) == [2, 4, 1]
    with pytest.raises(ValueError):
        match_ids(prev, [np.array([5.0, 5.0])] * 4, 0.04, max_id=3)


def test_a_vanished_objects_id_is_not_given_to_another_in_the_next_scan():
    with Simulation(RobotConfig()) as sim:
        sim.run_for(0.5)
        by_name = {}
        for name in ("cube", "standing_cylinder"):
            xy = _true_centre(sim, name) * 1000
            by_name[name] = min(sim.scanner.candidates,
                                key=lambda c: np.hypot(c.x_mm - xy[0], c.y_mm - xy[1])).id
        before = {c.id for c in sim.scanner.candidates}
        c = sim.client_id
        # The cube goes (into the fruit box, which the perception masks) and
        # the cylinder moves farther than the match radius: a new candidate.
        fruit = sim.scenario.boxes[0].position_mm
        p.resetBasePositionAndOrientation(sim.objects["cube"].body,
                                          [fruit[0] / 1000, fruit[1] / 1000, 0.04],
                                          [0, 0, 0, 1], physicsClientId=c)
        pos, orn = p.getBasePositionAndOrientation(sim.objects["standing_cylinder"].body,
                                                   physicsClientId=c)
        p.resetBasePositionAndOrientation(sim.objects["standing_cylinder"].body,
                                          [0.15, -0.06, pos[2]], orn, physicsClientId=c)
        sim.rescan()
        after = {c.id: (c.x_mm, c.y_mm) for c in sim.scanner.candidates}
        assert len(after) == len(before) - 1
        new = [i for i, xy in after.items() if np.hypot(xy[0] - 150, xy[1] + 60) < 20]
        assert len(new) == 1 and new[0] not in before, (new, before)
        assert by_name["cube"] not in after


def test_model_of_a_box_top_and_sides():
    # The seen top and two sides of a 40 x 20 x 30 mm box at (0.1, 0.2).
    g = np.linspace(-1, 1, 15)
    top = np.array([[0.1 + 0.02 * a, 0.2 + 0.01 * b, 0.03] for a in g for b in g])
    side = np.array([[0.12, 0.2 + 0.01 * b, 0.03 * (a + 1) / 2] for a in g for b in g])
    m = build_model(np.vstack([top, side]))
    assert np.allclose(m.centre, [0.1, 0.2], atol=0.003)
    assert sorted(np.round(m.size * 1000)) == pytest.approx([20, 40], abs=4)
    assert m.top == pytest.approx(0.03, abs=1e-3)
    inside = m.signed_distance(np.array([[0.1, 0.2, 0.015]]))[0]
    above = m.signed_distance(np.array([[0.1, 0.2, 0.05]]))[0]
    beside = m.signed_distance(np.array([[0.1, 0.24, 0.015]]))[0]
    assert inside < 0 and above == pytest.approx(0.02, abs=2e-3) and beside > 0.02
    # Side poles point outward, top poles up.
    rel = m.poles[:, :2] - m.centre
    side_poles = m.normals[:, 2] == 0
    assert (np.einsum("ij,ij->i", rel[side_poles], m.normals[side_poles, :2]) > 0).all()


def test_reply_with_every_marker_fits_a_datagram(scene):
    from telegrasp.protocol.envelope import MAX_DATAGRAM, Kind, Reply, encode

    st = scene.state()
    gc = scene.grasp_centre() * 1000
    dist = [np.hypot(m.x_mm - gc[0], m.y_mm - gc[1]) for m in st.objects]
    assert dist == sorted(dist)  # nearest first: truncation drops the farthest
    reply = Reply(Kind.DONE, "9f3a0c1d2e4b5a69", 123456, "3fa9c01d", st, "PLAN_FAILED", 123456,
                  "PLAN_FAILED")
    wire = encode(reply, b"0123456789abcdef0123")
    assert len(wire) <= MAX_DATAGRAM
    assert b"obj=" + ",".join(f"{m.id}:{m.u}:{m.v}:{m.x_mm}:{m.y_mm}"
                              for m in st.objects).encode() in wire


def test_the_executor_camera_config_reaches_the_scanner():
    # The runner builds its robot with create_robot: the perception must render
    # from the same (here non-default) camera as the video stream.
    from telegrasp.executor.config import ExecutorConfig
    from telegrasp.executor.robots import create_robot
    from telegrasp.executor.video.config import CameraConfig

    camera = CameraConfig(eye=(0.6, 0.45, 0.7), target=(0.0, 0.05, 0.1), fov_deg=50.0)
    config = ExecutorConfig(camera=camera, video_enabled=False,
                            robot=RobotConfig(realtime=False))
    robot = create_robot(config)
    try:
        seen = robot.call(lambda sim: sim.scanner.camera)  # type: ignore[attr-defined]
    finally:
        robot.close()
    assert seen == camera


def _marker_hits(sim: Simulation, size: tuple[int, int]) -> dict[str, tuple[int, int, bool]]:
    """Per object marker: its stream pixel and whether the stream shows that object there.

    The stream is the video camera's render scaled to ``size``; the object
    under a pixel comes from a segmentation render of the same camera (ground
    truth, for the test only), the marker's object is the one whose true
    centre is nearest the marker's table position.
    """
    cam = sim.scanner.camera
    c = sim.client_id
    rw, rh = cam.render_width, cam.render_height
    view = p.computeViewMatrix(list(cam.eye), list(cam.target), list(cam.up),
                               physicsClientId=c)
    proj = p.computeProjectionMatrixFOV(cam.fov_deg, rw / rh, cam.near_m, cam.far_m,
                                        physicsClientId=c)
    seg = np.asarray(p.getCameraImage(rw, rh, view, proj, renderer=p.ER_TINY_RENDERER,
                                      physicsClientId=c)[4]).reshape(rh, rw)
    truth = {n: _true_centre(sim, n) * 1000 for n in sim.objects}
    out = {}
    for m in sim.state().objects:
        name = min(truth, key=lambda n: np.hypot(*(truth[n] - (m.x_mm, m.y_mm))))
        shown = seg[int(m.v * rh / size[1]), int(m.u * rw / size[0])]
        out[name] = (m.u, m.v, bool(shown == sim.objects[name].body))
    return out


def _assert_markers_on_objects(hits: dict[str, tuple[int, int, bool]],
                               size: tuple[int, int]) -> None:
    assert len(hits) == 9, hits
    assert all(0 <= u < size[0] and 0 <= v < size[1] for u, v, _ in hits.values())
    assert max(u for u, _, _ in hits.values()) > 640  # beyond a 640 x 480 frame
    assert all(hit for _, _, hit in hits.values()), hits


def test_markers_land_on_their_objects_in_a_1280x720_stream():
    # The executor config's stream size reaches the perception through
    # create_robot: marker pixels are in that frame, on their objects.
    from telegrasp.executor.config import ExecutorConfig
    from telegrasp.executor.robots import create_robot
    from telegrasp.executor.video.config import VideoConfig

    config = ExecutorConfig(video=VideoConfig(width=1280, height=720), video_enabled=False,
                            robot=RobotConfig(realtime=False))
    robot = create_robot(config)
    try:
        def look(sim: Simulation) -> dict[str, tuple[int, int, bool]]:
            sim.run_for(0.5)
            return _marker_hits(sim, (1280, 720))

        hits = robot.call(look, timeout_s=30.0)  # type: ignore[attr-defined]
    finally:
        robot.close()
    _assert_markers_on_objects(hits, (1280, 720))


def test_markers_follow_a_wide_camera_render():
    # The camera renders 16:9 (the depth render stays 4:3): marker pixels use
    # the video's own projection.
    from telegrasp.executor.video.config import CameraConfig

    camera = CameraConfig(render_width=640, render_height=360)
    with Simulation(RobotConfig(), camera=camera, stream_size=(1280, 720)) as sim:
        sim.run_for(0.5)
        hits = _marker_hits(sim, (1280, 720))
        assert all(0 <= b.u < 1280 and 0 <= b.v < 720 for b in sim.state().boxes)
    _assert_markers_on_objects(hits, (1280, 720))


def test_markers_off_the_frame_or_beyond_the_mm_field_are_not_produced():
    from pydantic import ValidationError
    from telegrasp.executor.robot.config import PerceptionConfig

    cfg = RobotConfig(workspace_min_mm=(-20000.0, -20000.0, 20.0),
                      workspace_max_mm=(20000.0, 20000.0, 420.0),
                      autonomous={"enabled": False})
    with Simulation(cfg, stream_size=(1280, 720)) as sim:
        assert sim._marker(1, 1279, 719, 0.0, 0.0) is not None
        assert sim._marker(1, 1280, 10, 0.0, 0.0) is None
        assert sim._marker(1, 10, 720, 0.0, 0.0) is None
        assert sim._marker(1, -1, 10, 0.0, 0.0) is None
        far = sim._marker(1, 10, 10, 12345.6, -10000.4)
        assert far is not None and (far.x_mm, far.y_mm) == (9999, -9999)
    with pytest.raises(ValidationError):
        PerceptionConfig(max_candidates=17)
