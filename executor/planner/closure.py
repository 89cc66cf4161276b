"""Force closure by the grasp wrench space (pure numpy/scipy).

Each contact ``i`` at point ``p_i`` with inward unit normal ``n_i`` (the
direction the finger pushes the object) and Coulomb friction ``mu`` may apply
any force in its friction cone, approximated by an ``m``-edge pyramid with
edges ``f_ik = n_i + mu (cos a_k t1 + sin a_k t2)`` (normalised).  The
primitive wrenches are ``w_ik = [f_ik; (p_i - c) x f_ik / L]`` with ``c`` the
object's centre and ``L`` a characteristic length (the object's radius), so
force and torque are in comparable units.  The grasp is in *force closure*
when the origin of wrench space lies strictly inside the convex hull of the
primitive wrenches: then the contacts can resist any external wrench.  The
*epsilon quality* is the distance from the origin to the nearest hull facet
(Ferrari and Canny 1992): the smallest wrench, over all directions, that the
grasp resists with unit contact forces in total (0 when not in closure).

Two single point contacts are never in closure in 3-D (nothing resists a
torque about the line through them); a finger pad touching over an area is
several contacts, which does resist it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, QhullError


@dataclass(frozen=True, slots=True)
class Closure:
    """The result of a force-closure test.

    Attributes
    ----------
    closed : bool
        Origin strictly inside the hull by at least the requested margin.
    quality : float
        Epsilon quality (>= 0; 0 when the origin is outside or the hull is
        degenerate).
    contacts : int
        Number of contacts tested.
    """

    closed: bool
    quality: float
    contacts: int


def _tangents(n: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    a = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(n, t1)


def primitive_wrenches(points: NDArray[np.float64], normals: NDArray[np.float64], mu: float,
                       centre: NDArray[np.float64], length: float, edges: int = 8
                       ) -> NDArray[np.float64]:
    """Primitive wrenches of the contacts' friction pyramids.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        Contact points, m.
    normals : ndarray, shape (n, 3)
        Inward unit normals (into the object).
    mu : float
        Friction coefficient.
    centre : ndarray, shape (3,)
        Torque reference point, m.
    length : float
        Characteristic length dividing the torques, m.
    edges : int
        Pyramid edges per cone.

    Returns
    -------
    ndarray, shape (n * edges, 6)
    """
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    nrm = np.atleast_2d(np.asarray(normals, dtype=float))
    nrm = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    if pts.shape != nrm.shape or pts.shape[1] != 3:
        raise ValueError(f"points {pts.shape} and normals {nrm.shape} must both be (n, 3)")
    if mu < 0 or length <= 0:
        raise ValueError(f"need mu >= 0 and length > 0, got mu={mu}, length={length}")
    t1, t2 = _tangents(nrm)
    out = []
    for k in range(edges):
        a = 2 * np.pi * k / edges
        f = nrm + mu * (np.cos(a) * t1 + np.sin(a) * t2)
        f /= np.linalg.norm(f, axis=1, keepdims=True)
        tau = np.cross(pts - centre, f) / length
        out.append(np.concatenate([f, tau], axis=1))
    return np.concatenate(out, axis=0)


def force_closure(points: NDArray[np.float64], normals: NDArray[np.float64], mu: float,
                  centre: NDArray[np.float64], length: float, min_quality: float = 0.0,
                  edges: int = 8) -> Closure:
    """Test force closure of a set of frictional point contacts.

    Parameters
    ----------
    points, normals : ndarray, shape (n, 3)
        Contact points (m) and inward unit normals.
    mu : float
        Friction coefficient.
    centre : ndarray, shape (3,)
        Torque reference (the object's centre), m.
    length : float
        Characteristic length (the object's radius), m.
    min_quality : float
        The origin must lie at least this deep inside the hull.
    edges : int
        Friction pyramid edges.
    """
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    n = len(pts) if pts.size else 0
    if n == 0:
        return Closure(False, 0.0, 0)
    w = primitive_wrenches(pts, normals, mu, np.asarray(centre, dtype=float), length, edges)
    if np.linalg.matrix_rank(w - w.mean(axis=0), tol=1e-9) < 6:
        return Closure(False, 0.0, n)
    try:
        hull = ConvexHull(w)
    except QhullError:
        return Closure(False, 0.0, n)
    # Facets: normal . x + offset <= 0 inside, unit normals; the origin's
    # depth below facet k is -offset_k.
    depth = -hull.equations[:, -1]
    quality = float(depth.min())
    if quality <= 0:
        return Closure(False, 0.0, n)
    return Closure(quality > min_quality, quality, n)
