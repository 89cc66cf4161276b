"""The planning twin: a kinematic copy of the robot in its own PyBullet client.

The planner moves this copy with ``resetJointState`` (no physics steps), so
the real robot does not move while a grasp is planned.  The twin's scene
holds only what the robot knows: the table, the lab's fixed boxes and the
perceived objects' convex hulls; collision checks are ``getClosestPoints``
against those.  Manipulator point poles are sampled on the inner (closing)
faces of the phalanges and the underside of the palm, in link frames, from
the hand's link geometry (``telegrasp.executor.robot.urdf``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pybullet as p
from numpy.typing import NDArray
from telegrasp.executor.perception.model import ObjectModel
from telegrasp.executor.robot.urdf import (
    ARM_JOINTS,
    FINGERS,
    FLEX_NAMES,
    PAD_THICKNESS,
    PAD_WIDTH,
    PALM_SIZE,
    PHALANX_LENGTH,
    write_models,
)
from telegrasp.shared.scenario import BoxSpec, TableSpec


@dataclass(frozen=True, slots=True)
class PoleSet:
    """Manipulator poles in link frames.

    Attributes
    ----------
    links : ndarray of int, shape (n,)
        Link index carrying each pole.
    local : ndarray, shape (n, 3)
        Pole position in its link frame, m.
    normal : ndarray, shape (n, 3)
        Outward unit normal of the surface (the side facing the object), link frame.
    """

    links: NDArray[np.int64]
    local: NDArray[np.float64]
    normal: NDArray[np.float64]


def _quat_rot(q: Sequence[float]) -> NDArray[np.float64]:
    return np.asarray(p.getMatrixFromQuaternion(q)).reshape(3, 3)


class PlanningTwin:
    """A kinematic robot copy and the known scene in a separate DIRECT client.

    Parameters
    ----------
    base_mm : (float, float, float)
        Arm base position, table frame, mm.
    table : TableSpec
    boxes : sequence of BoxSpec
        The boxes (fixed, known) with the same geometry as the live scene.
    """

    def __init__(self, base_mm: Sequence[float], table: TableSpec,
                 boxes: Sequence[BoxSpec]) -> None:
        self.cid = p.connect(p.DIRECT)
        try:
            self._build(base_mm, table, boxes)
        except BaseException:
            self.close()
            raise

    def _build(self, base_mm: Sequence[float], table: TableSpec,
               boxes: Sequence[BoxSpec]) -> None:
        c = self.cid
        models = write_models()
        self.robot = p.loadURDF(str(models.robot), basePosition=[v / 1000 for v in base_mm],
                                useFixedBase=True, physicsClientId=c)
        names: dict[str, int] = {}
        links: dict[str, int] = {}
        for i in range(p.getNumJoints(self.robot, physicsClientId=c)):
            info = p.getJointInfo(self.robot, i, physicsClientId=c)
            names[info[1].decode()] = i
            links[info[12].decode()] = i
        self.movable = [i for i in range(p.getNumJoints(self.robot, physicsClientId=c))
                        if p.getJointInfo(self.robot, i, physicsClientId=c)[2] != p.JOINT_FIXED]
        self.arm = [names[j.name] for j in ARM_JOINTS]
        self.spread = {"f1": names["f1_spread_joint"], "f2": names["f2_spread_joint"]}
        self.flex = {f: [names[f"{f}_{k}_joint"] for k in FLEX_NAMES] for f in FINGERS}
        self.grasp_link = links["grasp_centre"]
        self.palm_link = links["palm"]
        self.lower = np.array([p.getJointInfo(self.robot, j, physicsClientId=c)[8]
                               for j in self.movable])
        self.upper = np.array([p.getJointInfo(self.robot, j, physicsClientId=c)[9]
                               for j in self.movable])
        self.col = {j: k for k, j in enumerate(self.movable)}
        #: Joint groups a rejected step may revert separately.
        self.groups: dict[str, list[int]] = {
            "arm": [self.col[j] for j in self.arm],
            "f1": [self.col[self.spread["f1"]]] + [self.col[j] for j in self.flex["f1"]],
            "f2": [self.col[self.spread["f2"]]] + [self.col[j] for j in self.flex["f2"]],
            "thumb": [self.col[j] for j in self.flex["thumb"]],
        }
        self.link_group = {links["palm"]: "arm", links["grasp_centre"]: "arm"}
        for i in range(self.palm_link):
            self.link_group[i] = "arm"
        for f in FINGERS:
            for k in FLEX_NAMES:
                self.link_group[links[f"{f}_{k}"]] = f
        for f in ("f1", "f2"):
            self.link_group[links[f"{f}_knuckle"]] = f
        self.distal = [links[f"{f}_distal"] for f in FINGERS]
        self.poles = self._sample_poles(links)
        half = [table.size_mm[0] / 2000, table.size_mm[1] / 2000, table.thickness_mm / 2000]
        self.table = p.createMultiBody(
            0, p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c),
            basePosition=[0, 0, -half[2]], physicsClientId=c)
        self.fixtures = [self._make_box(b) for b in boxes]
        self.objects: list[int] = []

    def _make_box(self, box: BoxSpec) -> int:
        c = self.cid
        sx, sy, h = (v / 1000 for v in box.size_mm)
        w = box.wall_mm / 1000
        parts = [
            ([sx / 2, sy / 2, w / 2], [0, 0, w / 2]),
            ([w / 2, sy / 2, h / 2], [sx / 2 - w / 2, 0, h / 2]),
            ([w / 2, sy / 2, h / 2], [-sx / 2 + w / 2, 0, h / 2]),
            ([sx / 2, w / 2, h / 2], [0, sy / 2 - w / 2, h / 2]),
            ([sx / 2, w / 2, h / 2], [0, -sy / 2 + w / 2, h / 2]),
        ]
        col = p.createCollisionShapeArray(
            [p.GEOM_BOX] * len(parts), halfExtents=[e for e, _ in parts],
            collisionFramePositions=[o for _, o in parts], physicsClientId=c)
        x, y = (v / 1000 for v in box.position_mm)
        return p.createMultiBody(0, col, basePosition=[x, y, 0.0], physicsClientId=c)

    def _sample_poles(self, links: dict[str, int]) -> PoleSet:
        ids, local, normal = [], [], []
        for f in FINGERS:
            for k, length in zip(FLEX_NAMES, PHALANX_LENGTH, strict=True):
                link = links[f"{f}_{k}"]
                # The inner (closing) face is the link's -x face.
                for y in (-0.45 * PAD_WIDTH, 0.0, 0.45 * PAD_WIDTH):
                    for s in (0.15, 0.55, 0.95):
                        ids.append(link)
                        local.append([-PAD_THICKNESS / 2, y, -s * length])
                        normal.append([-1.0, 0.0, 0.0])
        px, py, pz = PALM_SIZE
        for x in np.linspace(-0.35 * px, 0.35 * px, 4):
            for y in np.linspace(-0.35 * py, 0.35 * py, 4):
                ids.append(links["palm"])
                local.append([x, y, -pz])
                normal.append([0.0, 0.0, -1.0])
        return PoleSet(np.array(ids), np.array(local), np.array(normal))

    # ----------------------------------------------------------------- scene

    def set_objects(self, models: Sequence[ObjectModel]) -> list[int]:
        """Replace the perceived objects by the convex hulls of ``models``; returns body ids."""
        c = self.cid
        for b in self.objects:
            p.removeBody(b, physicsClientId=c)
        self.objects = []
        for m in models:
            shape = p.createCollisionShape(p.GEOM_MESH, vertices=m.hull.tolist(),
                                           physicsClientId=c)
            self.objects.append(p.createMultiBody(0, shape, physicsClientId=c))
        return list(self.objects)

    # ------------------------------------------------------------ kinematics

    def set_q(self, q: NDArray[np.float64]) -> None:
        """Put every movable joint at ``q`` (len(movable),)."""
        for j, v in zip(self.movable, q, strict=True):
            p.resetJointState(self.robot, j, float(v), physicsClientId=self.cid)

    def q(self) -> NDArray[np.float64]:
        """Current joint vector (len(movable),)."""
        return np.array([s[0] for s in p.getJointStates(self.robot, self.movable,
                                                        physicsClientId=self.cid)])

    def ik(self, target: NDArray[np.float64], orn: Sequence[float] | NDArray[np.float64],
           q: NDArray[np.float64],
           rounds: int = 20) -> tuple[NDArray[np.float64], float]:
        """Arm joints putting the grasp centre at ``target`` (m) with orientation ``orn``.

        Returns the full joint vector (hand joints kept from ``q``) and the
        position error, m (inf if the orientation is off by more than 1 deg).
        """
        c = self.cid
        q = np.asarray(q, dtype=float).copy()
        arm = self.groups["arm"]
        for _ in range(rounds):
            self.set_q(q)
            sol = np.array(p.calculateInverseKinematics(
                self.robot, self.grasp_link, list(target), list(orn), maxNumIterations=100,
                residualThreshold=1e-7, physicsClientId=c))
            q[arm] = sol[arm]
        self.set_q(q)
        pos, got = self.grasp_pose()
        dot = abs(float(np.dot(got, np.asarray(orn))))
        if 2 * np.arccos(min(1.0, dot)) > np.radians(1.0):
            return q, float("inf")
        return q, float(np.linalg.norm(pos - target))

    def grasp_pose(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Grasp-centre position (3,) m and orientation (4,) at the current q."""
        ls = p.getLinkState(self.robot, self.grasp_link, computeForwardKinematics=True,
                            physicsClientId=self.cid)
        return np.asarray(ls[4]), np.asarray(ls[5])

    def pole_state(self) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                  dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]]]:
        """World poles (n, 3), normals (n, 3) and per-link (COM position, rotation)."""
        links = sorted(set(self.poles.links.tolist()))
        states = p.getLinkStates(self.robot, links, computeForwardKinematics=True,
                                 physicsClientId=self.cid)
        frames = {}
        pos = np.empty_like(self.poles.local)
        nrm = np.empty_like(self.poles.normal)
        for link, ls in zip(links, states, strict=True):
            rot = _quat_rot(ls[5])
            sel = self.poles.links == link
            pos[sel] = np.asarray(ls[4]) + self.poles.local[sel] @ rot.T
            nrm[sel] = self.poles.normal[sel] @ rot.T
            frames[link] = (np.asarray(ls[0]), _quat_rot(ls[1]))
        return pos, nrm, frames

    def torques(self, q: NDArray[np.float64], pos: NDArray[np.float64],
                force: NDArray[np.float64],
                frames: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]]
                ) -> tuple[NDArray[np.float64], dict[int, NDArray[np.float64]]]:
        """Eq. 4: tau = sum_i J(P_i, q)^T [F_i; 0].

        One Jacobian per link at its centre of mass; a pole at ``r`` from it
        has ``J_v(P) = J_v + J_w x r``, so a link's poles contribute
        ``J_v^T sum F + J_w^T sum (r x F)``.

        Returns
        -------
        tau : ndarray (len(movable),)
        jac : dict link -> ndarray (6, len(movable))
            The links' Jacobians (linear rows first), for the step size.
        """
        ql = q.tolist()
        zeros = [0.0] * len(ql)
        tau = np.zeros(len(ql))
        jac = {}
        for link, (com, _) in frames.items():
            jv, jw = p.calculateJacobian(self.robot, link, [0.0, 0.0, 0.0], ql, zeros, zeros,
                                         physicsClientId=self.cid)
            jv, jw = np.asarray(jv), np.asarray(jw)
            jac[link] = np.vstack([jv, jw])
            sel = self.poles.links == link
            f = force[sel]
            if not np.any(f):
                continue
            r = pos[sel] - com
            tau += jv.T @ f.sum(axis=0) + jw.T @ np.cross(r, f).sum(axis=0)
        return tau, jac

    def inertia(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """Per-axis inertia a_k^T I(q) a_k: the joint-space mass matrix diagonal."""
        m = np.asarray(p.calculateMassMatrix(self.robot, q.tolist(), physicsClientId=self.cid))
        return np.diag(m).copy()

    def clearance(self, limit: float) -> tuple[float, set[int]]:
        """Smallest robot-to-scene distance (m) up to ``limit`` and the links closer than it.

        Returns ``(limit, set())`` when nothing is within ``limit``.
        """
        best = limit
        near: set[int] = set()
        for body in [self.table, *self.fixtures, *self.objects]:
            for cp in p.getClosestPoints(self.robot, body, limit, physicsClientId=self.cid):
                if cp[3] < 0:
                    continue  # the base stands on the table
                d = float(cp[8])
                if d < limit:
                    near.add(int(cp[3]))
                best = min(best, d)
        return best, near

    def lowest_point(self) -> float:
        """Lowest z of the hand's links (AABBs), m."""
        links = [self.palm_link] + [j for f in FINGERS for j in self.flex[f]]
        return min(p.getAABB(self.robot, link, physicsClientId=self.cid)[0][2] for link in links)

    def close(self) -> None:
        """Disconnect (idempotent)."""
        if self.cid >= 0 and p.isConnected(self.cid):
            p.disconnect(self.cid)
        self.cid = -1
