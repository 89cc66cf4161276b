"""An object model from one view: a completed height field and its point poles.

A single fixed camera above and in front of the table sees the top and the
camera-facing sides of an object, not its back or its underside.  The model
makes two stated assumptions to complete it:

1. *Extrusion to the table*: an object occupies every point below its seen
   top surface down to the table, ``{(x, y, z): (x, y) in F, 0 <= z <= h(x, y)}``
   with footprint ``F`` and height ``h`` on a top-down grid.  Overhangs (a
   sphere's lower half, the gap under a mug's handle) are filled in, so the
   model contains the real object: a hand that does not enter the model does
   not enter the object.
2. *Point symmetry of the footprint*: the footprint is completed by its
   reflection through its centre (cells hidden behind the object or behind
   an occluder are filled from their mirror cells).  The centre is that of
   the seen footprint's minimum-area rectangle, or, when the perception saw
   the object partly hidden behind something nearer the camera, the centre
   of its top layer (which a camera looking down sees over the occluder).

The model's surface is sampled with *object point poles* (Reichert et al.
2015, appendix): on the side wall every ``pole_spacing`` along the
footprint's outer contour and every ``pole_spacing`` in height, with the
contour's outward normal; on the top at the cell centres, normal +z.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import ConvexHull


@dataclass(frozen=True, slots=True)
class ObjectModel:
    """A perceived object: completed height field, poles and summary numbers.

    Attributes
    ----------
    origin : ndarray (2,)
        World x, y of the grid's corner, m.
    cell : float
        Grid cell size, m.
    footprint : ndarray of bool, shape (nx, ny)
        Cells the object covers (completed).
    height : ndarray, shape (nx, ny)
        Top height of each footprint cell above the table, m (0 outside).
    centre : ndarray (2,)
        Footprint centre (minimum-area rectangle), world x, y, m.
    size : ndarray (2,)
        Extent along the major and the minor axis, m.
    minor_yaw : float
        Direction of the minor axis in the table plane, rad in (-pi/2, pi/2].
    poles : ndarray, shape (n, 3)
        Object point poles, world, m.
    normals : ndarray, shape (n, 3)
        Outward unit normals of the poles.
    hull : ndarray, shape (m, 3)
        Vertices of the model's convex hull, world, m.
    """

    origin: NDArray[np.float64]
    cell: float
    footprint: NDArray[np.bool_]
    height: NDArray[np.float64]
    centre: NDArray[np.float64]
    size: NDArray[np.float64]
    minor_yaw: float
    poles: NDArray[np.float64]
    normals: NDArray[np.float64]
    hull: NDArray[np.float64]
    _inside_xy: NDArray[np.float64]
    _outside_xy: NDArray[np.float64]

    @property
    def top(self) -> float:
        """Highest point of the model above the table, m."""
        return float(self.height.max())

    def signed_distance(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """Approximate signed distance of world points to the model surface, m.

        Negative inside (the penetration depth: the shortest way out through
        the side, the top or the table), positive outside (the horizontal
        distance to the footprint, or the height above the top over it).
        Exact to within a cell on the grid; far outside the grid the value is
        a lower bound.

        Parameters
        ----------
        points : ndarray, shape (n, 3)
        """
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        ij = np.floor((pts[:, :2] - self.origin) / self.cell).astype(int)
        nx, ny = self.footprint.shape
        inside_grid = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
        out = np.full(len(pts), 1.0)
        g = np.flatnonzero(inside_grid)
        i, j = ij[g, 0], ij[g, 1]
        z = pts[g, 2]
        foot = self.footprint[i, j]
        h = self.height[i, j]
        d_out = self._outside_xy[i, j]
        d_in = self._inside_xy[i, j]
        below = foot & (z < h)
        res = np.where(foot, z - h, np.maximum(d_out, z - self.top))
        res = np.where(below, -np.minimum(np.minimum(d_in, h - z), np.maximum(z, 0.0)), res)
        out[g] = res
        # Off the grid: at least the distance to the grid's edge.
        off = np.flatnonzero(~inside_grid)
        if len(off):
            lo = self.origin
            hi = self.origin + np.array([nx, ny]) * self.cell
            gap = np.maximum(np.maximum(lo - pts[off, :2], pts[off, :2] - hi), 0.0)
            out[off] = np.linalg.norm(gap, axis=1)
        return out


def _min_area_rect(xy: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                                     float]:
    """Centre (2,), (major, minor) size (2,) and minor-axis yaw of points (n, 2)."""
    (cx, cy), (w, h), angle = cv2.minAreaRect(xy.astype(np.float32))
    a = np.deg2rad(angle)
    # cv2: side w lies along angle, side h perpendicular to it.
    if w >= h:
        major, minor, minor_yaw = w, h, a + np.pi / 2
    else:
        major, minor, minor_yaw = h, w, a
    minor_yaw = float((minor_yaw + np.pi / 2) % np.pi - np.pi / 2)
    if minor_yaw <= -np.pi / 2 + 1e-9:
        minor_yaw += np.pi
    return np.array([cx, cy]), np.array([major, minor]), minor_yaw


def build_model(points: NDArray[np.float64], cell: float = 0.003, pole_spacing: float = 0.006,
                pad: float = 0.04, occluded: bool = False, top_layer: float = 0.012
                ) -> ObjectModel:
    """Complete one object's visible points into an :class:`ObjectModel`.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        The object's points above the table, world frame, m (n >= 3).
    cell : float
        Grid cell, m.
    pole_spacing : float
        Distance between neighbouring object poles, m.
    pad : float
        Free margin around the footprint on the grid, m.
    occluded : bool
        Part of the object is hidden behind something nearer the camera.
        Then the footprint is mirrored through the centre of its top layer
        (the points within ``top_layer`` of the highest one, which a camera
        looking down sees over an occluder), not through the centre of the
        seen footprint, which the occlusion has moved.
    top_layer : float
        Depth of that top layer, m.
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
        raise ValueError(f"need at least 3 points of shape (n, 3), got {pts.shape}")
    lo = pts[:, :2].min(axis=0) - pad
    hi = pts[:, :2].max(axis=0) + pad
    # Room for the mirrored footprint: the mirror of the seen part can reach
    # as far beyond the centre as the seen part does.
    span = hi - lo
    lo, hi = lo - span / 2, hi + span / 2
    shape = tuple(np.ceil((hi - lo) / cell).astype(int))
    ij = np.floor((pts[:, :2] - lo) / cell).astype(int)
    height = np.zeros(shape)
    np.maximum.at(height, (ij[:, 0], ij[:, 1]), np.maximum(pts[:, 2], 1e-4))
    seen = height > 0
    foot = ndimage.binary_fill_holes(ndimage.binary_closing(seen, np.ones((3, 3))) | seen)
    # Point-symmetric completion through the minimum-area rectangle's centre.
    cells = np.argwhere(foot)
    if occluded:
        top = pts[pts[:, 2] >= pts[:, 2].max() - top_layer]
        centre = (top[:, :2].min(axis=0) + top[:, :2].max(axis=0)) / 2
    else:
        centre, _, _ = _min_area_rect((cells + 0.5) * cell + lo)
    c_ij = (centre - lo) / cell - 0.5
    mirror = np.rint(2 * c_ij - cells).astype(int)
    ok = ((mirror[:, 0] >= 0) & (mirror[:, 0] < shape[0])
          & (mirror[:, 1] >= 0) & (mirror[:, 1] < shape[1]))
    known = ndimage.maximum_filter(height, size=5)
    filled = height.copy()
    empty = filled == 0
    filled[empty & foot] = known[empty & foot]
    mi, mj = mirror[ok, 0], mirror[ok, 1]
    src = filled[cells[ok, 0], cells[ok, 1]]
    add = ~foot[mi, mj]
    foot[mi[add], mj[add]] = True
    filled[mi[add], mj[add]] = src[add]
    foot = ndimage.binary_fill_holes(ndimage.binary_closing(foot, np.ones((3, 3))) | foot)
    still = foot & (filled == 0)
    filled[still] = ndimage.maximum_filter(filled, size=5)[still]
    filled[~foot] = 0.0
    cells = np.argwhere(foot)
    centre, size, minor_yaw = _min_area_rect((cells + 0.5) * cell + lo)
    size = size + cell  # cell centres understate the extent by a cell
    inside_xy = ndimage.distance_transform_edt(foot) * cell
    outside_xy = ndimage.distance_transform_edt(~foot) * cell
    poles, normals, hull_pts = _sample_poles(foot, filled, lo, cell, pole_spacing)
    hull = hull_pts[ConvexHull(hull_pts).vertices]
    return ObjectModel(lo, cell, foot, filled, centre, size, minor_yaw, poles, normals, hull,
                       inside_xy, outside_xy)


def _sample_poles(foot: NDArray[np.bool_], height: NDArray[np.float64], lo: NDArray[np.float64],
                  cell: float, spacing: float
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Side and top poles of the height field, and points spanning its hull."""
    contours, _ = cv2.findContours(foot.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_NONE)
    poles: list[NDArray[np.float64]] = []
    normals: list[NDArray[np.float64]] = []
    hull: list[NDArray[np.float64]] = []
    local_top = ndimage.maximum_filter(height, size=3)
    step = max(1, int(round(spacing / cell)))
    for cnt in contours:
        # cv2 works in (column, row) = (j, i).
        ij = cnt[:, 0, ::-1].astype(float)
        n = len(ij)
        if n < 3:
            continue
        xy = (ij + 0.5) * cell + lo
        tangent = np.roll(xy, -2, axis=0) - np.roll(xy, 2, axis=0)
        normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        # Orient outward: half a cell outward must leave the footprint.
        probe = np.floor((xy + normal * 1.5 * cell - lo) / cell).astype(int)
        probe = np.clip(probe, 0, np.array(foot.shape) - 1)
        inward = foot[probe[:, 0], probe[:, 1]]
        if inward.mean() > 0.5:
            normal = -normal
        # The contour runs through boundary cell centres; the surface is half
        # a cell further out.
        xy = xy + normal * cell / 2
        for k in range(0, n, step):
            h = local_top[int(ij[k, 0]), int(ij[k, 1])]
            hull.append(np.array([xy[k, 0], xy[k, 1], 0.0]))
            hull.append(np.array([xy[k, 0], xy[k, 1], h]))
            for z in np.arange(min(0.004, h / 2), h - 0.002, spacing):
                poles.append(np.array([xy[k, 0], xy[k, 1], z]))
                normals.append(np.array([normal[k, 0], normal[k, 1], 0.0]))
    cells = np.argwhere(foot)
    keep = (cells[:, 0] % step == 0) & (cells[:, 1] % step == 0)
    for i, j in cells[keep]:
        x, y = (np.array([i, j]) + 0.5) * cell + lo
        poles.append(np.array([x, y, height[i, j]]))
        normals.append(np.array([0.0, 0.0, 1.0]))
    for i, j in cells:
        x, y = (np.array([i, j]) + 0.5) * cell + lo
        hull.append(np.array([x, y, height[i, j]]))
    return np.array(poles), np.array(normals), np.array(hull)
