"""Geometric segmentation of a table-frame point cloud (pure numpy/scipy).

Steps, each a function here:

1. :func:`robot_mask` -- the robot's own points, from its kinematic model: a
   point inside any of the robot's link shapes (boxes, cylinders, spheres at
   the current joint state, inflated by a margin) is the robot.
2. :func:`fixture_mask` -- points over the footprint of a known fixture (the
   lab's boxes: fixed drop sites whose positions are part of the set-up).
3. :func:`cluster_image` -- the remaining points above the table plane are
   clustered on the depth image's pixel grid: neighbouring pixels whose points
   are closer than a gap belong together (Euclidean clustering; a depth jump
   separates two objects even where their outlines touch in the image).
4. :func:`match_ids` -- stable ids: a new cluster takes the id of the nearest
   previous centroid within a radius, else the smallest free id.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


@dataclass(frozen=True, slots=True)
class Shape:
    """One primitive of the robot's model, placed in the world.

    Attributes
    ----------
    kind : {"box", "cylinder", "sphere"}
    dims : tuple of float
        Box: full x, y, z extents; cylinder: (length along local z, radius);
        sphere: (radius,).  m.
    pose : ndarray, shape (4, 4)
        Shape frame -> world transform.
    """

    kind: Literal["box", "cylinder", "sphere"]
    dims: tuple[float, ...]
    pose: NDArray[np.float64]


def robot_mask(points: NDArray[np.float64], shapes: Sequence[Shape],
               margin: float) -> NDArray[np.bool_]:
    """Which points lie inside any robot shape inflated by ``margin`` (m).

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        World points, m.

    Returns
    -------
    ndarray of bool, shape (n,)
    """
    pts = np.asarray(points, dtype=float)
    inside = np.zeros(len(pts), dtype=bool)
    for s in shapes:
        rot, pos = s.pose[:3, :3], s.pose[:3, 3]
        local = (pts - pos) @ rot  # rows: rot.T @ (p - pos)
        if s.kind == "box":
            half = np.asarray(s.dims) / 2 + margin
            hit = np.all(np.abs(local) <= half, axis=1)
        elif s.kind == "cylinder":
            length, radius = s.dims[:2]
            hit = ((np.abs(local[:, 2]) <= length / 2 + margin)
                   & (np.hypot(local[:, 0], local[:, 1]) <= radius + margin))
        elif s.kind == "sphere":
            hit = np.linalg.norm(local, axis=1) <= s.dims[0] + margin
        else:
            raise ValueError(f"unknown shape kind {s.kind!r}")
        inside |= hit
    return inside


def fixture_mask(points: NDArray[np.float64],
                 rects: Sequence[tuple[float, float, float, float]],
                 margin: float) -> NDArray[np.bool_]:
    """Which points lie over an axis-aligned fixture footprint.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        World points, m.
    rects : sequence of (cx, cy, sx, sy)
        Footprint centre and full size of each fixture, m.
    margin : float
        Added to every side, m.
    """
    pts = np.asarray(points, dtype=float)
    out = np.zeros(len(pts), dtype=bool)
    for cx, cy, sx, sy in rects:
        out |= ((np.abs(pts[:, 0] - cx) <= sx / 2 + margin)
                & (np.abs(pts[:, 1] - cy) <= sy / 2 + margin))
    return out


def cluster_image(points: NDArray[np.float64], mask: NDArray[np.bool_],
                  max_gap: NDArray[np.float64] | float, min_points: int
                  ) -> list[NDArray[np.int64]]:
    """Euclidean clustering on the depth image's pixel grid.

    Two 8-neighbouring pixels of ``mask`` belong to the same object when their
    points are less than ``max_gap`` apart in space: a depth discontinuity
    (one object in front of another, or a gap between two objects) cuts the
    link.  Connected components of that graph are the clusters.

    Parameters
    ----------
    points : ndarray, shape (h, w, 3)
        Back-projected pixels, m.
    mask : ndarray of bool, shape (h, w)
        Pixels that may belong to objects.
    max_gap : float or ndarray, shape (h, w)
        Largest neighbour distance within one object, m (per pixel: the
        pixel's footprint grows with its range).
    min_points : int
        Smaller clusters are dropped (specks).

    Returns
    -------
    list of ndarray of int
        For each cluster, flat pixel indices (into ``h * w``), largest first.
    """
    h, w = mask.shape
    flat = points.reshape(-1, 3)
    gap = np.broadcast_to(np.asarray(max_gap, dtype=float), (h, w)).ravel()
    idx = np.arange(h * w).reshape(h, w)
    rows: list[NDArray[np.int64]] = []
    cols: list[NDArray[np.int64]] = []
    for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
        j0, j1 = max(0, -dj), w - max(0, dj)
        a = idx[0:h - di, j0:j1]
        b = idx[di:h, j0 + dj:j1 + dj]
        a, b = a.ravel(), b.ravel()
        ok = mask.ravel()[a] & mask.ravel()[b]
        a, b = a[ok], b[ok]
        near = np.linalg.norm(flat[a] - flat[b], axis=1) < np.minimum(gap[a], gap[b])
        rows.append(a[near])
        cols.append(b[near])
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r)), (r, c)), shape=(h * w, h * w))
    _, labels = connected_components(graph, directed=False)
    sel = np.flatnonzero(mask.ravel())
    lab = labels[sel]
    order = np.argsort(lab, kind="stable")
    lab, sel = lab[order], sel[order]
    cuts = np.flatnonzero(np.diff(lab)) + 1
    groups = [g for g in np.split(sel, cuts) if len(g) >= min_points]
    groups.sort(key=len, reverse=True)
    return groups


def match_ids(previous: dict[int, NDArray[np.float64]], centroids: Sequence[NDArray[np.float64]],
              radius: float, max_id: int = 99) -> list[int]:
    """Ids for new centroids that keep the ids of the previous scan.

    Pairs are taken greedily, nearest first, within ``radius``; the rest get
    the smallest ids that no previous candidate held (kept now or not): the
    id of an object that went away (grasped, hidden) is not given to another
    object in the very next scan, so a command naming it from the last
    reply cannot reach a different object.  Only when those run out are the
    ids of unmatched previous candidates reused (smallest first).  An object
    hidden for one scan keeps its number free only while it is gone; a
    re-appearing object gets a new number if its old one was taken.

    Parameters
    ----------
    previous : dict id -> ndarray (2,)
        Last scan's ids and centroids, m.
    centroids : sequence of ndarray (2,)
        This scan's centroids, m.
    radius : float
        Largest centroid move that keeps an id, m.
    max_id : int
        Highest id (the protocol's 99).

    Returns
    -------
    list of int
        One id per centroid, in order.
    """
    ids: list[int | None] = [None] * len(centroids)
    pairs = sorted(
        (float(np.linalg.norm(np.asarray(c) - pc)), i, pid)
        for i, c in enumerate(centroids) for pid, pc in previous.items())
    used_prev: set[int] = set()
    for dist, i, pid in pairs:
        if dist > radius:
            break
        if ids[i] is None and pid not in used_prev:
            ids[i] = pid
            used_prev.add(pid)
    held = set(previous) | used_prev
    fresh = (i for i in range(1, max_id + 1) if i not in held)
    retired = (i for i in sorted(set(previous) - used_prev) if i <= max_id)
    out: list[int] = []
    for got in ids:
        if got is None:
            got = next(fresh, None)
            if got is None:
                got = next(retired, None)
            if got is None:
                raise ValueError(f"more than {max_id} candidates")
        out.append(got)
    return out
