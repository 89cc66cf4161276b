"""The point-pole grasp planner (Reichert et al. 2015, appendix, Eqs. 1-6).

Planning runs on a :class:`~telegrasp.executor.planner.twin.PlanningTwin` in two stages.

*Approach* (a plain pre-positioning, before the pole simulation): the hand is
turned about the vertical so that its closing line (thumb to fingers, the
hand's x axis) lies along the object's minor axis; fingers 1 and 2 are spread
for a three-finger grasp (+-60 deg) on a round footprint or side by side
(parallel, 0 deg) on an elongated one (major / minor > 1.4); the proximal
flexion opens the fingertips ``open_margin_mm`` beyond the footprint; the
hand descends straight down from ``approach_clearance_mm`` above the object's
top until its fingertips are ``fingertip_table_mm`` above the table (or the
palm or a finger would come closer than ``clearance_mm`` to anything).

*Pole simulation*: object poles (positive) attract manipulator poles
(negative) with ``|F| = e^-d`` (Eq. 1, ``d`` in ``distance_unit_mm``, cm by
default) along the pole-to-pole direction, only for pairs whose normals
oppose, ``n_O . n_M < pair_cos_max`` (Eq. 2 as written; its text's pi/4 is
not used); the forces are summed per manipulator pole (Eq. 3) and mapped to
joint torques of all 17 axes, arm and hand, by ``tau = sum J^T [F; 0]``
(Eq. 4).  Eqs. 5-6 integrate with the per-axis inertia ``a_k^T I(q) a_k``,
taken as the diagonal of PyBullet's joint-space mass matrix, a time frame
``dt`` proportional to the mean distance between the manipulator poles and
their nearest object poles, viscous damping (``damping``) so the motion comes
to rest, and a trust region (no pole moves more than ``max_step_mm`` per
frame).  Every candidate frame is checked before it is accepted: each link
must keep ``clearance_mm`` from the table, the boxes and every perceived
object's convex hull (``getClosestPoints`` on the twin) and every manipulator
pole must stay outside the target's model (its signed distance).  A rejected
frame is retried once with the colliding fingers' and the arm's joints kept
at the last valid posture; the poles that would have penetrated get a
repulsive force of Eq. 1's form toward their last valid position in the next
frame, and the reverted joints lose their velocity.  Every few frames the
contacts (manipulator poles within ``contact_mm`` of the model's surface,
with opposing normals) are tested for force closure
(:func:`telegrasp.executor.planner.closure.force_closure`); the plan ends when they
close, or fails when the iteration budget is spent.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Generator, Sequence

import numpy as np
import pybullet as p
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from telegrasp.executor.perception.model import ObjectModel
from telegrasp.executor.planner.closure import Closure, force_closure
from telegrasp.executor.planner.twin import PlanningTwin
from telegrasp.executor.robot.config import PlannerConfig
from telegrasp.executor.robot.urdf import FINGERS, GRASP_CENTRE_DEPTH, PALM_SIZE


@dataclass(slots=True)
class Plan:
    """The outcome of one planning run.

    Attributes
    ----------
    ok : bool
        Force closure was reached within the budget.
    reason : str
        Why not (empty when ok).
    orientation : ndarray (4,)
        Grasp-centre orientation of the approach (xyzw quaternion).
    above, start : ndarray (3,)
        Grasp-centre position above the object and at the end of the
        approach descent (where the pole simulation starts), m.
    preshape : ndarray (n_joints,)
        Joint vector at ``start`` (hand open in the pre-shape).
    path : list of ndarray (n_joints,)
        Accepted postures of the pole simulation, in order (the last is the
        planned grasp).
    closure : Closure or None
        The last closure test.
    iterations : int
        Pole-simulation frames run.
    rejected : int
        Frames rejected for a collision.
    wall_s : float
        Wall-clock planning time, s.
    min_clearance : list of float
        Smallest link-to-scene distance of every accepted posture (from
        ``getClosestPoints``), m.
    spread : str
        ``"three"`` or ``"parallel"``.
    """

    ok: bool = False
    reason: str = ""
    orientation: NDArray[np.float64] = field(default_factory=lambda: np.array([0, 0, 0, 1.0]))
    above: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    start: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    preshape: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    path: list[NDArray[np.float64]] = field(default_factory=list)
    closure: Closure | None = None
    iterations: int = 0
    rejected: int = 0
    wall_s: float = 0.0
    min_clearance: list[float] = field(default_factory=list)
    spread: str = "three"
    contacts: int = 0


def pole_forces(m_pos: NDArray[np.float64], m_nrm: NDArray[np.float64],
                o_pos: NDArray[np.float64], o_nrm: NDArray[np.float64], unit: float,
                cos_max: float = 0.0) -> NDArray[np.float64]:
    """Eqs. 1-3: the attraction on every manipulator pole.

    Parameters
    ----------
    m_pos, m_nrm : ndarray, shape (n, 3)
        Manipulator poles and their outward normals.
    o_pos, o_nrm : ndarray, shape (k, 3)
        Object poles and their outward normals.
    unit : float
        Distance unit of Eq. 1 (e.g. 0.01 for cm), m.
    cos_max : float
        Eq. 2: pairs interact only when ``n_O . n_M < cos_max``.

    Returns
    -------
    ndarray, shape (n, 3)
        ``F(P_i^M) = sum_j e^(-|P_j^O - P_i^M| / unit) * unit vector toward P_j^O``.
    """
    diff = o_pos[None, :, :] - m_pos[:, None, :]  # (n, k, 3)
    dist = np.linalg.norm(diff, axis=2)
    pair = (m_nrm @ o_nrm.T) < cos_max
    mag = np.where(pair, np.exp(-dist / unit), 0.0) / np.maximum(dist, 1e-9)
    return np.einsum("nk,nkd->nd", mag, diff)


class GraspPlanner:
    """Plans grasps on a planning twin.

    Parameters
    ----------
    twin : PlanningTwin
    config : PlannerConfig
    """

    def __init__(self, twin: PlanningTwin, config: PlannerConfig) -> None:
        self.twin = twin
        self.config = config

    # ------------------------------------------------------------ approach

    def _hand_q(self, q: NDArray[np.float64], spread: str, open_rad: float
                ) -> NDArray[np.float64]:
        t = self.twin
        q = q.copy()
        s = np.radians(60.0) if spread == "three" else 0.0
        q[t.col[t.spread["f1"]]] = s
        q[t.col[t.spread["f2"]]] = -s
        for f in FINGERS:
            shape = (open_rad, 0.25, 0.2) if spread == "three" else (open_rad, -open_rad, 0.0)
            for j, a in zip(t.flex[f], shape, strict=True):
                q[t.col[j]] = a
        return q

    def _yaws(self, model: ObjectModel, elongated: bool) -> list[float]:
        """Hand yaws to try, the object's minor axis first, then further off it."""
        offsets = [0, 15, -15, 30, -30, 90] if elongated else [0, 90, 45, -45, 30, -30, 60,
                                                                -60, 15, -15, 75, -75]
        out = []
        for o in offsets:
            y = model.minor_yaw + np.radians(o)
            out.append(float((y + np.pi / 2) % np.pi - np.pi / 2))
        return out

    def _approach(self, model: ObjectModel, obstacles: Sequence[ObjectModel],
                  q0: NDArray[np.float64], plan: Plan) -> NDArray[np.float64] | None:
        """Pre-position the open hand above the object and descend; the best yaw wins.

        Yaws are tried in order (minor axis first).  A descent that reaches
        the fingertip height with ``room_mm`` of clearance all round (room
        for the fingers to close) is taken at once; otherwise the one that
        got lowest, then with the most clearance, wins.
        """
        major, minor = model.size
        elongated = major / max(minor, 1e-6) > 1.4
        plan.spread = "parallel" if elongated else "three"
        centre = np.array([model.centre[0], model.centre[1], 0.0])
        near_tops = [o.top for o in obstacles
                     if np.linalg.norm(o.centre - model.centre) < 0.2]
        best: tuple[tuple[float, float], NDArray[np.float64], Plan] | None = None
        reason = "no collision-free approach above the object"
        room = self.config.room_mm / 1000
        for yaw in self._yaws(model, elongated):
            trial = Plan(spread=plan.spread)
            q, z_low = self._descend(model, centre, max([model.top, *near_tops]), yaw, q0, trial)
            if q is None:
                reason = trial.reason or reason
                continue
            self.twin.set_q(q)
            clear, _ = self.twin.clearance(room)
            score = (round(float(trial.start[2]), 4), -clear)
            if best is None or score < best[0]:
                best = (score, q, trial)
            if trial.start[2] <= z_low + 1e-4 and clear >= room:
                break
        if best is None:
            plan.reason = reason
            return None
        _, q, trial = best
        plan.orientation, plan.above, plan.start = trial.orientation, trial.above, trial.start
        plan.preshape = q
        return q

    def _descend(self, model: ObjectModel, centre: NDArray[np.float64], top: float, yaw: float,
                 q0: NDArray[np.float64], plan: Plan) -> tuple[NDArray[np.float64] | None, float]:
        """One approach at ``yaw``: pre-shape, then straight down; (q at the bottom, z_low)."""
        cfg, t = self.config, self.twin
        orn = np.asarray(p.getQuaternionFromEuler([0.0, 0.0, yaw]))
        plan.orientation = orn
        probe = centre + [0, 0, top + 0.15]
        q, err = t.ik(probe, orn, q0)
        if err > 0.002:
            plan.reason = f"the object at {np.round(centre[:2] * 1000)} mm cannot be reached"
            return None, 0.0
        # Pre-shape: the least open proximal flexion whose fingertips clear the footprint.
        margin = cfg.open_margin_mm / 1000
        chosen = None
        for a in np.linspace(0.3, -0.8, 23):
            qa = self._hand_q(q, plan.spread, float(a))
            t.set_q(qa)
            pos, _, _ = t.pole_state()
            flat = pos[np.isin(t.poles.links, t.distal)].copy()
            flat[:, 2] = 1e-3
            if model.signed_distance(flat).min() >= margin:
                chosen = qa
                break
        if chosen is None:
            plan.reason = "the open hand does not clear the object's footprint"
            return None, 0.0
        t.set_q(chosen)
        offset = t.grasp_pose()[0][2] - t.lowest_point()
        palm_below_gc = GRASP_CENTRE_DEPTH - PALM_SIZE[2]
        clear = cfg.clearance_mm / 1000
        z_high = top + cfg.approach_clearance_mm / 1000 + offset
        tips = max(cfg.fingertip_table_mm, model.top * 1000 - cfg.grasp_depth_mm) / 1000
        z_low = max(tips + offset, model.top + clear - palm_below_gc, 0.02)
        plan.above = centre + [0, 0, z_high]
        qz = chosen
        last_ok = None
        for z in np.arange(z_high, z_low - 1e-9, -0.005).tolist() + [z_low]:
            qz, err = t.ik(centre + [0, 0, z], orn, qz, rounds=4)
            if err > 0.002:
                break
            d, _ = t.clearance(clear + 0.001)
            if d < clear:
                break
            last_ok = qz.copy()
            plan.start = centre + [0, 0, z]
        if last_ok is None:
            plan.reason = "no collision-free approach above the object"
        return last_ok, z_low

    # --------------------------------------------------------- pole dynamics

    def contacts(self, model: ObjectModel, pos: NDArray[np.float64], nrm: NDArray[np.float64],
                 tree: cKDTree) -> tuple[NDArray[np.float64], NDArray[np.float64], set[str]]:
        """Contact points (n, 3) and inward normals (n, 3) of poles touching the model."""
        cfg, t = self.config, self.twin
        sd = model.signed_distance(pos)
        near = np.flatnonzero(sd < cfg.contact_mm / 1000)
        if len(near) == 0:
            return np.zeros((0, 3)), np.zeros((0, 3)), set()
        _, j = tree.query(pos[near], k=1)
        o_n = model.normals[j]
        facing = np.einsum("ij,ij->i", nrm[near], o_n) < 0
        near, j = near[facing], j[facing]
        groups = {t.link_group[int(link)] for link in t.poles.links[near]}
        return model.poles[j], -model.normals[j], groups

    def _closure(self, model: ObjectModel, pos: NDArray[np.float64], nrm: NDArray[np.float64],
                 tree: cKDTree) -> tuple[Closure, int]:
        cfg = self.config
        cp, cn, groups = self.contacts(model, pos, nrm, tree)
        if len(groups) < 2:
            return Closure(False, 0.0, len(cp)), len(cp)
        centre = np.array([model.centre[0], model.centre[1], model.top / 2])
        length = float(max(model.size.max() / 2, model.top / 2, 0.01))
        if len(cp) > 48:
            cp, cn = cp[:: int(np.ceil(len(cp) / 48))], cn[:: int(np.ceil(len(cn) / 48))]
        return force_closure(cp, cn, cfg.friction, centre, length, cfg.min_quality), len(cp)

    def _valid(self, model: ObjectModel, q: NDArray[np.float64]
               ) -> tuple[bool, float, set[int], NDArray[np.float64]]:
        """Set the twin at ``q`` and check it: ok, clearance (m), links too close, poles."""
        t, clear = self.twin, self.config.clearance_mm / 1000
        t.set_q(q)
        d, near = t.clearance(clear + 0.002)
        pos, _, _ = t.pole_state()
        inside = model.signed_distance(pos) < clear
        ok = d >= clear and not inside.any()
        near = set(near) | {int(link) for link in t.poles.links[inside]}
        return ok, d, near, pos

    def plan(self, model: ObjectModel, obstacles: Sequence[ObjectModel],
             q0: NDArray[np.float64]) -> Generator[None, None, Plan]:
        """Plan a grasp of ``model``; a generator yielding after every frame.

        One function (about 140 lines) on purpose: the approach, then the
        attraction iterations (trust-region step, collision retries, repulsion,
        closure checks) run on shared local state (the twin, the plan, the
        planning wall time) and yield between frames; split, each part would be
        a sub-generator threading that state through.

        Parameters
        ----------
        model : ObjectModel
            The target (its poles attract).
        obstacles : sequence of ObjectModel
            Every other perceived object (collision only).
        q0 : ndarray (n_joints,)
            The robot's current joint vector (IK seed).
        """
        cfg, t = self.config, self.twin
        plan = Plan()
        t0 = time.perf_counter()
        wall = 0.0
        t.set_objects([model, *obstacles])
        q = self._approach(model, obstacles, np.asarray(q0, dtype=float), plan)
        wall += time.perf_counter() - t0
        if q is None:
            plan.wall_s = wall
            return plan
        yield
        t1 = time.perf_counter()
        unit = cfg.distance_unit_mm / 1000
        tree = cKDTree(model.poles)
        qd = np.zeros_like(q)
        inertia = t.inertia(q)
        repulse = np.zeros((len(t.poles.links), 3))
        ok, d, _, pos_last = self._valid(model, q)
        plan.path.append(q.copy())
        plan.min_clearance.append(d)
        stalled = 0
        for it in range(cfg.max_iterations):
            plan.iterations = it + 1
            t.set_q(q)
            pos, nrm, frames = t.pole_state()
            force = pole_forces(pos, nrm, model.poles, model.normals, unit, cfg.pair_cos_max)
            force += repulse
            repulse[:] = 0.0
            tau, jac = t.torques(q, pos, force, frames)
            if it % 10 == 0:
                inertia = t.inertia(q)
            nearest, _ = tree.query(pos, k=1)
            dt = cfg.dt_per_mm * float(nearest.mean()) * 1000
            qd = (qd + dt * tau / np.maximum(inertia, 1e-9)) * (1.0 - cfg.damping)
            dq = dt * qd
            # Trust region, per joint group (the arm and each finger): the
            # largest displacement of a pole moved by that group's joints,
            # at most max_step_mm and half the group's distance to the object.
            for cols in t.groups.values():
                dq_g = np.zeros_like(dq)
                dq_g[cols] = dq[cols]
                moves = np.zeros(len(pos))
                for link, (com, _) in frames.items():
                    sel = t.poles.links == link
                    jv, jw = jac[link][:3], jac[link][3:]
                    moves[sel] = np.linalg.norm(
                        jv @ dq_g + np.cross(jw @ dq_g, pos[sel] - com), axis=1)
                moved = moves > 1e-12
                if not moved.any():
                    continue
                gap = float(nearest[moved].min())
                limit = min(cfg.max_step_mm / 1000, max(0.5 * gap, 0.0005))
                if moves.max() > limit:
                    scale = limit / moves.max()
                    dq[cols] *= scale
                    qd[cols] *= scale
            cand = np.clip(q + dq, t.lower, t.upper)
            ok, d, near, pos_new = self._valid(model, cand)
            if not ok:
                # Retry with the arm kept at the last valid posture (the
                # fingers' own motion), then also without the colliding fingers.
                colliding = {t.link_group.get(link, "arm") for link in near}
                # Reverts to try: the arm; the arm and the colliding fingers'
                # outer joints (their proximal joint keeps closing); the arm
                # and the colliding fingers entirely.
                outer = [c for g in colliding - {"arm"} for c in t.groups[g][-2:]]
                whole = [c for g in colliding | {"arm"} for c in t.groups[g]]
                tried = [t.groups["arm"], t.groups["arm"] + outer, whole]
                accepted = False
                groups = colliding | {"arm"}
                for cols in tried:
                    retry = cand.copy()
                    retry[cols] = q[cols]
                    if not np.any(retry != q):
                        continue
                    ok2, d2, _, pos2 = self._valid(model, retry)
                    if ok2:
                        accepted = True
                        break
                # Eq. 1 repulsion of the poles that penetrated, toward their last valid place.
                back = pos_last - pos_new
                dist = np.linalg.norm(back, axis=1)
                hit = np.isin(t.poles.links, list(near))
                repulse[hit] = (np.exp(-dist[hit] / unit)
                                / np.maximum(dist[hit], 1e-9))[:, None] * back[hit]
                for g in groups:
                    qd[t.groups[g]] = 0.0
                plan.rejected += 1
                if accepted:
                    cand, d, pos_new = retry, d2, pos2
                else:
                    t.set_q(q)
                    stalled += 1
                    if stalled >= cfg.stall_frames:
                        break
                    if it % cfg.iterations_per_step == cfg.iterations_per_step - 1:
                        wall += time.perf_counter() - t1
                        yield
                        t1 = time.perf_counter()
                    continue
            q = cand
            stalled = 0
            pos_last = pos_new
            plan.path.append(q.copy())
            plan.min_clearance.append(d)
            if it % 4 == 3:
                t.set_q(q)
                pos_c, nrm_c, _ = t.pole_state()
                closure, n = self._closure(model, pos_c, nrm_c, tree)
                plan.closure, plan.contacts = closure, n
                if closure.closed:
                    plan.ok = True
                    break
            if it % cfg.iterations_per_step == cfg.iterations_per_step - 1:
                wall += time.perf_counter() - t1
                yield
                t1 = time.perf_counter()
        wall += time.perf_counter() - t1
        plan.wall_s = wall
        if not plan.ok:
            q_best = plan.path[-1]
            t.set_q(q_best)
            pos_c, nrm_c, _ = t.pole_state()
            plan.closure, plan.contacts = self._closure(model, pos_c, nrm_c, tree)
            plan.ok = plan.closure.closed
            if not plan.ok:
                plan.reason = (f"no force closure after {plan.iterations} frames "
                               f"({plan.contacts} contacts, quality "
                               f"{plan.closure.quality:.4f})")
        return plan
