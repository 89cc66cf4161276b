"""The arm: inverse kinematics on the twin, straight-line moves, holding and braking.

:class:`Arm` solves inverse kinematics on the scene's kinematic twin (so the
live arm is not disturbed), tracks straight lines of the grasp centre with a
position servo whose targets it interpolates step by step, and holds or
brakes the arm to rest.  Its joint target and target velocity are sent to the
motors by :meth:`Arm.control` before every physics step.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import pybullet as p
from numpy.typing import NDArray
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.motion import line_point
from telegrasp.executor.robot.plant import Segment, TaskAbort
from telegrasp.executor.robot.scene import Scene
from telegrasp.executor.robot.world import ArmState, BrakeState
from telegrasp.protocol.reasons import Reason

#: Time over which a failed task's motion is braked to rest, s.
BRAKE_S = 0.1
#: The twin's grasp-centre link: same link order as the live model up to the
#: palm (joints 0-5 arm, 6 flange, 7 palm, 8 grasp centre).
_GRASP_LINK_TWIN = 8


class Arm:
    """The arm's controller and kinematics (see the module doc).

    Parameters
    ----------
    scene : Scene
        The built scene (live client, robot, twin).
    config : RobotConfig
        Motion settings.
    clock : callable
        Simulated time now, s.

    Attributes
    ----------
    target, velocity : ndarray (6,)
        Joint target (rad) and target velocity (rad/s) of the position servo.
    brake : (q, qdot, t0) or None
        A braked stop in progress: joint angles and velocities at its start,
        and its start time.
    tool_orn : ndarray (4,)
        Grasp-centre orientation translates keep (xyzw): pointing down, turned
        about the vertical by the last autonomous grasp.
    """

    def __init__(self, scene: Scene, config: RobotConfig, clock: Callable[[], float]) -> None:
        self.scene = scene
        self.config = config
        self._clock = clock
        self._joints = scene.joints.arm
        self._effort = scene.joints.arm_effort
        self._grasp_link = scene.joints.grasp_link
        self.target = np.zeros(6)
        self.velocity = np.zeros(6)
        self.brake: tuple[NDArray[np.float64], NDArray[np.float64], float] | None = None
        self.tool_orn = np.array([0.0, 0.0, 0.0, 1.0])

    # --------------------------------------------------------------- kinematics

    @staticmethod
    def seed_q() -> NDArray[np.float64]:
        """A comfortable elbow-up configuration to start inverse kinematics from."""
        return np.array([0.0, -0.3, 1.9, -0.05, math.pi / 2, 0.0])

    def solve_ik(self, target: NDArray[np.float64], seed: NDArray[np.float64],
                 iterations: int = 3, orientation: NDArray[np.float64] | None = None
                 ) -> NDArray[np.float64]:
        """Joint angles (6,) putting the grasp centre at ``target`` (m), pointing down.

        Solved on the kinematic twin, so the live arm is not disturbed.  Each
        round re-seeds PyBullet's damped least squares from the previous
        answer, which converges to far below a millimetre.
        """
        t, b = self.scene.twin, self.scene.twin_body
        orn = list(self.tool_orn if orientation is None else orientation)
        q = np.asarray(seed, dtype=float)
        for _ in range(iterations):
            for i, qi in enumerate(q):
                p.resetJointState(b, i, float(qi), physicsClientId=t)
            q = np.array(p.calculateInverseKinematics(
                b, _GRASP_LINK_TWIN, target.tolist(), orn,
                maxNumIterations=100, residualThreshold=1e-7, physicsClientId=t))[:6]
        for i, qi in enumerate(q):
            p.resetJointState(b, i, float(qi), physicsClientId=t)
        return q

    def twin_error(self, target: NDArray[np.float64],
                   orientation: NDArray[np.float64] | None = None) -> float:
        """Position error (m) of the twin's grasp centre; inf if it is tilted > 1 deg.

        The orientation is compared with ``orientation`` (default: the tool
        orientation translates keep, pointing down, turned by the last
        autonomous grasp's yaw).
        """
        ls = p.getLinkState(self.scene.twin_body, _GRASP_LINK_TWIN,
                            computeForwardKinematics=True, physicsClientId=self.scene.twin)
        want = np.asarray(self.tool_orn if orientation is None else orientation)
        tilt = 2 * math.acos(min(1.0, abs(float(np.dot(ls[5], want)))))
        if tilt > math.radians(1.0):
            return math.inf
        return float(np.linalg.norm(np.asarray(ls[4]) - target))

    # ------------------------------------------------------------- measurement

    def q(self) -> NDArray[np.float64]:
        """Arm joint angles, shape (6,), rad."""
        states = p.getJointStates(self.scene.robot, self._joints, physicsClientId=self.scene.cid)
        return np.array([s[0] for s in states])

    def all_q(self) -> NDArray[np.float64]:
        """Every movable joint of the robot (arm and hand), PyBullet's order, rad."""
        return np.array([s[0] for s in p.getJointStates(self.scene.robot,
                                                         self.scene.joints.movable,
                                                         physicsClientId=self.scene.cid)])

    def grasp_centre(self) -> NDArray[np.float64]:
        """Grasp-centre position in the table frame, shape (3,), m."""
        ls = p.getLinkState(self.scene.robot, self._grasp_link, computeForwardKinematics=True,
                            physicsClientId=self.scene.cid)
        return np.asarray(ls[4])

    def grasp_centre_pose(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Grasp-centre position (3,) m and orientation quaternion (4,) xyzw."""
        ls = p.getLinkState(self.scene.robot, self._grasp_link, computeForwardKinematics=True,
                            physicsClientId=self.scene.cid)
        return np.asarray(ls[4]), np.asarray(ls[5])

    def grasp_centre_velocity(self) -> NDArray[np.float64]:
        """Grasp-centre linear velocity in the table frame, shape (3,), m/s."""
        ls = p.getLinkState(self.scene.robot, self._grasp_link, computeLinkVelocity=True,
                            computeForwardKinematics=True, physicsClientId=self.scene.cid)
        return np.asarray(ls[6])

    # ------------------------------------------------------------------ control

    def teleport(self, q: NDArray[np.float64]) -> None:
        """Put the arm at joint angles ``q`` (6,) at rest and hold it there."""
        for j, qi in zip(self._joints, q, strict=False):
            p.resetJointState(self.scene.robot, j, float(qi), 0.0,
                              physicsClientId=self.scene.cid)
        self.target = np.asarray(q, dtype=float).copy()
        self.velocity = np.zeros(6)
        self.brake = None

    def hold(self, q: NDArray[np.float64]) -> None:
        """Hold the arm at joint angles ``q`` (6,): zero target velocity."""
        self.target, self.velocity = q, np.zeros(6)

    def control(self) -> None:
        """Send this step's joint targets to the motors (advancing a braked stop)."""
        if self.brake is not None:
            self._brake_tick()
        p.setJointMotorControlArray(
            self.scene.robot, self._joints, p.POSITION_CONTROL,
            targetPositions=self.target.tolist(),
            targetVelocities=self.velocity.tolist(),
            forces=self._effort, positionGains=[0.4] * 6, velocityGains=[1.0] * 6,
            physicsClientId=self.scene.cid,
        )

    def freeze(self, brake: bool = False) -> None:
        """Hold the arm where it is.

        With ``brake`` the arm is not stopped dead but slowed to rest from its
        current joint velocities over ``BRAKE_S`` (a linear ramp; about
        19 mm at the autonomous mode's peak speed of 375 mm/s): a dead stop
        at full carry speed shook the cube out of the level-1 grip.
        """
        self.brake = None
        if brake:
            q = self.q()
            states = p.getJointStates(self.scene.robot, self._joints,
                                      physicsClientId=self.scene.cid)
            self.brake = (q, np.array([st[1] for st in states]), self._clock())
            self._brake_tick()
        else:
            self.target = self.q()
            self.velocity = np.zeros(6)

    def _brake_tick(self) -> None:
        """Arm targets of the braked stop (see :meth:`freeze`) at the current time."""
        assert self.brake is not None
        q0, v0, t0 = self.brake
        tau = min(self._clock() - t0, BRAKE_S)
        self.target = q0 + v0 * (tau - tau * tau / (2 * BRAKE_S))
        self.velocity = v0 * (1.0 - tau / BRAKE_S)
        if tau >= BRAKE_S:
            self.brake = None

    # ------------------------------------------------------------ state file

    def snapshot(self) -> ArmState:
        """The servo's targets, a braked stop in progress and the tool orientation."""
        brake = None
        if self.brake is not None:
            q0, v0, t0 = self.brake
            brake = BrakeState(position=_six(q0), velocity=_six(v0), since_s=float(t0))
        return ArmState(target=_six(self.target), velocity=_six(self.velocity), brake=brake,
                        tool_orientation=_four(self.tool_orn))

    def restore(self, state: ArmState) -> None:
        """Take the servo's state back from :meth:`snapshot` (the joints are set apart)."""
        self.target = np.asarray(state.target, dtype=float)
        self.velocity = np.asarray(state.velocity, dtype=float)
        b = state.brake
        self.brake = None if b is None else (np.asarray(b.position, dtype=float),
                                             np.asarray(b.velocity, dtype=float), b.since_s)
        self.tool_orn = np.asarray(state.tool_orientation, dtype=float)

    def move_line(self, start: NDArray[np.float64], target: NDArray[np.float64],
                  duration: float, orientation: NDArray[np.float64] | None = None,
                  guard: bool = False) -> Segment:
        """Track the straight line with IK every ``ik_every_steps`` steps.

        Between two IK solutions the joint targets are interpolated linearly
        step by step.  Jumping the target straight to the solution 4 steps
        ahead makes the position servo rush there in a step or two and then
        wait: the hand's speed becomes a sawtooth with peaks at about 4 times
        the mean, and a held object feels accelerations of several g at 60 Hz,
        which a moderate grip cannot hold (objects slid out during the ascent).

        With ``guard``, a point of the line that inverse kinematics misses by
        more than ``ik_tolerance_mm`` (after a second, longer solve) raises
        :class:`~telegrasp.executor.robot.plant.TaskAbort` ``IK_MISS`` before
        the arm is sent toward it.
        """
        cfg = self.config
        t0 = self._clock()
        every = cfg.ik_every_steps
        h = every * cfg.dt
        q_from = self.target.copy()
        q_next = q_from
        v_from = v_next = self.velocity.copy()
        k = 0
        while self._clock() - t0 < duration:
            j = k % every
            if j == 0:
                q_from, v_from = q_next, v_next
                ahead = self._clock() - t0 + h
                goal = line_point(start, target, ahead, duration)
                q_next = self.solve_ik(goal, q_from, iterations=2, orientation=orientation)
                if guard and self.twin_error(goal, orientation) * 1000 > cfg.ik_tolerance_mm:
                    q_next = self.solve_ik(goal, q_from, iterations=8, orientation=orientation)
                    err = self.twin_error(goal, orientation) * 1000
                    if err > cfg.ik_tolerance_mm:
                        raise TaskAbort(Reason.IK_MISS, f"{np.round(goal * 1000, 1).tolist()} "
                                        f"mm on the way is not reachable (IK residual "
                                        f"{err:.1f} mm); held there")
                v_next = (q_next - q_from) / h
            s = (j + 1) / every
            self.target = q_from + (q_next - q_from) * s
            self.velocity = v_from + (v_next - v_from) * s
            k += 1
            yield


def _six(v: NDArray[np.float64]) -> tuple[float, float, float, float, float, float]:
    a = [float(x) for x in v]
    return (a[0], a[1], a[2], a[3], a[4], a[5])


def _four(v: NDArray[np.float64]) -> tuple[float, float, float, float]:
    a = [float(x) for x in v]
    return (a[0], a[1], a[2], a[3])
