"""The simulated scene: the PyBullet clients, table, boxes, objects and the robot model.

:class:`Scene` connects the live client (and, for hardware rendering, loads the
EGL plugin before any body exists), sets the physics engine up, builds the
table, loads the robot URDF into its own collision group, connects the
kinematic twin used only for inverse kinematics, and creates the scenario's
boxes and objects.  :class:`RobotJoints` indexes the robot's joints and links.
A crushed object's body is swapped here for its squashed shape.
"""

from __future__ import annotations

import math
import pkgutil
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import pybullet as p
import pybullet_data
from numpy.typing import NDArray
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.plant import JointLayout
from telegrasp.executor.robot.urdf import (
    ARM_JOINTS,
    FINGER_EFFORT,
    FINGER_FRICTION,
    FINGERS,
    FLEX_NAMES,
    THUMB_EFFORT,
    write_mesh,
    write_models,
)
from telegrasp.executor.robot.world import ObjectState
from telegrasp.shared.scenario import BoxSpec, ObjectSpec, Scenario

#: Collision group bit of the robot's links (Bullet uses 1 for dynamic and 2 for
#: static bodies by default).
ROBOT_GROUP = 0x40


@dataclass(slots=True)
class ObjectBody:
    """A scenario object and its current body (a new one once crushed)."""

    spec: ObjectSpec
    body: int
    crushed: bool = False
    #: the crushed shape's squash direction (object frame), to build it again
    squash: NDArray[np.float64] | None = None


@dataclass(frozen=True, slots=True)
class RobotJoints:
    """Joint and link ids of the robot model in the live client.

    Attributes
    ----------
    arm : list of int
        The six arm joints.
    arm_effort : list of float
        Their motor limits, N m.
    grasp_link, palm_link : int
        The grasp-centre and palm links.
    spread : dict finger -> int
        Spread joints of fingers 1 and 2.
    flex : dict finger -> list of int
        Each finger's flexion joints (proximal, middle, distal).
    link_finger : dict int -> str
        The finger each flexion link belongs to.
    effort : dict finger -> float
        Each finger's flexion motor limit, N m.
    movable : list of int
        The movable joints, in PyBullet's order (the order of Jacobian columns).
    col : dict int -> int
        A movable joint's column in that order.
    """

    arm: list[int]
    arm_effort: list[float]
    grasp_link: int
    palm_link: int
    spread: dict[str, int]
    flex: dict[str, list[int]]
    link_finger: dict[int, str]
    effort: dict[str, float]
    movable: list[int]
    col: dict[int, int]

    @property
    def finger_links(self) -> list[int]:
        """Every flexion link of the fingers."""
        return list(self.link_finger)

    @property
    def hand(self) -> list[int]:
        """The hand's joints: spread f1, spread f2, then each finger's flexion joints."""
        return [self.spread["f1"], self.spread["f2"]] + [j for f in FINGERS for j in self.flex[f]]

    def layout(self) -> JointLayout:
        """The columns of the arm and hand joints in a whole-robot joint vector."""
        hand = self.hand
        return JointLayout(arm_cols=[self.col[j] for j in self.arm], hand_joints=hand,
                           hand_cols=[self.col[j] for j in hand])


def index_joints(cid: int, robot: int) -> RobotJoints:
    """Read the joint and link ids of the robot model ``robot`` in client ``cid``."""
    names: dict[str, int] = {}
    links: dict[str, int] = {}
    for i in range(p.getNumJoints(robot, physicsClientId=cid)):
        info = p.getJointInfo(robot, i, physicsClientId=cid)
        names[info[1].decode()] = i
        links[info[12].decode()] = i
    # Jacobian columns: PyBullet orders them by movable joint.
    movable = [i for i in range(p.getNumJoints(robot, physicsClientId=cid))
               if p.getJointInfo(robot, i, physicsClientId=cid)[2] != p.JOINT_FIXED]
    return RobotJoints(
        arm=[names[j.name] for j in ARM_JOINTS],
        arm_effort=[j.effort for j in ARM_JOINTS],
        grasp_link=links["grasp_centre"],
        palm_link=links["palm"],
        spread={"f1": names["f1_spread_joint"], "f2": names["f2_spread_joint"]},
        flex={f: [names[f"{f}_{k}_joint"] for k in FLEX_NAMES] for f in FINGERS},
        link_finger={links[f"{f}_{k}"]: f for f in FINGERS for k in FLEX_NAMES},
        effort={"f1": FINGER_EFFORT, "f2": FINGER_EFFORT, "thumb": THUMB_EFFORT},
        movable=movable,
        col={j: k for k, j in enumerate(movable)},
    )


class Scene:
    """The PyBullet clients and the bodies in them (see the module doc).

    Until :meth:`build` the client ids are ``-1``; :meth:`unload_renderer` and
    :meth:`disconnect` are safe on a scene that was only partly built.
    """

    def __init__(self) -> None:
        self.cid = -1
        self.twin = -1
        self.egl: int | None = None
        self.table = -1
        self.robot = -1
        self.twin_body = -1
        self.objects: dict[str, ObjectBody] = {}
        self.boxes: dict[str, int] = {}

    # ------------------------------------------------------------------ set-up

    def build(self, cfg: RobotConfig, scenario: Scenario) -> None:
        """Connect both clients and create the table, robot, twin, boxes and objects."""
        self.cid = p.connect(p.DIRECT)
        if cfg.render:
            # The EGL plugin must be loaded before any body exists, or the
            # bodies created earlier are not known to the hardware renderer.
            loader = pkgutil.get_loader("eglRenderer")
            if loader is None:
                raise RuntimeError("PyBullet's eglRenderer plugin is not installed")
            self.egl = p.loadPlugin(
                loader.get_filename(),  # type: ignore[attr-defined]  # not in typeshed
                "_eglRendererPlugin", physicsClientId=self.cid
            )
        c = self.cid
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=cfg.dt, numSolverIterations=cfg.solver_iterations,
            solverResidualThreshold=cfg.solver_residual_threshold,
            numSubSteps=0, physicsClientId=c,
        )
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        models = write_models()
        self._build_table(scenario)
        base = np.asarray(cfg.base_mm) / 1000.0
        self.robot = p.loadURDF(
            str(models.robot), basePosition=base.tolist(), useFixedBase=True,
            flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c,
        )
        self.joints = index_joints(c, self.robot)
        for link in range(-1, p.getNumJoints(self.robot, physicsClientId=c)):
            # Robot links in their own collision group so the laser ray can skip them.
            p.setCollisionFilterGroupMask(self.robot, link, ROBOT_GROUP, 0xFFFF,
                                          physicsClientId=c)
        for link in self.joints.finger_links:
            p.changeDynamics(self.robot, link, lateralFriction=FINGER_FRICTION,
                             frictionAnchor=1, physicsClientId=c)
        self.twin = p.connect(p.DIRECT)
        self.twin_body = p.loadURDF(
            str(models.kinematic), basePosition=base.tolist(), useFixedBase=True,
            physicsClientId=self.twin,
        )
        for box in scenario.boxes:
            self.boxes[box.name] = self._make_box(box)
        for obj in scenario.objects:
            self.objects[obj.name] = ObjectBody(obj, self.make_object(obj))

    def _build_table(self, scenario: Scenario) -> None:
        c, t = self.cid, scenario.table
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
        c = self.cid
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

    # ----------------------------------------------------------------- objects

    def make_object(self, obj: ObjectSpec, position: NDArray[np.float64] | None = None,
                    orientation: tuple[float, ...] | None = None,
                    squash: NDArray[np.float64] | None = None) -> int:
        """Create the body of ``obj``; by default set down on the table at its place.

        ``position`` and ``orientation`` put it elsewhere (a crushed object
        replacing its intact body); ``squash`` gives the crushed shape.
        """
        c = self.cid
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
            position = self._set_down(body, obj, orn)
        p.resetBasePositionAndOrientation(body, position.tolist(), orn, physicsClientId=c)
        return body

    def _set_down(self, body: int, obj: ObjectSpec, orn: tuple[float, ...]
                  ) -> NDArray[np.float64]:
        """Where ``body`` of ``obj`` starts: its scenario position, or set down on the table
        (0.5 mm gap) when the scenario gives only x and y."""
        c = self.cid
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
        return pos

    def _object_shapes(self, obj: ObjectSpec, squash: NDArray[np.float64] | None = None
                       ) -> tuple[int, int]:
        c = self.cid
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
            return self._mug_shapes(s, rgba)
        if obj.shape == "cup":
            top, bottom, h = s
            factor = 0.45 if squash is not None else 1.0
            height = h * (0.85 if squash is not None else 1.0)
            verts = cup_vertices(top, bottom, height, squash, factor)
            mesh = write_mesh(verts, cup_indices(len(verts) // 2))
            return (p.createCollisionShape(p.GEOM_MESH, vertices=verts, physicsClientId=c),
                    p.createVisualShape(p.GEOM_MESH, fileName=str(mesh), rgbaColor=rgba,
                                        physicsClientId=c))
        raise ValueError(f"no primitive shape for {obj.shape!r}")

    def _mug_shapes(self, size: list[float], rgba: list[float]) -> tuple[int, int]:
        """A cylinder with a box handle beside it."""
        c = self.cid
        r, h = size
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

    def squash_object(self, name: str, push: tuple[float, float, float]) -> None:
        """Swap object ``name``'s body for its crushed shape, squashed along the
        horizontal part of ``push`` (a world-frame contact normal); same pose and
        velocity."""
        ob = self.objects[name]
        c = self.cid
        pos, orn = p.getBasePositionAndOrientation(ob.body, physicsClientId=c)
        lin, ang = p.getBaseVelocity(ob.body, physicsClientId=c)
        rot = np.asarray(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        d = rot.T @ np.asarray(push)
        d[2] = 0.0
        d /= max(np.linalg.norm(d), 1e-9)
        p.removeBody(ob.body, physicsClientId=c)
        ob.body = self.make_object(ob.spec, np.asarray(pos), tuple(orn), squash=d)
        p.resetBaseVelocity(ob.body, lin, ang, physicsClientId=c)
        ob.crushed = True
        ob.squash = d

    def object_state(self, name: str) -> ObjectState:
        """Pose, velocity and crushed shape of object ``name`` (for a state file)."""
        ob, c = self.objects[name], self.cid
        pos, orn = p.getBasePositionAndOrientation(ob.body, physicsClientId=c)
        lin, ang = p.getBaseVelocity(ob.body, physicsClientId=c)
        squash = None if ob.squash is None else _vec3(ob.squash)
        return ObjectState(position=_vec3(pos), orientation=_quat(orn),
                           linear_velocity=_vec3(lin), angular_velocity=_vec3(ang),
                           crushed=ob.crushed, squash=squash)

    def restore_object(self, name: str, state: ObjectState) -> None:
        """Put object ``name`` where ``state`` says, moving as it did; a crushed one
        gets its crushed shape again (a new body)."""
        ob, c = self.objects[name], self.cid
        if state.crushed and not ob.crushed:
            p.removeBody(ob.body, physicsClientId=c)
            squash = np.asarray(state.squash if state.squash is not None else (1.0, 0.0, 0.0))
            ob.body = self.make_object(ob.spec, np.asarray(state.position),
                                       state.orientation, squash=squash)
            ob.crushed, ob.squash = True, squash
        p.resetBasePositionAndOrientation(ob.body, list(state.position),
                                          list(state.orientation), physicsClientId=c)
        p.resetBaseVelocity(ob.body, list(state.linear_velocity),
                            list(state.angular_velocity), physicsClientId=c)

    def object_pose(self, name: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Position (3,) m and orientation (4,) of object ``name`` (current body)."""
        pos, orn = p.getBasePositionAndOrientation(self.objects[name].body,
                                                   physicsClientId=self.cid)
        return np.asarray(pos), np.asarray(orn)

    # --------------------------------------------------------------------- end

    def unload_renderer(self) -> None:
        """Unload the EGL plugin if it was loaded (before the clients go)."""
        if self.egl is not None and self.cid >= 0 and p.isConnected(self.cid):
            p.unloadPlugin(self.egl, physicsClientId=self.cid)
            self.egl = None

    def disconnect(self) -> None:
        """Disconnect the twin and the live client (idempotent)."""
        for cid in (self.twin, self.cid):
            if cid >= 0 and p.isConnected(cid):
                p.disconnect(cid)
        self.twin = self.cid = -1


def _vec3(v: Iterable[float]) -> tuple[float, float, float]:
    a = [float(x) for x in v]
    return (a[0], a[1], a[2])


def _quat(v: Iterable[float]) -> tuple[float, float, float, float]:
    a = [float(x) for x in v]
    return (a[0], a[1], a[2], a[3])


def cup_vertices(top_r: float, bottom_r: float, height: float,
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


def cup_indices(n: int) -> list[int]:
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
