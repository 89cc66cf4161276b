"""The perception's PyBullet shell: render depth from the fixed camera, segment, track.

:class:`Scanner` renders one depth image from the executor's camera pose (the
pose of the video stream, so marker pixels land on the objects the operator
sees), back-projects it to a table-frame point cloud and hands it to the pure
steps of :mod:`telegrasp.executor.perception.segment` and
:mod:`telegrasp.executor.perception.model`.  It reads the robot's own link shapes and
joint state (its kinematic model) to remove the robot from the cloud; it never
looks at the scene's object bodies.  The boxes are the lab's fixed, known
drop sites: their footprints are masked.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import pybullet as p
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from telegrasp.executor.perception.cloud import back_project, project
from telegrasp.executor.perception.model import ObjectModel, build_model
from telegrasp.executor.perception.segment import (
    Shape,
    cluster_image,
    fixture_mask,
    match_ids,
    robot_mask,
)
from telegrasp.executor.robot.config import PerceptionConfig
from telegrasp.executor.video.config import CameraConfig
from telegrasp.shared.scenario import BoxSpec, TableSpec


@dataclass(frozen=True, slots=True)
class Candidate:
    """One object the perception found on the table.

    Attributes
    ----------
    id : int
        Stable number (1..99) an ``[A,G,id]`` names.
    u, v : int
        Pixel of its centre in the video stream's frame.
    x_mm, y_mm : float
        Footprint centre in the table frame, mm.
    points : ndarray, shape (n, 3)
        The object's seen points, world, m.
    model : ObjectModel
        The completed model with its point poles.
    """

    id: int
    u: int
    v: int
    x_mm: float
    y_mm: float
    points: NDArray[np.float64] = field(repr=False)
    model: ObjectModel = field(repr=False)


@dataclass(frozen=True, slots=True)
class ScanReport:
    """What one scan cost and saw (logs, benchmark)."""

    render_ms: float
    total_ms: float
    points: int
    robot_points: int
    fixture_points: int
    clusters: int


_GEOM = {p.GEOM_BOX: "box", p.GEOM_CYLINDER: "cylinder", p.GEOM_SPHERE: "sphere",
         p.GEOM_CAPSULE: "cylinder"}


def _pose(pos: Sequence[float], orn: Sequence[float]) -> NDArray[np.float64]:
    m = np.eye(4)
    m[:3, :3] = np.asarray(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
    m[:3, 3] = pos
    return m


class Scanner:
    """Depth-camera perception of the objects on the table.

    Parameters
    ----------
    client : int
        PyBullet client of the live scene.
    robot : int
        The robot's body id (its link shapes and joint state filter the cloud).
    camera : CameraConfig
        The video camera's pose and optics.
    table : TableSpec
        The table (its top is z = 0).
    boxes : sequence of BoxSpec
        Known fixtures whose footprint is masked.
    config : PerceptionConfig
        Resolution, thresholds and margins.
    stream_size : (int, int)
        (width, height) of the video stream the marker pixels refer to.  The
        stream is the camera's render (``camera.render_width`` x
        ``render_height``) scaled to this size, so pixels are projected with
        the render's aspect ratio and scaled to the stream.
    hardware : bool
        Render with the EGL plugin (loaded on ``client``), else TinyRenderer.
    """

    def __init__(self, client: int, robot: int, camera: CameraConfig, table: TableSpec,
                 boxes: Sequence[BoxSpec], config: PerceptionConfig,
                 stream_size: tuple[int, int] = (640, 480), hardware: bool = False) -> None:
        self.client, self.robot, self.config = client, robot, config
        self.camera = camera
        self.stream_size = stream_size
        w, h = config.width, config.height
        self._view = p.computeViewMatrix(list(camera.eye), list(camera.target),
                                         list(camera.up), physicsClientId=client)
        self._proj = p.computeProjectionMatrixFOV(camera.fov_deg, w / h, camera.near_m,
                                                  camera.far_m, physicsClientId=client)
        # The video's own projection: its render's aspect may differ from the
        # depth render's, and the stream frame is that render scaled.
        self._stream_proj = p.computeProjectionMatrixFOV(
            camera.fov_deg, camera.render_width / camera.render_height, camera.near_m,
            camera.far_m, physicsClientId=client)
        self._renderer = p.ER_BULLET_HARDWARE_OPENGL if hardware else p.ER_TINY_RENDERER
        self._fixtures = [(b.position_mm[0] / 1000, b.position_mm[1] / 1000,
                           b.size_mm[0] / 1000, b.size_mm[1] / 1000) for b in boxes]
        self._table_half = (table.size_mm[0] / 2000, table.size_mm[1] / 2000)
        # The robot's visual shapes (what the camera sees), per link, in link frames.
        self._shapes: list[tuple[int, str, tuple[float, ...], NDArray[np.float64]]] = []
        for vs in p.getVisualShapeData(robot, physicsClientId=client):
            kind = _GEOM.get(vs[2])
            if kind is None:
                raise ValueError(f"robot link {vs[1]} has a visual shape of type {vs[2]} "
                                 "the self-filter cannot model")
            dims = tuple(float(d) for d in vs[3])
            if kind == "box":
                dims = dims[:3]
            elif kind == "cylinder":
                dims = dims[:2]
            else:
                dims = (dims[0],)
            self._shapes.append((vs[1], kind, dims, _pose(vs[5], vs[6])))
        self.candidates: list[Candidate] = []
        self.last_report: ScanReport | None = None
        # ids and footprint centres (m) the next scan matches instead of the
        # candidates' (an earlier run's, restored from a state file)
        self._seed: dict[int, NDArray[np.float64]] | None = None

    def robot_shapes(self, extra: Sequence[Shape] = ()) -> list[Shape]:
        """The robot's shapes placed at its current joint state (plus ``extra``)."""
        out = list(extra)
        links = sorted({s[0] for s in self._shapes if s[0] >= 0})
        states = dict(zip(links, p.getLinkStates(self.robot, links, computeForwardKinematics=True,
                                                  physicsClientId=self.client), strict=True))
        # The base's pose is its centre of mass frame; its shapes are placed
        # relative to the URDF link frame.
        com = _pose(*p.getBasePositionAndOrientation(self.robot, physicsClientId=self.client))
        info = p.getDynamicsInfo(self.robot, -1, physicsClientId=self.client)
        base = com @ np.linalg.inv(_pose(info[3], info[4]))
        for link, kind, dims, local in self._shapes:
            frame = base if link < 0 else _pose(states[link][4], states[link][5])
            out.append(Shape(kind, dims, frame @ local))  # type: ignore[arg-type]
        return out

    def render_points(self) -> tuple[NDArray[np.float64], float]:
        """One depth render back-projected: points (h, w, 3) world m, and render ms."""
        w, h = self.config.width, self.config.height
        t0 = time.perf_counter()
        img = p.getCameraImage(w, h, self._view, self._proj, renderer=self._renderer,
                               flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=self.client)
        render_ms = (time.perf_counter() - t0) * 1000
        depth = np.asarray(img[3], dtype=float).reshape(h, w)
        return back_project(depth, self._view, self._proj), render_ms

    def scan(self, extra_shapes: Sequence[Shape] = ()) -> list[Candidate]:
        """Render, segment and track; returns (and keeps) the candidate list.

        Parameters
        ----------
        extra_shapes : sequence of Shape
            Further parts of the robot's own that the camera sees (the laser
            dot), removed like its links.
        """
        cfg = self.config
        t0 = time.perf_counter()
        grid_pts, render_ms = self.render_points()
        h, w = grid_pts.shape[:2]
        pts = grid_pts.reshape(-1, 3)
        valid: NDArray[np.bool_] = np.asarray(np.isfinite(pts).all(axis=1))
        pts_safe = np.where(valid[:, None], pts, 0.0)
        tx, ty = self._table_half
        above = (valid & (pts_safe[:, 2] > cfg.table_clearance_mm / 1000)
                 & (np.abs(pts_safe[:, 0]) <= tx) & (np.abs(pts_safe[:, 1]) <= ty))
        sel = np.flatnonzero(above)
        own = np.zeros(len(pts), dtype=bool)
        own[sel] = robot_mask(pts_safe[sel], self.robot_shapes(extra_shapes),
                              cfg.robot_margin_mm / 1000)
        fixed = np.zeros(len(pts), dtype=bool)
        fixed[sel] = fixture_mask(pts_safe[sel], self._fixtures, cfg.fixture_margin_mm / 1000)
        fixed &= ~own
        mask = above & ~own & ~fixed
        # A pixel's footprint on a surface facing the camera: range x pixel angle.
        rng = np.linalg.norm(pts_safe - np.asarray(self.camera.eye), axis=1)
        pixel = np.deg2rad(self.camera.fov_deg) / h
        gap = np.maximum(cfg.gap_factor * rng * pixel, cfg.min_gap_mm / 1000)
        clusters = cluster_image(pts_safe.reshape(h, w, 3), mask.reshape(h, w),
                                 gap.reshape(h, w), cfg.min_points)
        clusters = self._attach_floating(clusters, pts_safe, cfg.max_base_height_mm / 1000,
                                         cfg.attach_gap_mm / 1000)
        found: list[tuple[NDArray[np.float64], ObjectModel]] = []
        occluded = self._occlusion(clusters, rng, gap, valid, (h, w))
        for idx, hidden in zip(clusters, occluded, strict=True):
            cloud = pts_safe[idx]
            if cloud[:, 2].max() < cfg.min_height_mm / 1000:
                continue
            found.append((cloud, build_model(cloud, cell=cfg.model_cell_mm / 1000,
                                             pole_spacing=cfg.pole_spacing_mm / 1000,
                                             occluded=hidden > cfg.occluded_fraction)))
        found.sort(key=lambda f: (f[1].centre[0], f[1].centre[1]))
        found = found[:cfg.max_candidates]
        previous = {c.id: np.array([c.x_mm, c.y_mm]) / 1000 for c in self.candidates}
        if self._seed is not None:
            previous, self._seed = self._seed, None
        ids = match_ids(previous, [m.centre for _, m in found], cfg.match_radius_mm / 1000)
        out = []
        for cid, (cloud, model) in zip(ids, found, strict=True):
            centre3 = np.array([[model.centre[0], model.centre[1], model.top / 2]])
            u, v = project(centre3, self._view, self._stream_proj, self.stream_size)[0]
            out.append(Candidate(cid, int(round(u)), int(round(v)),
                                 float(model.centre[0] * 1000), float(model.centre[1] * 1000),
                                 cloud, model))
        out.sort(key=lambda c: c.id)
        self.candidates = out
        self.last_report = ScanReport(render_ms, (time.perf_counter() - t0) * 1000,
                                      int(above.sum()), int(own.sum()), int(fixed.sum()),
                                      len(clusters))
        return out

    @staticmethod
    def _attach_floating(clusters: list[NDArray[np.int64]], pts: NDArray[np.float64],
                         base_height: float, attach_gap: float) -> list[NDArray[np.int64]]:
        """Clusters that do not reach down to the table, joined to the one they belong to.

        A surface seen over a depth jump of the same object (the inner wall of
        a cup behind its rim) forms its own cluster that floats.  It is part of
        the grounded cluster whose top-down outline it touches (within
        ``attach_gap``, m) and whose height range it lies in (its lowest point
        not above the grounded cluster's top).  A floating cluster that
        belongs to none is not on the table (an object in the hand): dropped.
        """
        grounded = [c for c in clusters if pts[c, 2].min() <= base_height]
        trees = [cKDTree(pts[c, :2]) for c in grounded]
        tops = [float(pts[c, 2].max()) for c in grounded]
        extra: list[list[NDArray[np.int64]]] = [[] for _ in grounded]
        for c in clusters:
            if pts[c, 2].min() <= base_height or not trees:
                continue
            low = float(pts[c, 2].min())
            dist = [float(t.query(pts[c, :2], k=1)[0].min()) if low <= top + attach_gap
                    else np.inf for t, top in zip(trees, tops, strict=True)]
            k = int(np.argmin(dist))
            if dist[k] <= attach_gap:
                extra[k].append(c)
        return [np.concatenate([g, *e]) if e else g for g, e in zip(grounded, extra, strict=True)]

    @staticmethod
    def _occlusion(clusters: list[NDArray[np.int64]], rng: NDArray[np.float64],
                   gap: NDArray[np.float64], valid: NDArray[np.bool_],
                   shape: tuple[int, int]) -> list[float]:
        """Per cluster: the fraction of its outline pixels next to a nearer surface."""
        h, w = shape
        label = np.full(h * w, -1)
        for k, idx in enumerate(clusters):
            label[idx] = k
        label2 = label.reshape(h, w)
        rng2 = np.where(valid, rng, np.inf).reshape(h, w)
        gap2 = gap.reshape(h, w)
        out = []
        for k, idx in enumerate(clusters):
            i, j = np.divmod(idx, w)
            outline = np.zeros(len(idx), dtype=bool)
            hidden = np.zeros(len(idx), dtype=bool)
            for di, dj in ((0, 1), (0, -1), (1, 0), (-1, 0)):
                ni, nj = np.clip(i + di, 0, h - 1), np.clip(j + dj, 0, w - 1)
                other = label2[ni, nj] != k
                outline |= other
                hidden |= other & (rng2[ni, nj] < rng2[i, j] - 2 * gap2[i, j])
            out.append(float(hidden.sum() / max(outline.sum(), 1)))
        return out

    def seed_ids(self, previous: dict[int, tuple[float, float]]) -> None:
        """Make the next scan keep these ids: candidate id -> footprint centre (x, y) mm
        (the last candidates of an earlier run of this world)."""
        self._seed = {cid: np.asarray(xy, dtype=float) / 1000 for cid, xy in previous.items()}

    def candidate(self, cid: int) -> Candidate | None:
        """The current candidate numbered ``cid``, if any."""
        for c in self.candidates:
            if c.id == cid:
                return c
        return None

    def project_table_point(self, xyz: Sequence[float]) -> tuple[int, int]:
        """Stream pixel (u, v) of a world point, m."""
        u, v = project(np.asarray([xyz], dtype=float), self._view, self._stream_proj,
                       self.stream_size)[0]
        return int(round(u)), int(round(v))
