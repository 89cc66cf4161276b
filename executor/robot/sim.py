"""The simulation core: scene, arm and hand control, commands, in simulated time.

:class:`Simulation` owns two PyBullet clients (the live scene and a kinematic
twin of the arm used only for inverse kinematics) and advances only when told
to (:meth:`Simulation.step`, :meth:`Simulation.run_for`).  It never looks at a
wall clock and starts no thread, so tests drive it directly and the same code
runs in real time inside :class:`telegrasp.executor.robot.pybullet_robot.PyBulletRobot`.
Every PyBullet call of a simulation must come from one thread.

A command runs as a *task*: a generator advanced once per physics step that
returns an :class:`~telegrasp.protocol.robot_port.Outcome`.  The arm and the hand each have
a small controller that is applied before every step.
"""

from __future__ import annotations

import logging
import math
import pkgutil
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Generator

import numpy as np
import pybullet as p
import pybullet_data
from numpy.typing import NDArray
from telegrasp.executor.robot import hand as hand_law
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.hand import POSTURES, FingerAction, ForceWindow, PostureSpec
from telegrasp.executor.robot.motion import line_point, min_jerk, outside_workspace
from telegrasp.executor.robot.urdf import (
    ARM_JOINTS,
    FINGER_EFFORT,
    FINGER_FRICTION,
    FINGERS,
    FLEX_LIMITS,
    FLEX_NAMES,
    GRASP_CENTRE_DEPTH,
    PALM_SIZE,
    SPREAD_EFFORT,
    THUMB_EFFORT,
    write_models,
)
from telegrasp.executor.video.config import CameraConfig
from telegrasp.protocol.commands import (
    AutoGrasp,
    AutoPlace,
    Command,
    Grasp,
    Posture,
    Release,
    Stop,
    Translate,
)
from telegrasp.protocol.robot_port import DoneCallback, Outcome, RobotState
from telegrasp.protocol.state import Marker
from telegrasp.shared.scenario import BoxSpec, ObjectSpec, Scenario, load_scenario

if TYPE_CHECKING:
    from telegrasp.executor.perception.scanner import Scanner
    from telegrasp.executor.planner.planner import GraspPlanner, Plan
    from telegrasp.executor.planner.twin import PlanningTwin

from telegrasp.executor.robot.reasons import REASONS  # noqa: F401  (re-exported)

log = logging.getLogger(__name__)

Task = Generator[None, None, Outcome]
PeriodicFn = Callable[[int, float], None]


_AXIS = {"x": 0, "y": 1, "z": 2}
#: Time over which a failed task's motion is braked to rest, s.
_BRAKE_S = 0.1
#: Collision group bit of the robot's links (Bullet uses 1 for dynamic and 2 for
#: static bodies by default).
_ROBOT_GROUP = 0x40
_LASER_RGBA = (1.0, 0.05, 0.05, 1.0)


class _TaskAbort(Exception):
    """A task ends itself before a motion would go wrong: hold, end with ``reason``."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(slots=True)
class _FingerContact:
    """What the contact sensors of one finger report (world frame, SI)."""

    point: NDArray[np.float64]  # (3,) force-weighted contact point, m
    normal: NDArray[np.float64]  # (3,) unit inward normal (finger pushes along it)
    force: float  # summed normal force, N
    link: int  # link carrying the largest force
    bodies: set[int] = field(default_factory=set)


@dataclass(slots=True)
class _Periodic:
    period: float
    next_time: float
    fn: PeriodicFn
    failures: int = 0


@dataclass(slots=True)
class _ObjectBody:
    spec: ObjectSpec
    body: int
    crushed: bool = False


@dataclass(slots=True)
class GraspReport:
    """What the last grasp measured (for logs, tests and the benchmark)."""

    posture: Posture
    level: int
    target_force_n: float
    contacts: int = 0
    fingers_touching: tuple[str, ...] = ()
    normal_force_n: float = 0.0
    holding: bool = False
    crushed: str | None = None


class Simulation:
    """The robot and its scene, stepped in simulated time.

    Parameters
    ----------
    config : RobotConfig
        Physics, motion and grasp settings.
    scenario : Scenario, optional
        The scene; by default the file named by ``config.scenario``.
    camera : CameraConfig, optional
        The video camera's pose (default: the default camera); the
        autonomous mode's perception renders from it so that the marker
        pixels match the stream.
    stream_size : (int, int)
        (width, height) of the video stream the marker pixels refer to
        (the executor's ``video.width`` x ``video.height``).
    """

    def __init__(self, config: RobotConfig, scenario: Scenario | None = None,
                 camera: CameraConfig | None = None,
                 stream_size: tuple[int, int] = (640, 480)) -> None:
        self.config = config
        self.scenario = scenario if scenario is not None else load_scenario(config.scenario)
        self.time = 0.0
        self.steps = 0
        self._cid = -1
        self._twin = -1
        self._egl: int | None = None
        self._periodic: list[_Periodic] = []
        self._task: Task | None = None
        self._task_done: DoneCallback | None = None
        self._posture = Posture.THREE_FINGER
        self._grip = 0
        self._crushed = False
        self._holding = False
        self.last_grasp: GraspReport | None = None
        self.crush_log: list[tuple[float, str, float]] = []  # (time s, object, force N)
        self._state = RobotState()
        self._force_windows: dict[str, ForceWindow] = {}
        self._rest_target: NDArray[np.float64] | None = None
        #: Braked stop after a failed task: (arm q, arm joint velocity, start time).
        self._brake: tuple[NDArray[np.float64], NDArray[np.float64], float] | None = None
        self._last_grip_force = 0.0
        self._state_every = max(1, round(config.physics_hz / config.state_hz))
        self.laser_point: tuple[float, float, float] | None = None  # m, world
        #: Grasp-centre orientation translates keep (xyzw): pointing down, turned
        #: about the vertical by the last autonomous grasp.
        self._tool_orn = np.array([0.0, 0.0, 0.0, 1.0])
        self._grasp_z = 0.0  # grasp-centre height of the last grasp's close, m
        self._camera = camera if camera is not None else CameraConfig()
        self._stream_size = stream_size
        self.scanner: Scanner | None = None
        self.planner: GraspPlanner | None = None
        self._planning_twin: PlanningTwin | None = None
        self._scan_due: float | None = None
        self.scan_failures = 0  # scans that raised (the previous candidates were kept)
        self._box_markers: tuple[Marker, ...] | None = None
        self.last_plan: Plan | None = None
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ set-up

    def _build(self) -> None:
        cfg = self.config
        self._cid = p.connect(p.DIRECT)
        if cfg.render:
            # The EGL plugin must be loaded before any body exists, or the
            # bodies created earlier are not known to the hardware renderer.
            loader = pkgutil.get_loader("eglRenderer")
            if loader is None:
                raise RuntimeError("PyBullet's eglRenderer plugin is not installed")
            self._egl = p.loadPlugin(
                loader.get_filename(), "_eglRendererPlugin", physicsClientId=self._cid
            )
        c = self._cid
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=cfg.dt, numSolverIterations=cfg.solver_iterations,
            solverResidualThreshold=cfg.solver_residual_threshold,
            numSubSteps=0, physicsClientId=c,
        )
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        models = write_models()
        self._build_table(self.scenario)
        base = np.asarray(cfg.base_mm) / 1000.0
        self.robot = p.loadURDF(
            str(models.robot), basePosition=base.tolist(), useFixedBase=True,
            flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c,
        )
        self._index_joints()
        for link in range(-1, p.getNumJoints(self.robot, physicsClientId=c)):
            # Robot links in their own collision group so the laser ray can skip them.
            p.setCollisionFilterGroupMask(self.robot, link, _ROBOT_GROUP, 0xFFFF,
                                          physicsClientId=c)
        for link in self._finger_links:
            p.changeDynamics(self.robot, link, lateralFriction=FINGER_FRICTION,
                             frictionAnchor=1, physicsClientId=c)
        self._twin = p.connect(p.DIRECT)
        self._twin_body = p.loadURDF(
            str(models.kinematic), basePosition=base.tolist(), useFixedBase=True,
            physicsClientId=self._twin,
        )
        self.objects: dict[str, _ObjectBody] = {}
        self.boxes: dict[str, int] = {}
        for box in self.scenario.boxes:
            self.boxes[box.name] = self._make_box(box)
        for obj in self.scenario.objects:
            self.objects[obj.name] = _ObjectBody(obj, self._make_object(obj))
        # Start pose: arm at the start position, hand open in the default posture.
        start = np.asarray(cfg.start_mm) / 1000.0
        q = self._solve_ik(start, self._seed_q(), iterations=30)
        residual = self._twin_error(start)
        if residual * 1000 > cfg.ik_tolerance_mm:
            raise ValueError(f"start_mm {cfg.start_mm} is not reachable "
                             f"(IK residual {residual * 1000:.1f} mm)")
        self.teleport_joints(q)
        self._arm_target = q.copy()
        self._arm_velocity = np.zeros(6)
        self._hand_mode = "shape"
        self._hand_target = self._open_shape(self._posture)
        self._set_hand_joints(self._hand_target)
        self._grip_gain = 0.0
        self._grip_target = 0.0
        self._grip_measured = 0.0
        self._grip_posture: PostureSpec | None = None
        self._hold_angles: dict[tuple[str, tuple[int, ...]], list[float]] = {}
        self._laser_body = p.createMultiBody(
            baseMass=0,
            baseCollisionShapeIndex=-1,
            baseVisualShapeIndex=p.createVisualShape(
                p.GEOM_SPHERE, radius=0.004, rgbaColor=_LASER_RGBA, physicsClientId=c
            ),
            basePosition=[0, 0, -1],
            physicsClientId=c,
        )
        if cfg.autonomous.enabled:
            self._build_autonomous()
        self._update_state()

    def _build_autonomous(self) -> None:
        """Perception, the planning twin and the box markers of the autonomous mode."""
        from telegrasp.executor.perception.scanner import Scanner
        from telegrasp.executor.planner.planner import GraspPlanner
        from telegrasp.executor.planner.twin import PlanningTwin

        auto = self.config.autonomous
        self.scanner = Scanner(self._cid, self.robot, self._camera, self.scenario.table,
                               self.scenario.boxes, auto.perception,
                               stream_size=self._stream_size,
                               hardware=self._egl is not None)
        self._planning_twin = PlanningTwin(self.config.base_mm, self.scenario.table,
                                           self.scenario.boxes)
        self.planner = GraspPlanner(self._planning_twin, auto.planner)
        # A box outside the workspace cannot be named ([A,P] is refused
        # WORKSPACE) and one off the frame cannot be seen: left out; the
        # others keep their fixed numbers.
        boxes = []
        for i, b in enumerate(self.scenario.boxes):
            u, v = self.scanner.project_table_point(
                (b.position_mm[0] / 1000, b.position_mm[1] / 1000, b.size_mm[2] / 2000))
            marker = self._marker(i + 1, u, v, b.position_mm[0], b.position_mm[1])
            if marker is not None:
                boxes.append(marker)
        self._box_markers = tuple(boxes)
        self.rescan()
        # Once more when the objects have come to rest on the table.
        self._scan_due = auto.perception.settle_s

    def _build_table(self, scenario: Scenario) -> None:
        c, t = self._cid, scenario.table
        half = [t.size_mm[0] / 2000, t.size_mm[1] / 2000, t.thickness_mm / 2000]
        self.table = p.createMultiBody(
            baseMass=0,
            baseCollisionShapeIndex=p.createCollisionShape(
                p.GEOM_BOX, halfExtents=half, physicsClientId=c),
            baseVisualShapeIndex=p.createVisualShape(
                p.GEOM_BOX, halfExtents=half, rgbaColor=t.rgba, physicsClientId=c),
            basePosition=[0, 0, -half[2]],
            physicsClientId=c,
        )
        p.changeDynamics(self.table, -1, lateralFriction=t.friction, frictionAnchor=1,
                         physicsClientId=c)

    def _make_box(self, box: BoxSpec) -> int:
        """An open-topped box: a floor and four walls in one static body."""
        c = self._cid
        sx, sy, h = (v / 1000 for v in box.size_mm)
        w = box.wall_mm / 1000
        parts = [  # (half extents, centre)
            ([sx / 2, sy / 2, w / 2], [0, 0, w / 2]),
            ([w / 2, sy / 2, h / 2], [sx / 2 - w / 2, 0, h / 2]),
            ([w / 2, sy / 2, h / 2], [-sx / 2 + w / 2, 0, h / 2]),
            ([sx / 2, w / 2, h / 2], [0, sy / 2 - w / 2, h / 2]),
            ([sx / 2, w / 2, h / 2], [0, -sy / 2 + w / 2, h / 2]),
        ]
        n = len(parts)
        col = p.createCollisionShapeArray(
            [p.GEOM_BOX] * n, halfExtents=[e for e, _ in parts],
            collisionFramePositions=[o for _, o in parts], physicsClientId=c)
        vis = p.createVisualShapeArray(
            [p.GEOM_BOX] * n, halfExtents=[e for e, _ in parts],
            visualFramePositions=[o for _, o in parts], rgbaColors=[box.rgba] * n,
            physicsClientId=c)
        x, y = (v / 1000 for v in box.position_mm)
        body = p.createMultiBody(0, col, vis, basePosition=[x, y, 0.0], physicsClientId=c)
        p.changeDynamics(body, -1, lateralFriction=0.6, physicsClientId=c)
        return body

    @staticmethod
    def _cup_vertices(top_r: float, bottom_r: float, height: float,
                      squash: NDArray[np.float64] | None = None, factor: float = 1.0,
                      n: int = 20) -> list[list[float]]:
        """Vertices of a tapered cup (centred on its mid-height), optionally squashed.

        ``squash`` is a horizontal unit direction in the cup's frame along
        which the shape is scaled by ``factor`` (the crushed cup).
        """
        verts = []
        for z, r in ((-height / 2, bottom_r), (height / 2, top_r)):
            for k in range(n):
                a = 2 * math.pi * k / n
                v = np.array([r * math.cos(a), r * math.sin(a), z])
                if squash is not None:
                    v = v - (1 - factor) * np.dot(v, squash) * squash
                verts.append(v.tolist())
        return verts

    def _object_shapes(self, obj: ObjectSpec, squash: NDArray[np.float64] | None = None
                       ) -> tuple[int, int]:
        c = self._cid
        s = [v / 1000 for v in obj.size_mm]
        rgba = list(obj.rgba)
        if obj.shape == "box":
            half = [v / 2 for v in s]
            return (p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c),
                    p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba,
                                        physicsClientId=c))
        if obj.shape == "cylinder":
            r, h = s
            return (p.createCollisionShape(p.GEOM_CYLINDER, radius=r, height=h,
                                           physicsClientId=c),
                    p.createVisualShape(p.GEOM_CYLINDER, radius=r, length=h, rgbaColor=rgba,
                                        physicsClientId=c))
        if obj.shape == "sphere":
            (r,) = s
            return (p.createCollisionShape(p.GEOM_SPHERE, radius=r, physicsClientId=c),
                    p.createVisualShape(p.GEOM_SPHERE, radius=r, rgbaColor=rgba,
                                        physicsClientId=c))
        if obj.shape == "mug":
            r, h = s
            handle_half = [0.006, 0.008, 0.3 * h]
            handle_at = [r + 0.012, 0, 0]
            col = p.createCollisionShapeArray(
                [p.GEOM_CYLINDER, p.GEOM_BOX], radii=[r, 0], lengths=[h, 0],
                halfExtents=[[0, 0, 0], handle_half],
                collisionFramePositions=[[0, 0, 0], handle_at], physicsClientId=c)
            vis = p.createVisualShapeArray(
                [p.GEOM_CYLINDER, p.GEOM_BOX], radii=[r, 0], lengths=[h, 0],
                halfExtents=[[0, 0, 0], handle_half],
                visualFramePositions=[[0, 0, 0], handle_at], rgbaColors=[rgba, rgba],
                physicsClientId=c)
            return col, vis
        if obj.shape == "cup":
            top, bottom, h = s
            factor = 0.45 if squash is not None else 1.0
            height = h * (0.85 if squash is not None else 1.0)
            verts = self._cup_vertices(top, bottom, height, squash, factor)
            return (p.createCollisionShape(p.GEOM_MESH, vertices=verts, physicsClientId=c),
                    p.createVisualShape(p.GEOM_MESH, vertices=verts,
                                        indices=self._cup_indices(len(verts) // 2),
                                        rgbaColor=rgba, physicsClientId=c))
        raise ValueError(f"no primitive shape for {obj.shape!r}")

    @staticmethod
    def _cup_indices(n: int) -> list[int]:
        """Triangles of the cup's side wall and bottom (open top), both faces.

        Each triangle is listed twice, outward and inward facing: renderers
        cull back faces, and a one-sided open cup would show the table through
        its opening instead of its inner wall and bottom (to the eye and to a
        depth image).
        """
        idx: list[int] = []
        for k in range(n):
            a, b = k, (k + 1) % n
            idx += [a, b, n + b, a, n + b, n + a]
        for k in range(1, n - 1):
            idx += [0, k + 1, k]
        return idx + [v for t in range(0, len(idx), 3) for v in (idx[t], idx[t + 2], idx[t + 1])]

    def _make_object(self, obj: ObjectSpec, position: NDArray[np.float64] | None = None,
                     orientation: tuple[float, ...] | None = None,
                     squash: NDArray[np.float64] | None = None) -> int:
        c = self._cid
        orn = orientation if orientation is not None else p.getQuaternionFromEuler(
            [math.radians(a) for a in obj.rpy_deg])
        if obj.shape == "urdf":
            assert obj.urdf is not None
            body = p.loadURDF(obj.urdf, basePosition=[0, 0, 1], baseOrientation=orn,
                              globalScaling=obj.scale, physicsClientId=c)
            p.changeDynamics(body, -1, mass=obj.mass_kg, physicsClientId=c)
            p.changeVisualShape(body, -1, rgbaColor=list(obj.rgba), physicsClientId=c)
        else:
            col, vis = self._object_shapes(obj, squash)
            body = p.createMultiBody(obj.mass_kg, col, vis, basePosition=[0, 0, 1],
                                     baseOrientation=orn, physicsClientId=c)
        p.changeDynamics(body, -1, lateralFriction=obj.friction, rollingFriction=1e-4,
                         spinningFriction=1e-3, frictionAnchor=1, physicsClientId=c)
        if position is None:
            pos = np.asarray(obj.position_mm, dtype=float) / 1000
            if len(pos) == 2:
                # Set down so the lowest point touches the table (0.5 mm gap).
                lo, _ = p.getAABB(body, -1, physicsClientId=c)
                base, _ = p.getBasePositionAndOrientation(body, physicsClientId=c)
                pos = np.array([pos[0], pos[1], base[2] - lo[2] + 0.0005])
                p.resetBasePositionAndOrientation(body, pos.tolist(), orn, physicsClientId=c)
                # The bounding box of a turned mesh is its own box turned, which
                # reaches lower than the mesh: set down by it alone, a blob would
                # drop by centimetres at start.
                shapes = p.getCollisionShapeData(body, -1, physicsClientId=c)
                if any(sh[2] == p.GEOM_MESH for sh in shapes):
                    gaps = [pt[8] for pt in p.getClosestPoints(body, self.table, 0.5,
                                                               physicsClientId=c)]
                    if gaps:
                        pos[2] -= min(gaps) - 0.0005
            position = pos
        p.resetBasePositionAndOrientation(body, position.tolist(), orn, physicsClientId=c)
        return body

    def _index_joints(self) -> None:
        c, r = self._cid, self.robot
        names: dict[str, int] = {}
        links: dict[str, int] = {}
        for i in range(p.getNumJoints(r, physicsClientId=c)):
            info = p.getJointInfo(r, i, physicsClientId=c)
            names[info[1].decode()] = i
            links[info[12].decode()] = i
        self._arm_joints = [names[j.name] for j in ARM_JOINTS]
        self._arm_effort = [j.effort for j in ARM_JOINTS]
        self._grasp_link = links["grasp_centre"]
        self._palm_link = links["palm"]
        self._spread = {"f1": names["f1_spread_joint"], "f2": names["f2_spread_joint"]}
        self._flex = {f: [names[f"{f}_{k}_joint"] for k in FLEX_NAMES] for f in FINGERS}
        self._link_finger = {
            links[f"{f}_{k}"]: f for f in FINGERS for k in FLEX_NAMES
        }
        self._finger_links = list(self._link_finger)
        self._effort = {"f1": FINGER_EFFORT, "f2": FINGER_EFFORT, "thumb": THUMB_EFFORT}
        # Jacobian columns: PyBullet orders them by movable joint.
        movable = [i for i in range(p.getNumJoints(r, physicsClientId=c))
                   if p.getJointInfo(r, i, physicsClientId=c)[2] != p.JOINT_FIXED]
        self._movable = movable
        self._col = {j: k for k, j in enumerate(movable)}

    # --------------------------------------------------------------- kinematics

    def _seed_q(self) -> NDArray[np.float64]:
        """A comfortable elbow-up configuration to start inverse kinematics from."""
        return np.array([0.0, -0.3, 1.9, -0.05, math.pi / 2, 0.0])

    def _solve_ik(self, target: NDArray[np.float64], seed: NDArray[np.float64],
                  iterations: int = 3, orientation: NDArray[np.float64] | None = None
                  ) -> NDArray[np.float64]:
        """Joint angles (6,) putting the grasp centre at ``target`` (m), pointing down.

        Solved on the kinematic twin, so the live arm is not disturbed.  Each
        round re-seeds PyBullet's damped least squares from the previous
        answer, which converges to far below a millimetre.
        """
        t, b = self._twin, self._twin_body
        orn = list(self._tool_orn if orientation is None else orientation)
        q = np.asarray(seed, dtype=float)
        for _ in range(iterations):
            for i, qi in enumerate(q):
                p.resetJointState(b, i, float(qi), physicsClientId=t)
            q = np.array(p.calculateInverseKinematics(
                b, self._grasp_link_twin, target.tolist(), orn,
                maxNumIterations=100, residualThreshold=1e-7, physicsClientId=t))[:6]
        for i, qi in enumerate(q):
            p.resetJointState(b, i, float(qi), physicsClientId=t)
        return q

    @property
    def _grasp_link_twin(self) -> int:
        # Same link order as the live model up to the palm: joints 0-5 arm,
        # 6 flange, 7 palm, 8 grasp centre.
        return 8

    def _twin_error(self, target: NDArray[np.float64],
                    orientation: NDArray[np.float64] | None = None) -> float:
        """Position error (m) of the twin's grasp centre; inf if it is tilted > 1 deg.

        The orientation is compared with ``orientation`` (default: the tool
        orientation translates keep, pointing down, turned by the last
        autonomous grasp's yaw).
        """
        ls = p.getLinkState(self._twin_body, self._grasp_link_twin,
                            computeForwardKinematics=True, physicsClientId=self._twin)
        want = np.asarray(self._tool_orn if orientation is None else orientation)
        tilt = 2 * math.acos(min(1.0, abs(float(np.dot(ls[5], want)))))
        if tilt > math.radians(1.0):
            return math.inf
        return float(np.linalg.norm(np.asarray(ls[4]) - target))

    # ------------------------------------------------------------- measurement

    def arm_q(self) -> NDArray[np.float64]:
        """Arm joint angles, shape (6,), rad."""
        states = p.getJointStates(self.robot, self._arm_joints, physicsClientId=self._cid)
        return np.array([s[0] for s in states])

    def grasp_centre(self) -> NDArray[np.float64]:
        """Grasp-centre position in the table frame, shape (3,), m."""
        ls = p.getLinkState(self.robot, self._grasp_link, computeForwardKinematics=True,
                            physicsClientId=self._cid)
        return np.asarray(ls[4])

    def grasp_centre_pose(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Grasp-centre position (3,) m and orientation quaternion (4,) xyzw."""
        ls = p.getLinkState(self.robot, self._grasp_link, computeForwardKinematics=True,
                            physicsClientId=self._cid)
        return np.asarray(ls[4]), np.asarray(ls[5])

    def grasp_centre_velocity(self) -> NDArray[np.float64]:
        """Grasp-centre linear velocity in the table frame, shape (3,), m/s."""
        ls = p.getLinkState(self.robot, self._grasp_link, computeLinkVelocity=True,
                            computeForwardKinematics=True, physicsClientId=self._cid)
        return np.asarray(ls[6])

    def object_pose(self, name: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Position (3,) m and orientation (4,) of object ``name`` (current body)."""
        pos, orn = p.getBasePositionAndOrientation(self.objects[name].body,
                                                   physicsClientId=self._cid)
        return np.asarray(pos), np.asarray(orn)

    def fingertips(self, fingers: tuple[str, ...] = FINGERS) -> NDArray[np.float64]:
        """Positions of the distal links of ``fingers``, shape (n, 3), m (world)."""
        states = p.getLinkStates(self.robot, [self._flex[f][2] for f in fingers],
                                 computeForwardKinematics=True, physicsClientId=self._cid)
        return np.array([s[4] for s in states])

    def object_crushed(self, name: str) -> bool:
        """Whether object ``name`` has been crushed."""
        return self.objects[name].crushed

    def _finger_contacts(self) -> dict[str, _FingerContact]:
        """Contact sensor reading per touching finger (fingers without contact absent)."""
        acc: dict[str, list[tuple[NDArray[np.float64], NDArray[np.float64], float, int, int]]]
        acc = {}
        for cp in p.getContactPoints(bodyA=self.robot, physicsClientId=self._cid):
            finger = self._link_finger.get(cp[3])
            if finger is None or cp[2] == self.robot:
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
            out[finger] = _FingerContact(
                point=(pts * weights[:, None]).sum(axis=0) / weights.sum(),
                normal=nrm, force=float(forces.sum()), link=best,
                bodies={b for *_, b in items},
            )
        return out

    def _held_body(self, contacts: dict[str, _FingerContact]) -> int | None:
        """A movable body touched by at least two fingers, else ``None``."""
        counts: dict[int, int] = {}
        for fc in contacts.values():
            for b in fc.bodies:
                counts[b] = counts.get(b, 0) + 1
        for b, n in sorted(counts.items(), key=lambda kv: -kv[1]):
            if n >= 2 and p.getDynamicsInfo(b, -1, physicsClientId=self._cid)[0] > 0:
                return b
        return None

    # ------------------------------------------------------------------ control

    def teleport_joints(self, q: NDArray[np.float64]) -> None:
        """Put the arm at joint angles ``q`` (6,) at rest (scene set-up only)."""
        for j, qi in zip(self._arm_joints, q, strict=False):
            p.resetJointState(self.robot, j, float(qi), 0.0, physicsClientId=self._cid)
        self._arm_target = np.asarray(q, dtype=float).copy()
        self._arm_velocity = np.zeros(6)
        self._brake = None
        self._rest_target = None

    def teleport(self, position_mm: tuple[float, float, float]) -> None:
        """Put the grasp centre at ``position_mm`` at rest (test and benchmark set-up).

        Raises
        ------
        ValueError
            When the position cannot be reached.
        """
        target = np.asarray(position_mm, dtype=float) / 1000
        q = self._solve_ik(target, self.arm_q(), iterations=20)
        if self._twin_error(target) * 1000 > self.config.ik_tolerance_mm:
            raise ValueError(f"{position_mm} mm is not reachable")
        self.teleport_joints(q)
        # translations measure from the commanded point, not the solved one (a
        # 1e-5 mm IK residual put a step to the workspace's edge outside it)
        self._rest_target = np.asarray(position_mm, dtype=float).copy()
        self._update_state()

    def _open_shape(self, posture: Posture) -> dict[int, float]:
        spec = POSTURES[posture]
        shape = {self._spread["f1"]: spec.spread[0], self._spread["f2"]: spec.spread[1]}
        for f in FINGERS:
            for j, a in zip(self._flex[f], spec.open_shape[f], strict=False):
                shape[j] = a
        return shape

    def _set_hand_joints(self, shape: dict[int, float]) -> None:
        for j, a in shape.items():
            p.resetJointState(self.robot, j, a, 0.0, physicsClientId=self._cid)

    def _hand_joint_q(self, joints: list[int]) -> NDArray[np.float64]:
        return np.array([s[0] for s in p.getJointStates(self.robot, joints,
                                                         physicsClientId=self._cid)])

    def _apply_arm(self) -> None:
        p.setJointMotorControlArray(
            self.robot, self._arm_joints, p.POSITION_CONTROL,
            targetPositions=self._arm_target.tolist(),
            targetVelocities=self._arm_velocity.tolist(),
            forces=self._arm_effort, positionGains=[0.4] * 6, velocityGains=[1.0] * 6,
            physicsClientId=self._cid,
        )

    def _apply_hand_shape(self, shape: dict[int, float]) -> None:
        joints = list(shape)
        forces = [SPREAD_EFFORT if j in self._spread.values() else
                  self._effort[self._joint_finger(j)] for j in joints]
        p.setJointMotorControlArray(
            self.robot, joints, p.POSITION_CONTROL, targetPositions=[shape[j] for j in joints],
            forces=forces, positionGains=[0.3] * len(joints), physicsClientId=self._cid)

    def _joint_finger(self, joint: int) -> str:
        for f, js in self._flex.items():
            if joint in js:
                return f
        raise KeyError(joint)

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
        joints = self._flex[finger]
        q = self._hand_joint_q(joints)
        effort = self._effort[finger]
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
            self.robot, joints, p.POSITION_CONTROL, targetPositions=targets, forces=forces,
            physicsClientId=self._cid)

    def _close_finger(self, finger: str, spec: PostureSpec, q0: NDArray[np.float64]) -> None:
        """One step of the guarded close for ``finger`` (soft, toward first contact).

        The proximal joint closes at the posture's velocity with the guard
        torque; with a synergy the other joints follow it stiffly by the
        posture's velocity ratios, so the finger's shape (a vertical pad in the
        parallel posture) is exact when it touches and the contact is
        face-on rather than on an edge.
        """
        joints = self._flex[finger]
        vel = spec.close_velocity[finger]
        guard = self._guard(spec, finger)
        if spec.grip_synergy is None or abs(vel[0]) < 1e-9:
            p.setJointMotorControlArray(
                self.robot, joints, p.VELOCITY_CONTROL, targetVelocities=list(vel),
                forces=[guard] * 3, physicsClientId=self._cid)
            return
        q_prox = self._hand_joint_q(joints[:1])[0]
        moved = q_prox - q0[0]
        targets = [float(np.clip(q0[k] + vel[k] / vel[0] * moved, *FLEX_LIMITS[k]))
                   for k in (1, 2)]
        p.setJointMotorControl2(self.robot, joints[0], p.VELOCITY_CONTROL,
                                targetVelocity=vel[0], force=guard, physicsClientId=self._cid)
        p.setJointMotorControlArray(
            self.robot, joints[1:], p.POSITION_CONTROL, targetPositions=targets,
            forces=[self._effort[finger]] * 2, physicsClientId=self._cid)

    def _guard(self, spec: PostureSpec, finger: str) -> float:
        """Guarded-close torque of ``finger``: the thumb opposing two fingers gets more."""
        share = spec.torque_share.get(finger, 1.0)
        return self.config.guard_torque_nm * share

    def _hold_spread(self, spec: PostureSpec) -> None:
        p.setJointMotorControlArray(
            self.robot, [self._spread["f1"], self._spread["f2"]], p.POSITION_CONTROL,
            targetPositions=list(spec.spread), forces=[SPREAD_EFFORT] * 2,
            physicsClientId=self._cid)

    def _apply_grip(self, contacts: dict[str, _FingerContact]) -> float:
        """One update of the balancing law; returns the measured summed normal force (N)."""
        spec = self._grip_posture
        assert spec is not None
        c = self._cid
        self._hold_spread(spec)
        touching = [f for f in spec.active if f in contacts]
        measured = sum(contacts[f].force for f in touching)
        if len(touching) < 2:
            # Nothing to balance against: keep pressing gently along the closing motion.
            for f in spec.active:
                vel = spec.close_velocity[f]
                p.setJointMotorControlArray(
                    self.robot, self._flex[f], p.VELOCITY_CONTROL,
                    targetVelocities=[0.5 * v for v in vel],
                    forces=[self._guard(spec, f)] * 3, physicsClientId=c)
            return measured
        points = np.array([contacts[f].point for f in touching])
        normals = np.array([contacts[f].normal for f in touching])
        # Contact forces jump from step to step; regulate on a 20 ms mean.
        self._grip_measured += (measured - self._grip_measured) * min(
            1.0, self.config.dt / 0.02)
        if self._grip_gain <= 0:
            spread = np.linalg.norm(points - points.mean(axis=0), axis=1).sum()
            self._grip_gain = self._grip_target / max(spread, 1e-3)
            self._grip_measured = self._grip_target
        else:
            self._grip_gain = hand_law.regulate_gain(self._grip_gain, self._grip_target,
                                                     self._grip_measured)
        forces = hand_law.balance_forces(points, normals, self._grip_gain)
        q_all = [s[0] for s in p.getJointStates(self.robot, self._movable, physicsClientId=c)]
        zeros = [0.0] * len(q_all)
        for f, force in zip(touching, forces, strict=False):
            fc = contacts[f]
            ls = p.getLinkState(self.robot, fc.link, physicsClientId=c)
            com, orn = np.asarray(ls[0]), ls[1]
            rot = np.asarray(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
            local = rot.T @ (fc.point - com)
            jac_t, _ = p.calculateJacobian(self.robot, fc.link, local.tolist(), q_all, zeros,
                                           zeros, physicsClientId=c)
            jac = np.asarray(jac_t)[:, [self._col[j] for j in self._flex[f]]]  # (3, 3)
            self._press(f, spec, jac, force)
        for f in spec.active:
            if f not in contacts:
                vel = spec.close_velocity[f]
                p.setJointMotorControlArray(
                    self.robot, self._flex[f], p.VELOCITY_CONTROL,
                    targetVelocities=[0.5 * v for v in vel],
                    forces=[self._guard(spec, f)] * 3, physicsClientId=c)
        return measured

    # ------------------------------------------------------------------ stepping

    def add_periodic(self, hz: float, fn: PeriodicFn) -> PeriodicFn:
        """Call ``fn(client_id, sim_time)`` every ``1/hz`` s of simulated time.

        It runs on the thread that steps the simulation, after a physics step,
        so it may call PyBullet on ``client_id`` (to render a camera image).
        Returns ``fn`` as the handle for :meth:`remove_periodic`.
        """
        if hz <= 0:
            raise ValueError(f"hz must be positive, got {hz}")
        self._periodic.append(_Periodic(1.0 / hz, self.time, fn))
        return fn

    def remove_periodic(self, fn: PeriodicFn) -> None:
        """Stop calling ``fn``."""
        self._periodic = [h for h in self._periodic if h.fn is not fn]

    @property
    def client_id(self) -> int:
        """The live PyBullet client (only for the stepping thread)."""
        return self._cid

    @property
    def busy(self) -> bool:
        """A command is running."""
        return self._task is not None

    def _hold_after_failure(self) -> None:
        """A task ended itself or failed: brake the arm to rest, keep the grip; the next
        translate measures from where the arm comes to rest."""
        self._freeze(brake=True)
        self._rest_target = None

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps (controllers, physics, task, hooks)."""
        for _ in range(n):
            if self._brake is not None:
                self._brake_tick()
            self._apply_arm()
            if self._hand_mode == "grip":
                # The balancing law runs whenever the hand grips, with or
                # without a command (carrying an object to the box, after a stop).
                self._grip_tick()
            if self._task is not None:
                try:
                    next(self._task)
                except StopIteration as stop:
                    self._finish(stop.value)
                except _TaskAbort as abort:
                    # The task has ended itself (the generator is finished).
                    log.warning("command ended %s: %s", abort.reason, abort.detail)
                    self._hold_after_failure()
                    self._finish(Outcome(False, abort.reason, abort.detail))
                except Exception as exc:
                    # A bug in a task (the planner runs inside one) must not
                    # end the physics thread: hold, keep the grip, report it.
                    log.exception("command failed inside the robot; holding")
                    self._hold_after_failure()
                    self._finish(Outcome(False, "INTERNAL", f"{type(exc).__name__}: {exc}"))
            p.stepSimulation(physicsClientId=self._cid)
            self.steps += 1
            self.time = self.steps * self.config.dt
            self._check_crush()
            if (self._scan_due is not None and self._task is None
                    and self.time + 1e-9 >= self._scan_due):
                self.rescan()
                self._update_state()
            elif self.steps % self._state_every == 0:
                self._update_state()
            for h in self._periodic:
                if self.time + 1e-9 >= h.next_time:
                    h.next_time += h.period
                    if h.next_time <= self.time:  # fell far behind: do not burst
                        h.next_time = self.time + h.period
                    try:
                        h.fn(self._cid, self.time)
                    except Exception:
                        # A broken hook (a camera) must not stop the robot.
                        h.failures += 1
                        if h.failures == 1 or h.failures % 100 == 0:
                            log.exception("periodic hook %r failed (%d times)", h.fn,
                                          h.failures)

    def run_for(self, seconds: float) -> None:
        """Advance ``seconds`` of simulated time."""
        self.step(max(0, round(seconds / self.config.dt)))

    def run_until_idle(self, timeout_s: float = 10.0) -> bool:
        """Step until no command runs (True) or ``timeout_s`` of sim time passed (False)."""
        end = self.time + timeout_s
        while self._task is not None and self.time < end:
            self.step()
        return self._task is None

    # ------------------------------------------------------------------ commands

    def start(self, command: Command, on_done: DoneCallback | None = None) -> str | None:
        """Validate and start ``command``; ``None`` if accepted, else a reason code.

        ``on_done`` is called exactly once, from :meth:`step` (or at once for
        ``Stop``), when an accepted command ends.  A refused command changes
        nothing.
        """
        done = on_done or (lambda _o: None)
        if isinstance(command, Stop):
            self.halt("STOPPED", "stop command")
            done(Outcome(True, None, "stopped"))
            return None
        if self._task is not None:
            return "BUSY"
        task: Task
        if isinstance(command, Translate):
            refusal, planned = self._plan_translate(command)
            if refusal is not None or planned is None:
                return refusal
            task = planned
        elif isinstance(command, Grasp):
            task = self._grasp_task(command)
        elif isinstance(command, Release):
            task = self._release_task(command.posture)
        elif isinstance(command, (AutoGrasp, AutoPlace)):
            # The autonomous mode (PROTOCOL.md §2.1); refused as a whole when
            # it is switched off, and nothing moves on a refusal.
            if self.scanner is None or self.planner is None:
                return "UNSUPPORTED"
            if isinstance(command, AutoGrasp):
                # The grasp opens the hand to its pre-shape: refuse rather
                # than drop what the hand holds.
                if self._holding:
                    return "HOLDING"
                cand = self.scanner.candidate(command.obj)
                if cand is None:
                    log.info("refused %s: candidates are %s", command,
                             [c.id for c in self.scanner.candidates])
                    return "NO_OBJECT"
                where = self._outside_xy(cand.x_mm, cand.y_mm)
                if where is not None:
                    log.info("refused %s: candidate centre %s", command, where)
                    return "WORKSPACE"
                task = self._auto_grasp_task(cand)
            else:
                if not 1 <= command.box <= len(self.scenario.boxes):
                    return "NO_BOX"
                box = self.scenario.boxes[command.box - 1]
                where = self._outside_xy(*box.position_mm[:2])
                if where is not None:
                    log.info("refused %s: box %s centre %s", command, box.name, where)
                    return "WORKSPACE"
                if not self._holding:
                    return "NOT_HOLDING"
                task = self._auto_place_task(box)
        else:  # pragma: no cover - Command is a closed union
            raise TypeError(f"not a command: {command!r}")
        self._brake = None
        self._task, self._task_done = task, done
        self._update_state()
        return None

    def halt(self, reason: str, detail: str) -> None:
        """Stop motion at once and keep the grip; the running command ends with ``reason``.

        The next translate measures from where the arm stopped, not from the
        target the halted motion was heading for (which made a [z,+10] after a
        halted [x,+100] jump back along x).
        """
        self._freeze()
        self._rest_target = None
        if self._task is not None:
            self._task.close()
            self._finish(Outcome(False, reason, detail))

    def _freeze(self, brake: bool = False) -> None:
        """Hold the arm and the open or closing hand where they are; a grip keeps gripping.

        With ``brake`` the arm is not stopped dead but slowed to rest from its
        current joint velocities over ``_BRAKE_S`` (a linear ramp; about
        19 mm at the autonomous mode's peak speed of 375 mm/s): a dead stop
        at full carry speed shook the cube out of the level-1 grip.
        """
        self._brake = None
        if brake:
            q = self.arm_q()
            states = p.getJointStates(self.robot, self._arm_joints, physicsClientId=self._cid)
            self._brake = (q, np.array([st[1] for st in states]), self.time)
            self._brake_tick()
        else:
            self._arm_target = self.arm_q()
            self._arm_velocity = np.zeros(6)
        if self._hand_mode == "grip" and self._grip_posture is None:
            # Between a grip and a release (a task failed there): hold the
            # fingers where they are.
            self._hand_mode = "close"
        if self._hand_mode == "close":
            # Mid-close: freeze the fingers where they are.
            joints = [self._spread["f1"], self._spread["f2"]] + [
                j for f in FINGERS for j in self._flex[f]]
            self._hand_target = dict(zip(joints, self._hand_joint_q(joints), strict=False))
            self._hand_mode = "shape"
            self._apply_hand_shape(self._hand_target)
        elif self._hand_mode == "shape":
            joints = list(self._hand_target)
            self._hand_target = dict(zip(joints, self._hand_joint_q(joints), strict=False))
            self._apply_hand_shape(self._hand_target)
        # "grip" keeps balancing: the object stays held.

    def _brake_tick(self) -> None:
        """Arm targets of the braked stop (see :meth:`_freeze`) at the current time."""
        assert self._brake is not None
        q0, v0, t0 = self._brake
        tau = min(self.time - t0, _BRAKE_S)
        self._arm_target = q0 + v0 * (tau - tau * tau / (2 * _BRAKE_S))
        self._arm_velocity = v0 * (1.0 - tau / _BRAKE_S)
        if tau >= _BRAKE_S:
            self._brake = None

    def _finish(self, outcome: Outcome) -> None:
        done = self._task_done
        self._task, self._task_done = None, None
        if self.scanner is not None:
            self._scan_due = self.time + self.config.autonomous.perception.settle_s
        self._update_state()
        if done is not None:
            done(outcome)

    def _plan_translate(self, cmd: Translate) -> tuple[str | None, Task | None]:
        cfg = self.config
        start = self.grasp_centre()
        # Measure from where the arm is meant to be (its last target) so that
        # steps do not accumulate tracking error.
        base = np.asarray(self._state_target_mm(), dtype=float)
        target_mm = base.copy()
        target_mm[_AXIS[cmd.axis.value]] += cmd.mm
        # a target within 1 mm of the workspace's edge (tracking error after a grasp's
        # ascent, IK residuals) is put on the edge rather than refused
        lo, hi = np.asarray(cfg.workspace_min_mm), np.asarray(cfg.workspace_max_mm)
        near = (target_mm >= lo - 1.0) & (target_mm <= hi + 1.0)
        target_mm = np.where(near, np.clip(target_mm, lo, hi), target_mm)
        where = outside_workspace(target_mm.tolist(), cfg.workspace_min_mm, cfg.workspace_max_mm)
        if where is not None:
            log.info("refused %s: %s", cmd, where)
            return "WORKSPACE", None
        target = target_mm / 1000
        q_goal = self._solve_ik(target, self._arm_target, iterations=6)
        err = self._twin_error(target)
        if err * 1000 > cfg.ik_tolerance_mm:
            log.info("refused %s: IK residual %.1f mm", cmd, err * 1000)
            return "IK_MISS", None
        return None, self._translate_task(start, target, q_goal)

    def _state_target_mm(self) -> NDArray[np.float64]:
        """Where the grasp centre should be at rest (the last commanded point), mm."""
        if self._rest_target is None:
            self._rest_target = self.grasp_centre() * 1000
        return self._rest_target

    def _translate_task(self, start: NDArray[np.float64], target: NDArray[np.float64],
                        q_goal: NDArray[np.float64]) -> Task:
        cfg = self.config
        yield from self._move_arm(start, target, cfg.move_duration_s)
        # Settle until within tolerance, within the 1 s budget.
        self._arm_target, self._arm_velocity = q_goal, np.zeros(6)
        deadline = self.time + max(0.0, 1.0 - cfg.move_duration_s - 2 * cfg.dt)
        while True:
            err = float(np.linalg.norm(self.grasp_centre() - target)) * 1000
            if err <= cfg.move_tolerance_mm * 0.5 or self.time >= deadline:
                break
            yield
        self._rest_target = target * 1000
        if err > cfg.move_tolerance_mm:
            return Outcome(False, "BLOCKED", f"ended {err:.1f} mm from the target")
        return Outcome(True, None, f"reached within {err:.2f} mm")

    def _move_arm(self, start: NDArray[np.float64], target: NDArray[np.float64],
                  duration: float, orientation: NDArray[np.float64] | None = None,
                  guard: bool = False) -> Generator[None, None, None]:
        """Track the straight line with IK every ``ik_every_steps`` steps.

        Between two IK solutions the joint targets are interpolated linearly
        step by step.  Jumping the target straight to the solution 4 steps
        ahead makes the position servo rush there in a step or two and then
        wait: the hand's speed becomes a sawtooth with peaks at about 4 times
        the mean, and a held object feels accelerations of several g at 60 Hz,
        which a moderate grip cannot hold (objects slid out during the ascent).

        With ``guard``, a point of the line that inverse kinematics misses by
        more than ``ik_tolerance_mm`` (after a second, longer solve) raises
        :class:`_TaskAbort` ``IK_MISS`` before the arm is sent toward it.
        """
        cfg = self.config
        t0 = self.time
        every = cfg.ik_every_steps
        h = every * cfg.dt
        q_from = self._arm_target.copy()
        q_next = q_from
        v_from = v_next = self._arm_velocity.copy()
        k = 0
        while self.time - t0 < duration:
            j = k % every
            if j == 0:
                q_from, v_from = q_next, v_next
                ahead = self.time - t0 + h
                goal = line_point(start, target, ahead, duration)
                q_next = self._solve_ik(goal, q_from, iterations=2, orientation=orientation)
                if guard and self._twin_error(goal, orientation) * 1000 > cfg.ik_tolerance_mm:
                    q_next = self._solve_ik(goal, q_from, iterations=8, orientation=orientation)
                    err = self._twin_error(goal, orientation) * 1000
                    if err > cfg.ik_tolerance_mm:
                        raise _TaskAbort("IK_MISS", f"{np.round(goal * 1000, 1).tolist()} mm "
                                         f"on the way is not reachable (IK residual "
                                         f"{err:.1f} mm); held there")
                v_next = (q_next - q_from) / h
            s = (j + 1) / every
            self._arm_target = q_from + (q_next - q_from) * s
            self._arm_velocity = v_from + (v_next - v_from) * s
            k += 1
            yield

    def _grasp_task(self, cmd: Grasp, spec: PostureSpec | None = None) -> Task:
        """Blind grasp ``cmd``; ``spec`` replaces the posture's (the hand is then pre-shaped)."""
        cfg = self.config
        preshaped = spec is not None
        spec = spec if spec is not None else POSTURES[cmd.posture]
        self._crushed = False
        report = GraspReport(cmd.posture, cmd.level, cfg.max_grip_force_n * cmd.force_fraction)
        self.last_grasp = report
        self._grip = cmd.level
        # 1. Pre-shape if the hand is not open in this posture already.
        if not preshaped and (self._posture is not cmd.posture or self._hand_mode != "shape"):
            yield from self._shape_to(self._open_shape(cmd.posture), 0.4)
        self._posture = cmd.posture
        # 2. Guarded close.
        self._hand_mode = "close"
        held_at: dict[str, list[float]] = {}
        t0 = self.time
        still = {f: 0 for f in spec.active}
        prev_q = {f: self._hand_joint_q(self._flex[f]) for f in spec.active}
        start_q = {f: q.copy() for f, q in prev_q.items()}
        while True:
            contacts = self._finger_contacts()
            at_limit = {}
            for f in spec.active:
                q = self._hand_joint_q(self._flex[f])
                moving = np.abs(q - prev_q[f]).max() > 1e-4
                still[f] = 0 if moving else still[f] + 1
                prev_q[f] = q
                closed = all(
                    (v <= 0 or qi >= hi - 0.05) and (v >= 0 or qi <= lo + 0.05)
                    for qi, v, (lo, hi) in zip(q, spec.close_velocity[f], FLEX_LIMITS,
                                               strict=True))
                at_limit[f] = closed or (self.time - t0 > 0.25 and still[f] > 24)
            actions, done = hand_law.guarded_close_step(
                spec.active, {f: f in contacts for f in spec.active}, at_limit)
            self._hold_spread(spec)
            for f, act in actions.items():
                if act is FingerAction.CLOSE:
                    self._close_finger(f, spec, start_q[f])
                    held_at.pop(f, None)
                else:
                    q_hold = held_at.setdefault(f, self._hand_joint_q(self._flex[f]).tolist())
                    p.setJointMotorControlArray(
                        self.robot, self._flex[f], p.POSITION_CONTROL, targetPositions=q_hold,
                        forces=[self._guard(spec, f)] * 3, physicsClientId=self._cid)
            if done or self.time - t0 > cfg.close_timeout_s:
                break
            yield
        # 3. Balance and ramp the force to the level's target.
        self._hand_mode = "grip"
        self._grip_posture = spec
        self._grip_gain = 0.0
        self._grip_measured = 0.0
        self._hold_angles = {}
        t1 = self.time
        while self.time - t1 < cfg.squeeze_s:
            ramp = min(1.0, (self.time - t1) / (0.6 * cfg.squeeze_s))
            self._grip_target = report.target_force_n * (0.3 + 0.7 * ramp)
            yield
        self._grip_target = report.target_force_n
        # 4. Automatic ascent to the start height.
        here = self.grasp_centre()
        self._grasp_z = float(here[2])
        top = np.array([here[0], here[1], cfg.start_mm[2] / 1000])
        dz = abs(top[2] - here[2]) * 1000
        if dz > 1.0:
            q_goal = self._solve_ik(top, self._arm_target, iterations=6)
            mover = self._move_arm(here, top, max(0.5, dz / cfg.ascent_speed_mm_s))
            yield from mover
            self._arm_target, self._arm_velocity = q_goal, np.zeros(6)
        for _ in range(round(0.25 / cfg.dt)):
            yield
        self._rest_target = top * 1000
        contacts = self._finger_contacts()
        held = self._held_body(contacts)
        report.contacts = len(contacts)
        report.fingers_touching = tuple(f for f in FINGERS if f in contacts)
        report.normal_force_n = sum(fc.force for fc in contacts.values())
        report.holding = held is not None
        self._holding = report.holding
        crushed = report.crushed
        touch = (f"{len(contacts)} finger(s) touching ({', '.join(report.fingers_touching)}), "
                 f"summed normal force {report.normal_force_n:.1f} N of "
                 f"{report.target_force_n:.1f} N asked")
        if crushed:
            return Outcome(False, "CRUSHED",
                           f"{crushed} crushed; {'still' if report.holding else 'not'} held; "
                           + touch)
        if not report.holding:
            return Outcome(False, "GRASP_EMPTY", touch)
        return Outcome(True, None, "holding; " + touch)

    def _grip_tick(self) -> None:
        contacts = self._finger_contacts()
        self._last_grip_force = self._apply_grip(contacts)

    def _shape_to(self, shape: dict[int, float], duration: float) -> Generator[None, None, None]:
        """Move the hand joints smoothly into ``shape`` over ``duration`` s."""
        self._hand_mode = "shape"
        joints = list(shape)
        q0 = self._hand_joint_q(joints)
        q1 = np.array([shape[j] for j in joints])
        t0 = self.time
        while True:
            s = min(1.0, (self.time - t0) / duration)
            q = q0 + (q1 - q0) * min_jerk(s)
            self._hand_target = dict(zip(joints, q.tolist(), strict=False))
            self._apply_hand_shape(self._hand_target)
            if s >= 1.0:
                return
            yield

    def _release_task(self, posture: Posture) -> Task:
        self._grip = 0
        self._grip_posture = None
        yield from self._shape_to(self._open_shape(posture), self.config.release_s)
        self._posture = posture
        for _ in range(round(0.1 / self.config.dt)):
            yield
        return Outcome(True, None, f"open in posture {posture.value}")

    def _check_crush(self) -> None:
        """Swap a fragile object for its crushed shape when squeezed beyond its strength."""
        if self._hand_mode not in ("close", "grip"):
            return
        for name, ob in self.objects.items():
            if ob.crushed or ob.spec.strength_n is None:
                continue
            pts = p.getContactPoints(bodyA=self.robot, bodyB=ob.body, physicsClientId=self._cid)
            force = sum(max(cp[9], 0.0) for cp in pts if cp[3] in self._link_finger)
            window = self._force_windows.setdefault(name, ForceWindow(max(1, round(
                0.05 * self.config.physics_hz))))
            mean = window.push(force)
            if mean > ob.spec.strength_n:
                self._crush(name, pts, mean)

    def _crush(self, name: str, pts: list, force: float) -> None:
        ob = self.objects[name]
        c = self._cid
        pos, orn = p.getBasePositionAndOrientation(ob.body, physicsClientId=c)
        lin, ang = p.getBaseVelocity(ob.body, physicsClientId=c)
        strongest = max(pts, key=lambda cp: cp[9])
        rot = np.asarray(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        d = rot.T @ np.asarray(strongest[7])
        d[2] = 0.0
        d /= max(np.linalg.norm(d), 1e-9)
        p.removeBody(ob.body, physicsClientId=c)
        ob.body = self._make_object(ob.spec, np.asarray(pos), tuple(orn), squash=d)
        p.resetBaseVelocity(ob.body, lin, ang, physicsClientId=c)
        ob.crushed = True
        self._crushed = True
        if self.last_grasp is not None:
            self.last_grasp.crushed = name
        self.crush_log.append((self.time, name, force))
        log.warning("%s crushed at %.1f N (strength %.1f N)", name, force, ob.spec.strength_n)

    # -------------------------------------------------------------- autonomous

    def rescan(self) -> None:
        """Perceive the table now (one depth render); the candidate list is replaced.

        A scan that fails is logged with its traceback and counted
        (``scan_failures``); the previous candidates stay.
        """
        self._scan_due = None
        if self.scanner is None:
            return
        extra = []
        if self.laser_point is not None:
            from telegrasp.executor.perception.segment import Shape

            pose = np.eye(4)
            pose[:3, 3] = self.laser_point
            pose[2, 3] += 0.001
            extra.append(Shape("sphere", (0.004,), pose))
        try:
            self.scanner.scan(extra)
        except Exception:
            self.scan_failures += 1
            log.exception("scan failed (%d times); keeping the previous %d candidates",
                          self.scan_failures, len(self.scanner.candidates))

    def _outside_xy(self, x_mm: float, y_mm: float) -> str | None:
        """``None`` when (x, y) mm lies inside the workspace's footprint, else where not."""
        lo, hi = self.config.workspace_min_mm, self.config.workspace_max_mm
        return outside_workspace((x_mm, y_mm, lo[2]), lo, hi)

    def _object_markers(self) -> tuple[Marker, ...] | None:
        """Candidates nearest the gripper first: a reply too long for a datagram
        loses markers from the end of the list (PROTOCOL.md §4.1).

        Candidates whose centre lies outside the workspace are not reported
        (an ``[A,G]`` of one is refused ``WORKSPACE``); they stay obstacles
        for the planner.
        """
        if self.scanner is None:
            return None
        gc = self.grasp_centre() * 1000
        near = sorted(self.scanner.candidates,
                      key=lambda c: (c.x_mm - gc[0]) ** 2 + (c.y_mm - gc[1]) ** 2)
        markers = (self._marker(c.id, c.u, c.v, c.x_mm, c.y_mm) for c in near)
        return tuple(m for m in markers if m is not None)

    def _marker(self, mid: int, u: int, v: int, x_mm: float, y_mm: float) -> Marker | None:
        """The marker of something at (x, y) mm seen at pixel (u, v); ``None`` when it
        lies outside the workspace's x/y or its pixel outside the stream frame.

        Positions are clamped to the protocol's +-9999 mm (PROTOCOL.md §4.1).
        """
        width, height = self._stream_size
        if self._outside_xy(x_mm, y_mm) is not None:
            return None
        if not (0 <= u < width and 0 <= v < height):
            return None
        return Marker(mid, u, v, max(-9999, min(9999, round(x_mm))),
                      max(-9999, min(9999, round(y_mm))))

    def all_joint_q(self) -> NDArray[np.float64]:
        """Every movable joint of the robot (arm and hand), PyBullet's order, rad."""
        return np.array([s[0] for s in p.getJointStates(self.robot, self._movable,
                                                         physicsClientId=self._cid)])

    def _line(self, target: NDArray[np.float64], orientation: NDArray[np.float64] | None,
              speed_mm_s: float) -> Generator[None, None, None]:
        """Straight-line move of the grasp centre to ``target`` (m), then settle.

        Raises
        ------
        _TaskAbort
            ``IK_MISS`` when inverse kinematics misses ``target`` (checked
            before the move: the arm does not start) or a point on the way
            (the arm is held where it is) by more than ``ik_tolerance_mm``.
        """
        tol = self.config.ik_tolerance_mm
        self._solve_ik(target, self._arm_target, iterations=6, orientation=orientation)
        err = self._twin_error(target, orientation) * 1000
        if err > tol:
            raise _TaskAbort("IK_MISS", f"{np.round(target * 1000, 1).tolist()} mm is not "
                             f"reachable (IK residual {err:.1f} mm); the arm did not start")
        here = self.grasp_centre()
        dist = float(np.linalg.norm(target - here)) * 1000
        yield from self._move_arm(here, target, max(0.3, dist / speed_mm_s), orientation,
                                  guard=True)
        self._arm_target = self._solve_ik(target, self._arm_target, iterations=4,
                                          orientation=orientation)
        err = self._twin_error(target, orientation) * 1000
        if err > tol:
            raise _TaskAbort("IK_MISS", f"{np.round(target * 1000, 1).tolist()} mm is not "
                             f"reachable (IK residual {err:.1f} mm)")
        self._arm_velocity = np.zeros(6)
        for _ in range(round(0.15 / self.config.dt)):
            yield

    def _plan_outside(self, plan: Plan, safe: float) -> str | None:
        """``None`` when every point the planned grasp takes the grasp centre to
        lies in the workspace, else which one does not.

        The points: up to the safe height ``safe`` (m) where the hand is, across
        above the object, the approach's end, every posture of the pole
        simulation's path (forward kinematics on the planning twin) and the
        lift to the start height.
        """
        cfg = self.config
        t = self._planning_twin
        assert t is not None
        here = self.grasp_centre()
        points: list[tuple[str, NDArray[np.float64]]] = [
            ("up", np.array([here[0], here[1], safe])),
            ("above", np.array([plan.above[0], plan.above[1], safe])),
            ("approach", np.asarray(plan.start, dtype=float)),
        ]
        for k, q in enumerate(plan.path):
            t.set_q(q)
            points.append((f"path frame {k}", t.grasp_pose()[0]))
        final = points[-1][1]
        points.append(("lift", np.array([final[0], final[1], cfg.start_mm[2] / 1000])))
        for name, pt in points:
            where = outside_workspace((pt * 1000).tolist(), cfg.workspace_min_mm,
                                      cfg.workspace_max_mm)
            if where is not None:
                return f"{name} at {np.round(pt * 1000, 1).tolist()} mm: {where}"
        return None

    def _auto_grasp_task(self, cand: object) -> Task:
        """[A,G,id]: plan on the twin (the robot does not move), then execute and lift."""
        from telegrasp.executor.perception.scanner import Candidate

        assert isinstance(cand, Candidate) and self.planner is not None
        assert self.scanner is not None
        cfg, auto = self.config, self.config.autonomous.planner
        others = [c.model for c in self.scanner.candidates if c.id != cand.id]
        planning = self.planner.plan(cand.model, others, self.all_joint_q())
        while True:
            try:
                next(planning)
            except StopIteration as stop:
                plan = stop.value
                break
            yield
        self.last_plan = plan
        log.info("plan for candidate %d: ok=%s %s (%d frames, %d rejected, %.2f s)", cand.id,
                 plan.ok, plan.reason, plan.iterations, plan.rejected, plan.wall_s)
        if not plan.ok:
            return Outcome(False, "PLAN_FAILED", plan.reason)
        safe = max(float(self.grasp_centre()[2]), cfg.start_mm[2] / 1000, float(plan.above[2]))
        # The workspace is a hard limit: a grasp that would leave it is not
        # started (else every Table 2 translate after it is refused).
        where = self._plan_outside(plan, safe)
        if where is not None:
            log.info("plan for candidate %d leaves the workspace: %s", cand.id, where)
            return Outcome(False, "PLAN_FAILED", f"the planned grasp leaves the workspace: "
                           f"{where}")
        posture = Posture.PARALLEL if plan.spread == "parallel" else Posture.THREE_FINGER
        final = plan.path[-1]
        pre = plan.preshape
        # 1. Up to a safe height, across above the object turning to the grasp yaw.
        here = self.grasp_centre()
        if safe - here[2] > 0.002:
            yield from self._line(np.array([here[0], here[1], safe]), None,
                                  auto.travel_speed_mm_s)
        self._posture = posture
        hand_joints = [self._spread["f1"], self._spread["f2"]] + [
            j for f in FINGERS for j in self._flex[f]]
        cols = [self._col[j] for j in hand_joints]
        self._grip = 0
        self._grip_posture = None
        shaping = self._shape_to(dict(zip(hand_joints, pre[cols].tolist(), strict=True)), 0.4)
        above = np.array([plan.above[0], plan.above[1], safe])
        mover = self._line(above, plan.orientation, auto.travel_speed_mm_s)
        for _ in mover:
            next(shaping, None)
            yield
        yield from shaping
        self._tool_orn = np.asarray(plan.orientation, dtype=float)
        # 2. Down to where the pole simulation started.
        yield from self._line(plan.start, None, 0.5 * auto.travel_speed_mm_s)
        # 3. The pole simulation's path in joint space; the hand stops short of
        #    the planned closure by the backoff (the guarded close finishes it).
        sign = np.sign(final[cols] - pre[cols])
        stop_at = final[cols] - sign * auto.close_backoff_rad
        stop_at = np.where(sign * (stop_at - pre[cols]) < 0, pre[cols], stop_at)
        arm_cols = [self._col[j] for j in self._arm_joints]
        for q in plan.path[1:]:
            hand = np.where(sign > 0, np.minimum(q[cols], stop_at), np.maximum(q[cols], stop_at))
            self._arm_target = q[arm_cols].copy()
            self._arm_velocity = np.zeros(6)
            self._hand_target = dict(zip(hand_joints, hand.tolist(), strict=True))
            self._apply_hand_shape(self._hand_target)
            for _ in range(2):
                yield
        for _ in range(round(0.2 / cfg.dt)):
            yield
        # 4. Guarded close, balanced grip, ascent: the blind grasp's steps with
        #    the planned spread.
        base = POSTURES[posture]
        spec = PostureSpec(
            spread=(float(final[self._col[self._spread["f1"]]]),
                    float(final[self._col[self._spread["f2"]]])),
            open_shape=base.open_shape, close_velocity=base.close_velocity,
            torque_share=base.torque_share, grip_synergy=base.grip_synergy)
        self._rest_target = None
        outcome = yield from self._grasp_task(Grasp(posture, auto.grip_level), spec)
        return Outcome(outcome.ok, outcome.reason,
                       f"candidate {cand.id}: {outcome.detail}; plan {plan.iterations} frames, "
                       f"closure quality {plan.closure.quality if plan.closure else 0:.3f}")

    def _auto_place_task(self, box: BoxSpec) -> Task:
        """[A,P,box]: carry above the box at a safe height, lower, open, go back up.

        The carry height keeps the held object's bottom 30 mm above the box's
        walls and 20 mm above the tallest object the perception sees.
        """
        cfg, auto = self.config, self.config.autonomous.planner
        # The held object hangs about as far below the grasp centre as the
        # grasp centre was above the table when the hand closed.
        hang = max(self._grasp_z, 0.0)
        floor = box.wall_mm / 1000
        tallest = max((c.model.top for c in self.scanner.candidates), default=0.0) \
            if self.scanner is not None else 0.0
        carry = min(max(cfg.start_mm[2] / 1000, box.size_mm[2] / 1000 + hang + 0.03,
                        tallest + hang + 0.02), cfg.workspace_max_mm[2] / 1000)
        here = self.grasp_centre()
        if carry - here[2] > 0.002:
            yield from self._line(np.array([here[0], here[1], carry]), None,
                                  auto.travel_speed_mm_s)
        x, y = (v / 1000 for v in box.position_mm)
        yield from self._line(np.array([x, y, carry]), None, auto.travel_speed_mm_s)
        low = max(floor + hang + auto.release_clearance_mm / 1000, cfg.workspace_min_mm[2] / 1000)
        if low < carry:
            yield from self._line(np.array([x, y, low]), None, 0.5 * auto.travel_speed_mm_s)
        self._grip = 0
        self._grip_posture = None
        yield from self._shape_to(self._open_shape(self._posture), cfg.release_s)
        for _ in range(round(0.2 / cfg.dt)):
            yield
        # Back up, turned to the default tool orientation for the Table 2 commands.
        self._tool_orn = np.array([0.0, 0.0, 0.0, 1.0])
        yield from self._line(np.array([x, y, carry]), self._tool_orn, auto.travel_speed_mm_s)
        self._rest_target = self.grasp_centre() * 1000
        return Outcome(True, None, f"released into box {box.name}")

    # ------------------------------------------------------------------ state

    def _update_state(self) -> None:
        gc = self.grasp_centre()
        if self._hand_mode == "grip" and self._task is None:
            self._holding = self._held_body(self._finger_contacts()) is not None
        elif self._hand_mode == "shape":
            self._holding = False
        self._state = RobotState(
            x_mm=float(gc[0] * 1000), y_mm=float(gc[1] * 1000), z_mm=float(gc[2] * 1000),
            posture=self._posture, grip=self._grip, holding=self._holding,
            crushed=self._crushed, busy=self._task is not None,
            objects=self._object_markers(), boxes=self._box_markers,
        )
        self._update_laser(gc)

    def _update_laser(self, gc: NDArray[np.float64]) -> None:
        # The laser sits at the palm centre and points along the gripper axis.
        palm_bottom = gc[2] + GRASP_CENTRE_DEPTH - PALM_SIZE[2] - 0.001
        hit = p.rayTest([gc[0], gc[1], palm_bottom], [gc[0], gc[1], -0.5],
                        collisionFilterMask=0xFFFF & ~_ROBOT_GROUP,
                        physicsClientId=self._cid)[0]
        if hit[0] >= 0:
            self.laser_point = tuple(float(v) for v in hit[3])  # type: ignore[assignment]
            where = [hit[3][0], hit[3][1], hit[3][2] + 0.001]
        else:
            self.laser_point = None
            where = [0, 0, -1]
        p.resetBasePositionAndOrientation(self._laser_body, where, [0, 0, 0, 1],
                                          physicsClientId=self._cid)

    def state(self) -> RobotState:
        """The state as of the last update (every ``1/state_hz`` s and at every command)."""
        return self._state

    # ------------------------------------------------------------------ end

    def close(self) -> None:
        """Cancel the running command and disconnect both clients (idempotent)."""
        if self._task is not None:
            self._task.close()
            self._finish(Outcome(False, "CLOSED", "robot shut down"))
        if self._egl is not None and self._cid >= 0 and p.isConnected(self._cid):
            p.unloadPlugin(self._egl, physicsClientId=self._cid)
            self._egl = None
        if self._planning_twin is not None:
            self._planning_twin.close()
            self._planning_twin = None
        for cid in (self._twin, self._cid):
            if cid >= 0 and p.isConnected(cid):
                p.disconnect(cid)
        self._twin = self._cid = -1

    def __enter__(self) -> Simulation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

