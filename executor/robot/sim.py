"""The simulation core: the robot and its scene, stepped in simulated time.

:class:`Simulation` composes the parts of the simulated robot -- the scene
(:mod:`~telegrasp.executor.robot.scene`: two PyBullet clients, the live scene
and a kinematic twin of the arm used only for inverse kinematics), the arm
(:mod:`~telegrasp.executor.robot.kinematics`), the hand
(:mod:`~telegrasp.executor.robot.grip`), the laser pointer
(:mod:`~telegrasp.executor.robot.laser`) and the autonomous mode's perception
and planner (:mod:`~telegrasp.executor.robot.sensing`) -- and advances only
when told to (:meth:`Simulation.step`, :meth:`Simulation.run_for`).  It never
looks at a wall clock and starts no thread, so tests drive it directly and the
same code runs in real time inside
:class:`telegrasp.executor.robot.pybullet_robot.PyBulletRobot`.  Every PyBullet
call of a simulation must come from one thread.

A command runs as a *task* (:mod:`~telegrasp.executor.robot.tasks`): a
generator advanced once per physics step that returns an
:class:`~telegrasp.protocol.robot_port.Outcome`.  The simulation is the task's
:class:`~telegrasp.executor.robot.plant.Plant`.  The arm and the hand each
have a small controller that is applied before every step.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Generator, Sequence

import numpy as np
import pybullet as p
from numpy.typing import NDArray
from telegrasp.executor.robot import tasks
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.grip import Hand
from telegrasp.executor.robot.hand import PostureSpec
from telegrasp.executor.robot.kinematics import Arm
from telegrasp.executor.robot.laser import Laser
from telegrasp.executor.robot.plant import (
    FingerContact,
    GraspReport,
    JointLayout,
    RobotFacts,
    Segment,
    Task,
)
from telegrasp.executor.robot.scene import ObjectBody, Scene
from telegrasp.executor.robot.sensing import Sensing
from telegrasp.executor.robot.urdf import FINGERS
from telegrasp.executor.robot.world import (
    CandidateState,
    FactsState,
    GraspReportState,
    JointState,
    WorldState,
)
from telegrasp.executor.video.config import CameraConfig
from telegrasp.executor.video.render import RenderSource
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
from telegrasp.protocol.reasons import Reason
from telegrasp.protocol.robot_port import DoneCallback, Outcome, RobotState
from telegrasp.protocol.state import Marker
from telegrasp.shared.scenario import Scenario, load_scenario

if TYPE_CHECKING:
    from telegrasp.executor.perception.scanner import Candidate, Scanner
    from telegrasp.executor.planner.planner import GraspPlanner, Plan

log = logging.getLogger(__name__)

PeriodicFn = Callable[[int, float], None]


@dataclass(slots=True)
class _Periodic:
    period: float
    next_time: float
    fn: PeriodicFn
    failures: int = 0


#: Floats per object in :meth:`Simulation.visual_state`.
_OBJECT_FLOATS = 11


@dataclass(frozen=True)
class RobotViewSpec:
    """Picklable recipe of a :class:`RobotView` (the scene of ``config`` and ``scenario``)."""

    config: RobotConfig
    scenario: Scenario

    def build(self) -> RobotView:
        """Build the replica on the calling thread (it renders there)."""
        return RobotView(self.config, self.scenario)


class RobotView:
    """The robot's scene without its physics, posed from :meth:`Simulation.visual_state`.

    Built as :class:`Simulation` builds its scene (:meth:`Scene.build` with the
    EGL plugin, then the laser dot), so that it looks the same, and never
    stepped: :meth:`apply` resets joint angles and body poses, and swaps an
    object crushed in the simulation for its crushed shape, as
    :meth:`Simulation.restore_world` does.
    """

    def __init__(self, config: RobotConfig, scenario: Scenario) -> None:
        self._scene = Scene()
        try:
            self._scene.build(config.model_copy(update={"render": True}), scenario)
            self._laser = Laser(self._scene.cid)
        except BaseException:
            self.close()
            raise
        self._movable = list(self._scene.joints.movable)
        self.size = len(self._movable) + _OBJECT_FLOATS * len(self._scene.objects) + 3

    @property
    def client_id(self) -> int:
        """The replica's PyBullet client."""
        return self._scene.cid

    def apply(self, state: NDArray[np.float64]) -> None:
        """Pose the replica as ``state`` says.

        Raises
        ------
        ValueError
            A state of another robot or scenario (its length differs).
        """
        if state.shape != (self.size,):
            raise ValueError(f"a visual state of {state.shape} values, expected {self.size}")
        sc = self._scene
        c = sc.cid
        for j, q in zip(self._movable, state, strict=False):
            p.resetJointState(sc.robot, j, float(q), physicsClientId=c)
        k = len(self._movable)
        for ob in sc.objects.values():
            v = state[k:k + _OBJECT_FLOATS]
            k += _OBJECT_FLOATS
            pos, orn = v[:3].tolist(), v[3:7].tolist()
            if v[7] > 0.5 and not ob.crushed:
                squash = v[8:11].copy()
                p.removeBody(ob.body, physicsClientId=c)
                ob.body = sc.make_object(ob.spec, v[:3].copy(), tuple(orn), squash=squash)
                ob.crushed, ob.squash = True, squash
            p.resetBasePositionAndOrientation(ob.body, pos, orn, physicsClientId=c)
        p.resetBasePositionAndOrientation(self._laser.body, state[k:k + 3].tolist(),
                                          [0, 0, 0, 1], physicsClientId=c)

    def object_crushed(self, name: str) -> bool:
        """Whether the replica shows object ``name`` crushed."""
        return self._scene.objects[name].crushed

    def close(self) -> None:
        """Unload the renderer and disconnect (idempotent)."""
        self._scene.unload_renderer()
        self._scene.disconnect()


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
        self.facts = RobotFacts()
        self._scene = Scene()
        self._sensing = Sensing(config, self.scenario,
                                camera if camera is not None else CameraConfig(), stream_size,
                                self.grasp_centre)
        self._periodic: list[_Periodic] = []
        self._runner = tasks.TaskRunner(self, self._task_ended)
        self._command: Command | None = None  # the running task's command
        self._joint_names: dict[int, str] = {}
        self._state = RobotState()
        self._state_every = max(1, round(config.physics_hz / config.state_hz))
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    def _build(self) -> None:
        cfg = self.config
        self._scene.build(cfg, self.scenario)
        self._arm = Arm(self._scene, cfg, self._now)
        self._hand = Hand(self._scene, cfg, self._now, self.facts)
        self.layout: JointLayout = self._scene.joints.layout()
        # Start pose: arm at the start position, hand open in the default posture.
        start = np.asarray(cfg.start_mm) / 1000.0
        q = self._arm.solve_ik(start, self._arm.seed_q(), iterations=30)
        residual = self._arm.twin_error(start)
        if residual * 1000 > cfg.ik_tolerance_mm:
            raise ValueError(f"start_mm {cfg.start_mm} is not reachable "
                             f"(IK residual {residual * 1000:.1f} mm)")
        self.teleport_joints(q)
        self._arm.hold(q.copy())
        self._hand.reset(self.facts.posture)
        self._laser = Laser(self._scene.cid)
        if cfg.autonomous.enabled:
            self._sensing.build(self._scene.cid, self._scene.robot, self._scene.egl is not None,
                                self._laser.point)
        self._update_state()

    def _now(self) -> float:
        return self.time

    # ------------------------------------------------------------- the scene

    @property
    def client_id(self) -> int:
        """The live PyBullet client (only for the stepping thread)."""
        return self._scene.cid

    @property
    def robot(self) -> int:
        """The robot's body id in the live client."""
        return self._scene.robot

    @property
    def table(self) -> int:
        """The table's body id in the live client."""
        return self._scene.table

    @property
    def _movable(self) -> list[int]:
        """The movable joints' ids, PyBullet's order (the entries of :meth:`all_joint_q`)."""
        return self._scene.joints.movable

    @property
    def objects(self) -> dict[str, ObjectBody]:
        """The scenario's objects and their current bodies, by name."""
        return self._scene.objects

    @property
    def boxes(self) -> dict[str, int]:
        """The scenario's boxes' body ids, by name."""
        return self._scene.boxes

    @property
    def last_grasp(self) -> GraspReport | None:
        """What the last grasp measured."""
        return self.facts.last_grasp

    @property
    def last_plan(self) -> Plan | None:
        """The last autonomous grasp's plan."""
        return self.facts.last_plan

    @property
    def crush_log(self) -> list[tuple[float, str, float]]:
        """Every crush: (time s, object, force N)."""
        return self._hand.crush_log

    @property
    def laser_point(self) -> tuple[float, float, float] | None:
        """Where the laser hits the scene, m (world); ``None`` when it hits nothing."""
        return self._laser.point

    @property
    def scanner(self) -> Scanner | None:
        """The autonomous mode's perception (``None`` when it is off)."""
        return self._sensing.scanner

    @property
    def planner(self) -> GraspPlanner | None:
        """The autonomous mode's grasp planner (``None`` when it is off)."""
        return self._sensing.planner

    @property
    def scan_failures(self) -> int:
        """Scans that raised (the previous candidates were kept)."""
        return self._sensing.scan_failures

    # ------------------------------------------------------------- measurement

    def all_joint_q(self) -> NDArray[np.float64]:
        """Every movable joint of the robot (arm and hand), PyBullet's order, rad."""
        return self._arm.all_q()

    def arm_q(self) -> NDArray[np.float64]:
        """Arm joint angles, shape (6,), rad."""
        return self._arm.q()

    def grasp_centre(self) -> NDArray[np.float64]:
        """Grasp-centre position in the table frame, shape (3,), m."""
        return self._arm.grasp_centre()

    def grasp_centre_pose(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Grasp-centre position (3,) m and orientation quaternion (4,) xyzw."""
        return self._arm.grasp_centre_pose()

    def grasp_centre_velocity(self) -> NDArray[np.float64]:
        """Grasp-centre linear velocity in the table frame, shape (3,), m/s."""
        return self._arm.grasp_centre_velocity()

    def object_pose(self, name: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Position (3,) m and orientation (4,) of object ``name`` (current body)."""
        return self._scene.object_pose(name)

    def fingertips(self, fingers: tuple[str, ...] = FINGERS) -> NDArray[np.float64]:
        """Positions of the distal links of ``fingers``, shape (n, 3), m (world)."""
        return self._hand.fingertips(fingers)

    def object_crushed(self, name: str) -> bool:
        """Whether object ``name`` has been crushed."""
        return self._scene.objects[name].crushed

    def state(self) -> RobotState:
        """The state as of the last update (every ``1/state_hz`` s and at every command)."""
        return self._state

    # ------------------------------------------------------------------ set-up

    def teleport_joints(self, q: NDArray[np.float64]) -> None:
        """Put the arm at joint angles ``q`` (6,) at rest (scene set-up only)."""
        self._arm.teleport(q)
        self.facts.rest_target_mm = None

    def teleport(self, position_mm: tuple[float, float, float]) -> None:
        """Put the grasp centre at ``position_mm`` at rest (test and benchmark set-up).

        Raises
        ------
        ValueError
            When the position cannot be reached.
        """
        target = np.asarray(position_mm, dtype=float) / 1000
        q = self._arm.solve_ik(target, self.arm_q(), iterations=20)
        if self._arm.twin_error(target) * 1000 > self.config.ik_tolerance_mm:
            raise ValueError(f"{position_mm} mm is not reachable")
        self.teleport_joints(q)
        # translations measure from the commanded point, not the solved one (a
        # 1e-5 mm IK residual put a step to the workspace's edge outside it)
        self.facts.rest_target_mm = np.asarray(position_mm, dtype=float).copy()
        self._update_state()

    # ------------------------------------------------------------------ state file

    def _names(self) -> dict[int, str]:
        """Movable joint id -> joint name."""
        if not self._joint_names:
            sc = self._scene
            self._joint_names = {
                j: p.getJointInfo(sc.robot, j, physicsClientId=sc.cid)[1].decode()
                for j in sc.joints.movable}
        return self._joint_names

    def capture_world(self) -> WorldState:
        """Everything a state file keeps of this simulation now (:mod:`.world`).

        Cheap (about 0.3 ms of PyBullet queries); call it on the thread that
        steps the simulation.  Not kept: the running command's task (it
        does not resume), the periodic hooks, the last autonomous plan.
        """
        sc, names = self._scene, self._names()
        movable = sc.joints.movable
        states = p.getJointStates(sc.robot, movable, physicsClientId=sc.cid)
        facts = self.facts
        g = facts.last_grasp
        last_grasp = None if g is None else GraspReportState(
            posture=g.posture, level=g.level, target_force_n=g.target_force_n,
            contacts=g.contacts, fingers_touching=g.fingers_touching,
            normal_force_n=float(g.normal_force_n), holding=g.holding, crushed=g.crushed)
        rest = facts.rest_target_mm
        scanner = self._sensing.scanner
        return WorldState(
            steps=self.steps, time_s=self.time,
            running=None if self._command is None or not self._runner.busy
            else str(self._command),
            joints={names[j]: JointState(position=float(st[0]), velocity=float(st[1]))
                    for j, st in zip(movable, states, strict=True)},
            arm=self._arm.snapshot(),
            hand=self._hand.snapshot(names),
            facts=FactsState(
                posture=facts.posture, grip=facts.grip, holding=facts.holding,
                crushed=facts.crushed,
                rest_target_mm=None if rest is None else (
                    float(rest[0]), float(rest[1]), float(rest[2])),
                grasp_z=float(facts.grasp_z), last_grasp=last_grasp),
            objects={name: sc.object_state(name) for name in sc.objects},
            held_object=self._held_object(),
            candidates=None if scanner is None else [
                CandidateState(id=c.id, x_mm=c.x_mm, y_mm=c.y_mm)
                for c in scanner.candidates],
            scan_failures=self._sensing.scan_failures,
        )

    def _held_object(self) -> str | None:
        """The name of the object two or more fingers touch, if any."""
        body = self._hand.held_body(self._hand.finger_contacts())
        return next((n for n, ob in self._scene.objects.items() if ob.body == body), None)

    def restore_world(self, world: WorldState) -> None:
        """Put ``world`` (from :meth:`capture_world`) into this freshly built simulation.

        Joints, objects (a crushed one in its crushed shape), the arm's servo,
        the hand's mode and balancing law, the reported facts and the clock
        come back as they were, so a held object is held again by the same
        fingers at the same grip.  A command that was running does not resume:
        the arm is braked to rest from the velocities it had and a grip keeps
        gripping, as after a failed command, and the next translate measures
        from where the arm comes to rest.  With the autonomous mode the table
        is scanned at once, the candidates keeping their ids.

        Raises
        ------
        ValueError
            When ``world`` names a joint or an object this simulation lacks, or
            lacks one it has (a world of another robot or scenario).
        """
        if self._runner.busy:
            raise RuntimeError("restore_world needs an idle, freshly built simulation")
        sc = self._scene
        ids = {n: j for j, n in self._names().items()}
        for what, theirs, ours in (("joint", world.joints, ids), ("object", world.objects,
                                                                   sc.objects)):
            extra, missing = sorted(set(theirs) - set(ours)), sorted(set(ours) - set(theirs))
            parts = ([f"{', '.join(extra)} unknown here"] if extra else []) + (
                [f"{', '.join(missing)} missing there"] if missing else [])
            if parts:
                raise ValueError(f"does not fit this world: {what}s " + "; ".join(parts))
        for name in [*world.hand.target, *(n for h in world.hand.hold_angles for n in h.joints)]:
            if name not in ids:
                raise ValueError(f"does not fit this world: the hand names joint {name}, "
                                 "unknown here")
        for name, ob in world.objects.items():
            sc.restore_object(name, ob)
        for name, js in world.joints.items():
            p.resetJointState(sc.robot, ids[name], js.position, js.velocity,
                              physicsClientId=sc.cid)
        self.steps, self.time = world.steps, world.time_s
        self._arm.restore(world.arm)
        self._hand.restore(world.hand, ids)
        f, facts = world.facts, self.facts
        facts.posture, facts.grip, facts.holding, facts.crushed = (
            f.posture, f.grip, f.holding, f.crushed)
        facts.rest_target_mm = None if f.rest_target_mm is None else np.asarray(
            f.rest_target_mm, dtype=float)
        facts.grasp_z = f.grasp_z
        g = f.last_grasp
        facts.last_grasp = None if g is None else GraspReport(
            posture=g.posture, level=g.level, target_force_n=g.target_force_n,
            contacts=g.contacts, fingers_touching=g.fingers_touching,
            normal_force_n=g.normal_force_n, holding=g.holding, crushed=g.crushed)
        if world.running is not None:
            log.warning("%s was running: it does not resume; braking the arm to rest",
                        world.running)
            self.freeze(brake=True)
            facts.rest_target_mm = None
        elif self._hand.mode == "close":  # a close belongs to a command: hold the fingers
            self._hand.freeze()
        # contacts are found by a physics step; the state below needs them now
        p.performCollisionDetection(physicsClientId=sc.cid)
        self._sensing.scan_failures = world.scan_failures
        scanner = self._sensing.scanner
        if scanner is not None:
            if world.candidates is not None:
                scanner.seed_ids({c.id: (c.x_mm, c.y_mm) for c in world.candidates})
            self._laser.update(self.grasp_centre())
            self.rescan()
            self._sensing.scan_due = self.time + self.config.autonomous.perception.settle_s
        self._update_state()

    def rescan(self) -> None:
        """Perceive the table now (one depth render); the candidate list is replaced.

        A scan that fails is logged with its traceback and counted
        (``scan_failures``); the previous candidates stay.
        """
        self._sensing.rescan(self._laser.point)

    def _marker(self, mid: int, u: int, v: int, x_mm: float, y_mm: float) -> Marker | None:
        """The marker of something at (x, y) mm seen at pixel (u, v), see
        :meth:`telegrasp.executor.robot.sensing.Sensing.marker`."""
        return self._sensing.marker(mid, u, v, x_mm, y_mm)

    # ------------------------------------------------------------------ video

    def visual_state(self) -> NDArray[np.float64]:
        """What the camera sees of the world now, as one float64 vector (:class:`RobotView`).

        The robot's movable joint angles (PyBullet's order), then per scenario
        object its position (3), orientation (4), crushed (0/1) and squash
        direction (3), then the laser dot's position (3).  A few hundred bytes,
        read in tens of microseconds; call it on the stepping thread.
        """
        sc = self._scene
        c = sc.cid
        q = [st[0] for st in p.getJointStates(sc.robot, sc.joints.movable, physicsClientId=c)]
        out = np.empty(len(q) + _OBJECT_FLOATS * len(sc.objects) + 3)
        out[:len(q)] = q
        k = len(q)
        for ob in sc.objects.values():
            pos, orn = p.getBasePositionAndOrientation(ob.body, physicsClientId=c)
            out[k:k + 3] = pos
            out[k + 3:k + 7] = orn
            out[k + 7] = float(ob.crushed)
            out[k + 8:k + 11] = ob.squash if ob.squash is not None else 0.0
            k += _OBJECT_FLOATS
        out[k:k + 3] = p.getBasePositionAndOrientation(self._laser.body, physicsClientId=c)[0]
        return out

    def render_source(self) -> RenderSource:
        """The video's render source: a replica recipe and :meth:`visual_state`, so that
        the encoder process renders the stream instead of the stepping thread."""
        return RenderSource(RobotViewSpec(self.config, self.scenario), self.visual_state)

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
    def busy(self) -> bool:
        """A command is running."""
        return self._runner.busy

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps (controllers, physics, task, hooks)."""
        for _ in range(n):
            self._arm.control()
            if self._hand.mode == "grip":
                # The balancing law runs whenever the hand grips, with or
                # without a command (carrying an object to the box, after a stop).
                self._hand.tick()
            self._runner.step()
            p.stepSimulation(physicsClientId=self._scene.cid)
            self.steps += 1
            self.time = self.steps * self.config.dt
            self._hand.check_crush()
            due = self._sensing.scan_due
            if due is not None and not self._runner.busy and self.time + 1e-9 >= due:
                self.rescan()
                self._update_state()
            elif self.steps % self._state_every == 0:
                self._update_state()
            self._run_periodic()

    def _run_periodic(self) -> None:
        for h in self._periodic:
            if self.time + 1e-9 >= h.next_time:
                h.next_time += h.period
                if h.next_time <= self.time:  # fell far behind: do not burst
                    h.next_time = self.time + h.period
                try:
                    h.fn(self._scene.cid, self.time)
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
        while self._runner.busy and self.time < end:
            self.step()
        return not self._runner.busy

    # ------------------------------------------------------------------ commands

    def start(self, command: Command, on_done: DoneCallback | None = None) -> Reason | None:
        """Validate and start ``command``; ``None`` if accepted, else a reason code.

        ``on_done`` is called exactly once, from :meth:`step` (or at once for
        ``Stop``), when an accepted command ends.  A refused command changes
        nothing.
        """
        done = on_done or (lambda _o: None)
        if isinstance(command, Stop):
            self.halt(Reason.STOPPED, "stop command")
            done(Outcome(True, None, "stopped"))
            return None
        if self._runner.busy:
            return Reason.BUSY
        task: Task
        if isinstance(command, Translate):
            refusal, planned = tasks.plan_translate(self, command)
            if refusal is not None or planned is None:
                return refusal
            task = planned
        elif isinstance(command, Grasp):
            task = tasks.grasp_task(self, command)
        elif isinstance(command, Release):
            task = tasks.release_task(self, command.posture)
        elif isinstance(command, (AutoGrasp, AutoPlace)):
            refusal, planned = self._autonomous_task(command)
            if refusal is not None or planned is None:
                return refusal
            task = planned
        else:  # pragma: no cover - Command is a closed union
            raise TypeError(f"not a command: {command!r}")
        self._arm.brake = None
        self._runner.start(task, done)
        self._command = command
        self._update_state()
        return None

    def _autonomous_task(self, command: AutoGrasp | AutoPlace
                         ) -> tuple[Reason | None, Task | None]:
        """The task of an [A,G]/[A,P] command, or why it is refused (PROTOCOL.md §2.1).

        Refused as a whole when the autonomous mode is switched off, and
        nothing moves on a refusal.
        """
        scanner = self._sensing.scanner
        if scanner is None or self._sensing.planner is None:
            return Reason.UNSUPPORTED, None
        if isinstance(command, AutoGrasp):
            # The grasp opens the hand to its pre-shape: refuse rather
            # than drop what the hand holds.
            if self.facts.holding:
                return Reason.HOLDING, None
            cand = scanner.candidate(command.obj)
            if cand is None:
                log.info("refused %s: candidates are %s", command,
                         [c.id for c in scanner.candidates])
                return Reason.NO_OBJECT, None
            where = self._sensing.outside_xy(cand.x_mm, cand.y_mm)
            if where is not None:
                log.info("refused %s: candidate centre %s", command, where)
                return Reason.WORKSPACE, None
            return None, tasks.auto_grasp_task(self, cand)
        if not 1 <= command.box <= len(self.scenario.boxes):
            return Reason.NO_BOX, None
        box = self.scenario.boxes[command.box - 1]
        where = self._sensing.outside_xy(*box.position_mm[:2])
        if where is not None:
            log.info("refused %s: box %s centre %s", command, box.name, where)
            return Reason.WORKSPACE, None
        if not self.facts.holding:
            return Reason.NOT_HOLDING, None
        return None, tasks.auto_place_task(self, box)

    def halt(self, reason: str, detail: str) -> None:
        """Stop motion at once and keep the grip; the running command ends with ``reason``.

        The next translate measures from where the arm stopped, not from the
        target the halted motion was heading for (see
        :meth:`telegrasp.executor.robot.tasks.TaskRunner.halt`).
        """
        self._runner.halt(reason, detail)

    def _task_ended(self) -> None:
        """A command has ended: rescan once the scene settles; publish the state."""
        self._command = None
        if self._sensing.scanner is not None:
            self._sensing.scan_due = self.time + self.config.autonomous.perception.settle_s
        self._update_state()

    # ------------------------------------------------------------------ state

    def _update_state(self) -> None:
        gc = self.grasp_centre()
        facts, hand = self.facts, self._hand
        if hand.mode == "grip" and not self._runner.busy:
            facts.holding = hand.held_body(hand.finger_contacts()) is not None
        elif hand.mode == "shape":
            facts.holding = False
        self._state = RobotState(
            x_mm=float(gc[0] * 1000), y_mm=float(gc[1] * 1000), z_mm=float(gc[2] * 1000),
            posture=facts.posture, grip=facts.grip, holding=facts.holding,
            crushed=facts.crushed, busy=self._runner.busy,
            objects=self._sensing.object_markers(), boxes=self._sensing.box_markers,
        )
        self._laser.update(gc)

    # ------------------------------------------------------- the plant (tasks)

    def solve_ik(self, target: NDArray[np.float64], iterations: int,
                 orientation: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Plant: IK for ``target`` (m) seeded at the arm's joint target; the arm stays."""
        return self._arm.solve_ik(target, self._arm.target, iterations=iterations,
                                  orientation=orientation)

    def ik_error(self, target: NDArray[np.float64],
                 orientation: NDArray[np.float64] | None = None) -> float:
        """Plant: position error of the last IK answer, m (inf when tilted)."""
        return self._arm.twin_error(target, orientation)

    def move_arm(self, start: NDArray[np.float64], target: NDArray[np.float64],
                 duration: float, orientation: NDArray[np.float64] | None = None,
                 guard: bool = False) -> Segment:
        """Plant: the straight-line segment, through :meth:`_move_arm`."""
        return self._move_arm(start, target, duration, orientation, guard)

    def _move_arm(self, start: NDArray[np.float64], target: NDArray[np.float64],
                  duration: float, orientation: NDArray[np.float64] | None = None,
                  guard: bool = False) -> Segment:
        """Track the straight line ``start -> target`` (m) over ``duration`` s, see
        :meth:`telegrasp.executor.robot.kinematics.Arm.move_line`.

        Every arm motion of a task goes through this method, so that a test
        can wrap it (to make a motion fail half-way).
        """
        return self._arm.move_line(start, target, duration, orientation, guard)

    def hold_arm(self, q: NDArray[np.float64]) -> None:
        """Plant: hold the arm at joint angles ``q`` (6,)."""
        self._arm.hold(q)

    def freeze(self, brake: bool = False) -> None:
        """Plant: hold the arm (braked to rest with ``brake``, see
        :meth:`telegrasp.executor.robot.kinematics.Arm.freeze`) and the open or
        closing hand where they are; a grip keeps gripping."""
        self._arm.freeze(brake)
        self._hand.freeze()

    def set_tool_orientation(self, orientation: NDArray[np.float64]) -> None:
        """Plant: the tool orientation later translates keep (xyzw)."""
        self._arm.tool_orn = orientation

    def hand_shaped(self) -> bool:
        """Plant: the hand holds a shape (neither closing nor gripping)."""
        return self._hand.mode == "shape"

    def open_shape(self, posture: Posture) -> dict[int, float]:
        """Plant: the open hand shape of ``posture``."""
        return self._hand.open_shape(posture)

    def shape_hand(self, shape: dict[int, float], duration: float) -> Segment:
        """Plant: move the hand smoothly into ``shape`` over ``duration`` s."""
        return self._hand.shape_to(shape, duration)

    def set_hand_shape(self, shape: dict[int, float]) -> None:
        """Plant: drive the hand toward ``shape`` at once."""
        self._hand.set_shape(shape)

    def close_hand(self, spec: PostureSpec) -> Segment:
        """Plant: the guarded close of ``spec``."""
        return self._hand.guarded_close(spec)

    def grip(self, spec: PostureSpec) -> None:
        """Plant: start the balancing law with the fingers of ``spec``."""
        self._hand.start_grip(spec)

    def set_grip_force(self, force_n: float) -> None:
        """Plant: the summed normal force the balancing law regulates to, N."""
        self._hand.grip_target = force_n

    def release_grip(self) -> None:
        """Plant: end the balancing law."""
        self._hand.grip_spec = None

    def finger_contacts(self) -> dict[str, FingerContact]:
        """Plant: what each touching finger feels now."""
        return self._hand.finger_contacts()

    def holds(self, contacts: dict[str, FingerContact]) -> bool:
        """Plant: whether ``contacts`` hold a movable body."""
        return self._hand.held_body(contacts) is not None

    def plan_grasp(self, candidate: Candidate) -> Generator[None, None, Plan]:
        """Plant: plan a grasp of ``candidate`` from the robot's joint vector now."""
        return self._sensing.plan_grasp(candidate, self.all_joint_q())

    def path_grasp_points(self, path: Sequence[NDArray[np.float64]]
                          ) -> list[NDArray[np.float64]]:
        """Plant: the grasp centre at each joint vector of ``path``."""
        return self._sensing.path_grasp_points(path)

    def tallest_candidate(self) -> float:
        """Plant: top of the tallest perceived object, m (0 without perception)."""
        return self._sensing.tallest_candidate()

    # ------------------------------------------------------------------ end

    def close(self) -> None:
        """Cancel the running command and disconnect both clients (idempotent)."""
        self._runner.cancel(Reason.CLOSED, "robot shut down")
        self._scene.unload_renderer()
        self._sensing.close()
        self._scene.disconnect()

    def __enter__(self) -> Simulation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
