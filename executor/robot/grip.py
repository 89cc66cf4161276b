"""The hand: shaping, the guarded close, the balancing grip and crush detection.

:class:`Hand` applies the pure blind-grasp law of
:mod:`telegrasp.executor.robot.hand` to the simulated hand: it reads the
fingers' contact sensors, drives the finger motors (a smooth shape, the
guarded close, the balancing law's forces through each finger's Jacobian),
and swaps a fragile object for its crushed shape when the squeeze lasts
beyond its strength.

The hand is in one of three modes: ``"shape"`` (joints held at a shape),
``"close"`` (the guarded close) and ``"grip"`` (the balancing law, applied
before every physics step, with or without a command).
"""

from __future__ import annotations

import logging
from typing import Any, Callable, Literal

import numpy as np
import pybullet as p
from numpy.typing import NDArray
from telegrasp.executor.robot import hand as hand_law
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.hand import POSTURES, FingerAction, ForceWindow, PostureSpec
from telegrasp.executor.robot.motion import min_jerk
from telegrasp.executor.robot.plant import FingerContact, RobotFacts, Segment
from telegrasp.executor.robot.scene import Scene
from telegrasp.executor.robot.urdf import FINGERS, FLEX_LIMITS, SPREAD_EFFORT
from telegrasp.executor.robot.world import (
    CrushState,
    ForceWindowState,
    GripSpecState,
    HandState,
    HeldFingerState,
)
from telegrasp.protocol.commands import Posture

log = logging.getLogger(__name__)

HandMode = Literal["shape", "close", "grip"]


class Hand:
    """The hand's controller and contact sensing (see the module doc).

    Parameters
    ----------
    scene : Scene
        The built scene (live client, robot, objects).
    config : RobotConfig
        Grasp settings.
    clock : callable
        Simulated time now, s.
    facts : RobotFacts
        Shared facts; a crush sets ``crushed`` and the last grasp's report.

    Attributes
    ----------
    mode : {"shape", "close", "grip"}
    target : dict joint -> angle
        The shape held in ``"shape"`` mode, rad.
    grip_spec : PostureSpec or None
        The posture the balancing law grips with; ``None`` between a release
        and the next grasp.
    grip_target : float
        The summed normal force the balancing law regulates to, N.
    crush_log : list of (time s, object, force N)
    """

    def __init__(self, scene: Scene, config: RobotConfig, clock: Callable[[], float],
                 facts: RobotFacts) -> None:
        self.scene = scene
        self.config = config
        self._clock = clock
        self.facts = facts
        self._j = scene.joints
        self.mode: HandMode = "shape"
        self.target: dict[int, float] = {}
        self.grip_spec: PostureSpec | None = None
        self.grip_target = 0.0
        self._grip_gain = 0.0
        self._grip_measured = 0.0
        self._hold_angles: dict[tuple[str, tuple[int, ...]], list[float]] = {}
        self._force_windows: dict[str, ForceWindow] = {}
        self.last_grip_force = 0.0
        self.crush_log: list[tuple[float, str, float]] = []

    # ------------------------------------------------------------------ shapes

    def reset(self, posture: Posture) -> None:
        """Put the hand open in ``posture`` at rest (scene set-up)."""
        self.mode = "shape"
        self.target = self.open_shape(posture)
        for j, a in self.target.items():
            p.resetJointState(self.scene.robot, j, a, 0.0, physicsClientId=self.scene.cid)
        self._grip_gain = 0.0
        self.grip_target = 0.0
        self._grip_measured = 0.0
        self.grip_spec = None
        self._hold_angles = {}

    def open_shape(self, posture: Posture) -> dict[int, float]:
        """The open shape of ``posture``: joint id -> angle, rad."""
        spec = POSTURES[posture]
        shape = {self._j.spread["f1"]: spec.spread[0], self._j.spread["f2"]: spec.spread[1]}
        for f in FINGERS:
            for j, a in zip(self._j.flex[f], spec.open_shape[f], strict=False):
                shape[j] = a
        return shape

    def joint_q(self, joints: list[int]) -> NDArray[np.float64]:
        """Angles of hand joints ``joints`` now, rad."""
        return np.array([s[0] for s in p.getJointStates(self.scene.robot, joints,
                                                         physicsClientId=self.scene.cid)])

    def set_shape(self, shape: dict[int, float]) -> None:
        """Hold ``shape`` from now on (one step of a joint-space path)."""
        self.target = shape
        self._apply_shape(shape)

    def _apply_shape(self, shape: dict[int, float]) -> None:
        joints = list(shape)
        forces = [SPREAD_EFFORT if j in self._j.spread.values() else
                  self._j.effort[self._joint_finger(j)] for j in joints]
        p.setJointMotorControlArray(
            self.scene.robot, joints, p.POSITION_CONTROL,
            targetPositions=[shape[j] for j in joints], forces=forces,
            positionGains=[0.3] * len(joints), physicsClientId=self.scene.cid)

    def _joint_finger(self, joint: int) -> str:
        for f, js in self._j.flex.items():
            if joint in js:
                return f
        raise KeyError(joint)

    def shape_to(self, shape: dict[int, float], duration: float) -> Segment:
        """Move the hand joints smoothly into ``shape`` over ``duration`` s."""
        self.mode = "shape"
        joints = list(shape)
        q0 = self.joint_q(joints)
        q1 = np.array([shape[j] for j in joints])
        t0 = self._clock()
        while True:
            s = min(1.0, (self._clock() - t0) / duration)
            q = q0 + (q1 - q0) * min_jerk(s)
            self.set_shape(dict(zip(joints, q.tolist(), strict=False)))
            if s >= 1.0:
                return
            yield

    def freeze(self) -> None:
        """Hold the open or closing hand where it is; a grip keeps gripping."""
        if self.mode == "grip" and self.grip_spec is None:
            # Between a grip and a release (a task failed there): hold the
            # fingers where they are.
            self.mode = "close"
        if self.mode == "close":
            # Mid-close: freeze the fingers where they are.
            joints = self._j.hand
            self.target = dict(zip(joints, self.joint_q(joints), strict=False))
            self.mode = "shape"
            self._apply_shape(self.target)
        elif self.mode == "shape":
            joints = list(self.target)
            self.target = dict(zip(joints, self.joint_q(joints), strict=False))
            self._apply_shape(self.target)
        # "grip" keeps balancing: the object stays held.

    # ---------------------------------------------------------- guarded close

    def guarded_close(self, spec: PostureSpec) -> Segment:
        """The guarded close of ``spec``: each finger closes until it touches, then holds
        still until every finger has touched or can close no more (or the close
        times out after ``close_timeout_s``)."""
        cfg = self.config
        self.mode = "close"
        held_at: dict[str, list[float]] = {}
        t0 = self._clock()
        still = {f: 0 for f in spec.active}
        prev_q = {f: self.joint_q(self._j.flex[f]) for f in spec.active}
        start_q = {f: q.copy() for f, q in prev_q.items()}
        while True:
            contacts = self.finger_contacts()
            at_limit = {}
            for f in spec.active:
                q = self.joint_q(self._j.flex[f])
                moving = np.abs(q - prev_q[f]).max() > 1e-4
                still[f] = 0 if moving else still[f] + 1
                prev_q[f] = q
                closed = all(
                    (v <= 0 or qi >= hi - 0.05) and (v >= 0 or qi <= lo + 0.05)
                    for qi, v, (lo, hi) in zip(q, spec.close_velocity[f], FLEX_LIMITS,
                                               strict=True))
                at_limit[f] = closed or (self._clock() - t0 > 0.25 and still[f] > 24)
            actions, done = hand_law.guarded_close_step(
                spec.active, {f: f in contacts for f in spec.active}, at_limit)
            self._hold_spread(spec)
            for f, act in actions.items():
                if act is FingerAction.CLOSE:
                    self._close_finger(f, spec, start_q[f])
                    held_at.pop(f, None)
                else:
                    q_hold = held_at.setdefault(f, self.joint_q(self._j.flex[f]).tolist())
                    p.setJointMotorControlArray(
                        self.scene.robot, self._j.flex[f], p.POSITION_CONTROL,
                        targetPositions=q_hold, forces=[self._guard(spec, f)] * 3,
                        physicsClientId=self.scene.cid)
            if done or self._clock() - t0 > cfg.close_timeout_s:
                break
            yield

    def _close_finger(self, finger: str, spec: PostureSpec, q0: NDArray[np.float64]) -> None:
        """One step of the guarded close for ``finger`` (soft, toward first contact).

        The proximal joint closes at the posture's velocity with the guard
        torque; with a synergy the other joints follow it stiffly by the
        posture's velocity ratios, so the finger's shape (a vertical pad in the
        parallel posture) is exact when it touches and the contact is
        face-on rather than on an edge.
        """
        robot, c = self.scene.robot, self.scene.cid
        joints = self._j.flex[finger]
        vel = spec.close_velocity[finger]
        guard = self._guard(spec, finger)
        if spec.grip_synergy is None or abs(vel[0]) < 1e-9:
            p.setJointMotorControlArray(
                robot, joints, p.VELOCITY_CONTROL, targetVelocities=list(vel),
                forces=[guard] * 3, physicsClientId=c)
            return
        q_prox = self.joint_q(joints[:1])[0]
        moved = q_prox - q0[0]
        targets = [float(np.clip(q0[k] + vel[k] / vel[0] * moved, *FLEX_LIMITS[k]))
                   for k in (1, 2)]
        p.setJointMotorControl2(robot, joints[0], p.VELOCITY_CONTROL,
                                targetVelocity=vel[0], force=guard, physicsClientId=c)
        p.setJointMotorControlArray(
            robot, joints[1:], p.POSITION_CONTROL, targetPositions=targets,
            forces=[self._j.effort[finger]] * 2, physicsClientId=c)

    def _guard(self, spec: PostureSpec, finger: str) -> float:
        """Guarded-close torque of ``finger``: the thumb opposing two fingers gets more."""
        share = spec.torque_share.get(finger, 1.0)
        return self.config.guard_torque_nm * share

    def _hold_spread(self, spec: PostureSpec) -> None:
        p.setJointMotorControlArray(
            self.scene.robot, [self._j.spread["f1"], self._j.spread["f2"]], p.POSITION_CONTROL,
            targetPositions=list(spec.spread), forces=[SPREAD_EFFORT] * 2,
            physicsClientId=self.scene.cid)

    # -------------------------------------------------------------------- grip

    def start_grip(self, spec: PostureSpec) -> None:
        """Grip with the fingers of ``spec``: the balancing law from a fresh gain."""
        self.mode = "grip"
        self.grip_spec = spec
        self._grip_gain = 0.0
        self._grip_measured = 0.0
        self._hold_angles = {}

    def tick(self) -> None:
        """One step of the balancing law (call before the physics step, in ``"grip"``)."""
        contacts = self.finger_contacts()
        self.last_grip_force = self._apply_grip(contacts)

    def _apply_grip(self, contacts: dict[str, FingerContact]) -> float:
        """One update of the balancing law; returns the measured summed normal force (N)."""
        spec = self.grip_spec
        assert spec is not None
        self._hold_spread(spec)
        touching = [f for f in spec.active if f in contacts]
        measured = sum(contacts[f].force for f in touching)
        if len(touching) < 2:
            # Nothing to balance against: keep pressing gently along the closing motion.
            for f in spec.active:
                self._press_gently(spec, f)
            return measured
        points = np.array([contacts[f].point for f in touching])
        normals = np.array([contacts[f].normal for f in touching])
        # Contact forces jump from step to step; regulate on a 20 ms mean.
        self._grip_measured += (measured - self._grip_measured) * min(
            1.0, self.config.dt / 0.02)
        if self._grip_gain <= 0:
            spread = np.linalg.norm(points - points.mean(axis=0), axis=1).sum()
            self._grip_gain = self.grip_target / max(spread, 1e-3)
            self._grip_measured = self.grip_target
        else:
            self._grip_gain = hand_law.regulate_gain(self._grip_gain, self.grip_target,
                                                     self._grip_measured)
        forces = hand_law.balance_forces(points, normals, self._grip_gain)
        robot, c = self.scene.robot, self.scene.cid
        q_all = [s[0] for s in p.getJointStates(robot, self._j.movable, physicsClientId=c)]
        zeros = [0.0] * len(q_all)
        for f, force in zip(touching, forces, strict=False):
            fc = contacts[f]
            ls = p.getLinkState(robot, fc.link, physicsClientId=c)
            com, orn = np.asarray(ls[0]), ls[1]
            rot = np.asarray(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
            local = rot.T @ (fc.point - com)
            jac_t, _ = p.calculateJacobian(robot, fc.link, local.tolist(), q_all, zeros,
                                           zeros, physicsClientId=c)
            jac = np.asarray(jac_t)[:, [self._j.col[j] for j in self._j.flex[f]]]  # (3, 3)
            self._press(f, spec, jac, force)
        for f in spec.active:
            if f not in contacts:
                self._press_gently(spec, f)
        return measured

    def _press_gently(self, spec: PostureSpec, finger: str) -> None:
        """Keep ``finger`` closing at half its closing velocity with the guard torque."""
        vel = spec.close_velocity[finger]
        p.setJointMotorControlArray(
            self.scene.robot, self._j.flex[finger], p.VELOCITY_CONTROL,
            targetVelocities=[0.5 * v for v in vel],
            forces=[self._guard(spec, finger)] * 3, physicsClientId=self.scene.cid)

    def _press(self, finger: str, spec: PostureSpec, jac: NDArray[np.float64],
               force: NDArray[np.float64]) -> None:
        """Make ``finger`` apply ``force`` (3,) N at its contact, Jacobian ``jac`` (3, 3).

        Each driven joint is position-controlled toward a point a little
        ahead in its closing direction with its torque as the motor's maximum
        force: the finger is blocked by the object, so the limit binds and the
        joint presses with exactly that torque (this is why the solver needs
        about 150 iterations).  With a synergy, only the proximal joint is
        driven, by the generalised force ``(J s) . f`` along the synergy
        ``s``; the other joints follow it stiffly, so the finger acts as one
        lever and a flat pad stays flat.  Without one (envelope), every joint
        gets its own ``J^T f``.
        """
        joints = self._j.flex[finger]
        q = self.joint_q(joints)
        effort = self._j.effort[finger]
        floor = 0.02 * effort
        held = self._hold_angles.setdefault((finger, tuple(joints)), q.tolist())
        if spec.grip_synergy is not None:
            syn = np.asarray(spec.grip_synergy)
            drive = float(np.clip(force @ (jac @ syn), floor, effort))
            dq = q[0] - held[0]
            targets = [float(np.clip(q[0] + 0.3, *FLEX_LIMITS[0]))] + [
                float(np.clip(held[k] + syn[k] * dq, *FLEX_LIMITS[k])) for k in (1, 2)]
            forces = [drive, effort, effort]
        else:
            tau = jac.T @ force
            closing = np.sign(spec.close_velocity[finger])
            sign = np.where(np.abs(tau) > 1e-4, np.sign(tau), closing)
            targets = [float(np.clip(qk + 0.3 * sk, *lim))
                       for qk, sk, lim in zip(q, sign, FLEX_LIMITS, strict=False)]
            forces = np.clip(np.abs(tau), floor, effort).tolist()
        p.setJointMotorControlArray(
            self.scene.robot, joints, p.POSITION_CONTROL, targetPositions=targets,
            forces=forces, physicsClientId=self.scene.cid)

    # -------------------------------------------------------------- state file

    def snapshot(self, names: dict[int, str]) -> HandState:
        """The controller's state; ``names`` maps joint ids to joint names."""
        spec = self.grip_spec
        grip_spec = None if spec is None else GripSpecState(
            spread=spec.spread, open_shape=dict(spec.open_shape),
            close_velocity=dict(spec.close_velocity), torque_share=dict(spec.torque_share),
            grip_synergy=spec.grip_synergy)
        return HandState(
            mode=self.mode,
            target={names[j]: float(a) for j, a in self.target.items()},
            grip_spec=grip_spec,
            grip_target_n=float(self.grip_target),
            grip_gain=float(self._grip_gain),
            grip_measured_n=float(self._grip_measured),
            hold_angles=[HeldFingerState(finger=f, joints=[names[j] for j in js],
                                         angles=[float(a) for a in angles])
                         for (f, js), angles in self._hold_angles.items()],
            force_windows={name: ForceWindowState(n=w.n, values=[float(v) for v in w.values])
                           for name, w in self._force_windows.items()},
            last_grip_force_n=float(self.last_grip_force),
            crush_log=[CrushState(time_s=t, object=o, force_n=float(f))
                       for t, o, f in self.crush_log],
        )

    def restore(self, state: HandState, ids: dict[str, int]) -> None:
        """Take the controller's state back from :meth:`snapshot` and drive the motors
        as it did (the joints themselves are set apart); ``ids`` maps joint names to ids."""
        self.mode = state.mode
        self.target = {ids[n]: a for n, a in state.target.items()}
        g = state.grip_spec
        self.grip_spec = None if g is None else PostureSpec(
            spread=g.spread, open_shape=g.open_shape, close_velocity=g.close_velocity,
            torque_share=g.torque_share, grip_synergy=g.grip_synergy)
        self.grip_target = state.grip_target_n
        self._grip_gain = state.grip_gain
        self._grip_measured = state.grip_measured_n
        self._hold_angles = {(h.finger, tuple(ids[n] for n in h.joints)): list(h.angles)
                             for h in state.hold_angles}
        self._force_windows = {name: ForceWindow(w.n, list(w.values))
                               for name, w in state.force_windows.items()}
        self.last_grip_force = state.last_grip_force_n
        self.crush_log = [(c.time_s, c.object, c.force_n) for c in state.crush_log]
        if self.mode == "shape" and self.target:
            # motor targets persist in the engine: a shape is sent once, not every step
            self._apply_shape(self.target)

    # ---------------------------------------------------------------- contacts

    def finger_contacts(self) -> dict[str, FingerContact]:
        """Contact sensor reading per touching finger (fingers without contact absent)."""
        robot = self.scene.robot
        acc: dict[str, list[tuple[NDArray[np.float64], NDArray[np.float64], float, int, int]]]
        acc = {}
        for cp in p.getContactPoints(bodyA=robot, physicsClientId=self.scene.cid):
            finger = self._j.link_finger.get(cp[3])
            if finger is None or cp[2] == robot:
                continue
            acc.setdefault(finger, []).append(
                (np.asarray(cp[5]), -np.asarray(cp[7]), max(cp[9], 0.0), cp[3], cp[2]))
        out = {}
        for finger, items in acc.items():
            forces = np.array([f for _, _, f, _, _ in items])
            weights = forces if forces.sum() > 1e-9 else np.ones(len(items))
            pts = np.array([pt for pt, _, _, _, _ in items])
            nrm = (np.array([n for _, n, _, _, _ in items]) * weights[:, None]).sum(axis=0)
            nrm /= max(np.linalg.norm(nrm), 1e-12)
            best = items[int(np.argmax(forces))][3]
            out[finger] = FingerContact(
                point=(pts * weights[:, None]).sum(axis=0) / weights.sum(),
                normal=nrm, force=float(forces.sum()), link=best,
                bodies={b for *_, b in items},
            )
        return out

    def fingertips(self, fingers: tuple[str, ...] = FINGERS) -> NDArray[np.float64]:
        """Positions of the distal links of ``fingers``, shape (n, 3), m (world)."""
        states = p.getLinkStates(self.scene.robot, [self._j.flex[f][2] for f in fingers],
                                 computeForwardKinematics=True, physicsClientId=self.scene.cid)
        return np.array([s[4] for s in states])

    def held_body(self, contacts: dict[str, FingerContact]) -> int | None:
        """A movable body touched by at least two fingers, else ``None``."""
        counts: dict[int, int] = {}
        for fc in contacts.values():
            for b in fc.bodies:
                counts[b] = counts.get(b, 0) + 1
        for b, n in sorted(counts.items(), key=lambda kv: -kv[1]):
            if n >= 2 and p.getDynamicsInfo(b, -1, physicsClientId=self.scene.cid)[0] > 0:
                return b
        return None

    # ------------------------------------------------------------------- crush

    def check_crush(self) -> None:
        """Swap a fragile object for its crushed shape when squeezed beyond its strength."""
        if self.mode not in ("close", "grip"):
            return
        for name, ob in self.scene.objects.items():
            if ob.crushed or ob.spec.strength_n is None:
                continue
            pts = p.getContactPoints(bodyA=self.scene.robot, bodyB=ob.body,
                                     physicsClientId=self.scene.cid)
            force = sum(max(cp[9], 0.0) for cp in pts if cp[3] in self._j.link_finger)
            window = self._force_windows.setdefault(name, ForceWindow(max(1, round(
                0.05 * self.config.physics_hz))))
            mean = window.push(force)
            if mean > ob.spec.strength_n:
                self._crush(name, pts, mean)

    def _crush(self, name: str, pts: list[Any], force: float) -> None:
        strongest = max(pts, key=lambda cp: cp[9])
        self.scene.squash_object(name, strongest[7])
        self.facts.crushed = True
        if self.facts.last_grasp is not None:
            self.facts.last_grasp.crushed = name
        self.crush_log.append((self._clock(), name, force))
        log.warning("%s crushed at %.1f N (strength %.1f N)", name, force,
                    self.scene.objects[name].spec.strength_n)
