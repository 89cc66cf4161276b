"""Depth buffer -> metric depth -> table-frame point cloud (pure numpy).

PyBullet's ``getCameraImage`` returns an OpenGL depth buffer ``d`` in [0, 1]
(non-linear).  With the camera's own view matrix ``V`` and projection matrix
``P`` (the same ones the video camera uses, so pixels match the stream), a
pixel ``(u, v)`` of a ``w x h`` image and its depth ``d`` map to normalised
device coordinates

    x = 2 (u + 0.5) / w - 1,   y = 1 - 2 (v + 0.5) / h,   z = 2 d - 1

and back to the world (table) frame by ``(P V)^-1 [x, y, z, 1]`` followed by
the perspective division.  Metric depth along the optical axis is
``near far / (far - (far - near) d)``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from numpy.typing import NDArray


def gl_matrix(flat: Sequence[float]) -> NDArray[np.float64]:
    """A PyBullet (column-major, 16 floats) matrix as a (4, 4) row-major array."""
    m = np.asarray(flat, dtype=float)
    if m.shape != (16,):
        raise ValueError(f"a GL matrix has 16 entries, got shape {m.shape}")
    return m.reshape(4, 4).T


def linear_depth(buffer: NDArray[np.floating], near: float, far: float) -> NDArray[np.float64]:
    """Metric depth (m) along the optical axis from an OpenGL depth buffer.

    Parameters
    ----------
    buffer : ndarray, shape (h, w)
        Depth buffer values in [0, 1].
    near, far : float
        Clipping planes of the projection, m.
    """
    if not 0 < near < far:
        raise ValueError(f"need 0 < near < far, got near={near}, far={far}")
    d = np.asarray(buffer, dtype=float)
    return near * far / (far - (far - near) * d)


def back_project(buffer: NDArray[np.floating], view: Sequence[float],
                 proj: Sequence[float]) -> NDArray[np.float64]:
    """World-frame point of every pixel of a depth buffer.

    Parameters
    ----------
    buffer : ndarray, shape (h, w)
        OpenGL depth buffer in [0, 1] (row 0 at the top of the image).
    view, proj : sequence of 16 float
        The camera's view and projection matrices as PyBullet returns them.

    Returns
    -------
    ndarray, shape (h, w, 3)
        Points in the world frame, m.  Pixels at the far plane (``d >= 1``,
        nothing hit) come back as NaN.
    """
    d = np.asarray(buffer, dtype=float)
    if d.ndim != 2:
        raise ValueError(f"depth buffer must be 2-D (h, w), got shape {d.shape}")
    h, w = d.shape
    inv = np.linalg.inv(gl_matrix(proj) @ gl_matrix(view))
    u = (np.arange(w) + 0.5) / w * 2 - 1
    v = 1 - (np.arange(h) + 0.5) / h * 2
    uu, vv = np.meshgrid(u, v)
    ndc = np.stack([uu, vv, 2 * d - 1, np.ones_like(d)], axis=-1)  # (h, w, 4)
    world = ndc @ inv.T
    pts = world[..., :3] / world[..., 3:4]
    pts[d >= 1.0 - 1e-7] = np.nan
    return pts


def project(points: NDArray[np.floating], view: Sequence[float], proj: Sequence[float],
            size: tuple[int, int]) -> NDArray[np.float64]:
    """Pixel coordinates of world points in an image of ``size`` = (width, height).

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        World-frame points, m.

    Returns
    -------
    ndarray, shape (n, 2)
        (u, v) in pixels from the top-left corner (pixel centres at +0.5).
    """
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    w, h = size
    homo = np.concatenate([pts, np.ones((len(pts), 1))], axis=1)
    clip = homo @ (gl_matrix(proj) @ gl_matrix(view)).T
    ndc = clip[:, :3] / clip[:, 3:4]
    u = (ndc[:, 0] + 1) / 2 * w
    v = (1 - ndc[:, 1]) / 2 * h
    return np.stack([u, v], axis=1)
