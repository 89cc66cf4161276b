"""The plant interface: what the command tasks may read from and ask of the robot.

The command tasks (:mod:`telegrasp.executor.robot.tasks`) are generators
advanced once per physics step.  They see the robot only through
:class:`Plant`: the clock, the arm's tool point and inverse kinematics, motion
*segments* (generators that drive one motion and yield once per step), the
hand's shaping, closing and gripping, what the fingers touch, and the
perception's hand-off to the planner.  Nothing here names PyBullet, so the
task sequencing runs against a test plant as well as against
:class:`telegrasp.executor.robot.sim.Simulation`.

The module also holds the small data types the tasks and the robot share.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Generator, Protocol, Sequence

import numpy as np
from numpy.typing import NDArray
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.hand import PostureSpec
from telegrasp.protocol.commands import Posture
from telegrasp.protocol.reasons import Reason
from telegrasp.protocol.robot_port import Outcome

if TYPE_CHECKING:
    from telegrasp.executor.perception.scanner import Candidate
    from telegrasp.executor.planner.planner import Plan

#: A command task: advanced once per physics step, returns how the command ended.
Task = Generator[None, None, Outcome]
#: A motion segment: advanced once per physics step until the motion is over.
Segment = Generator[None, None, None]


class TaskAbort(Exception):
    """A task ends itself before a motion would go wrong: hold, end with ``reason``."""

    def __init__(self, reason: Reason, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(slots=True)
class FingerContact:
    """What the contact sensors of one finger report (world frame, SI)."""

    point: NDArray[np.float64]  # (3,) force-weighted contact point, m
    normal: NDArray[np.float64]  # (3,) unit inward normal (finger pushes along it)
    force: float  # summed normal force, N
    link: int  # link carrying the largest force
    bodies: set[int] = field(default_factory=set)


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


@dataclass(slots=True)
class RobotFacts:
    """What the tasks, the hand and the state report share about the robot.

    Attributes
    ----------
    posture : Posture
        The hand's current posture (reported in the state).
    grip : int
        The grip level of the last grasp, 0 when open (reported).
    holding : bool
        The hand holds an object (reported).
    crushed : bool
        The last grasp crushed its object (reported).
    rest_target_mm : ndarray (3,) or None
        Where the grasp centre should be at rest (the last commanded point),
        mm; ``None`` after a halt or a failure: the next translate measures
        from where the arm is.
    grasp_z : float
        Grasp-centre height of the last grasp's close, m.
    last_grasp : GraspReport or None
        What the last grasp measured.
    last_plan : Plan or None
        The last autonomous grasp's plan.
    """

    posture: Posture = Posture.THREE_FINGER
    grip: int = 0
    holding: bool = False
    crushed: bool = False
    rest_target_mm: NDArray[np.float64] | None = None
    grasp_z: float = 0.0
    last_grasp: GraspReport | None = None
    last_plan: Plan | None = None


@dataclass(frozen=True, slots=True)
class JointLayout:
    """Where the arm and hand joints sit in a whole-robot joint vector.

    Lists, not tuples: they index numpy arrays (a tuple would index axes).

    Attributes
    ----------
    arm_cols : list of int
        Columns of the six arm joints.
    hand_joints : list of int
        Joint ids of the hand (spread f1, spread f2, then each finger's flexion
        joints); the keys of a hand shape.
    hand_cols : list of int
        Columns of ``hand_joints``, in the same order.
    """

    arm_cols: list[int]
    hand_joints: list[int]
    hand_cols: list[int]


class Plant(Protocol):
    """What a command task reads from and asks of the robot (see the module doc).

    Positions are in the table frame, m; orientations xyzw quaternions; an
    ``orientation`` of ``None`` means the tool orientation translates keep.
    """

    @property
    def config(self) -> RobotConfig:
        """The robot's settings."""
        ...

    @property
    def time(self) -> float:
        """Simulated time, s."""
        ...

    @property
    def facts(self) -> RobotFacts:
        """The shared facts (posture, grip level, holding, rest target, ...)."""
        ...

    @property
    def layout(self) -> JointLayout:
        """Where the arm and hand joints sit in :meth:`all_joint_q`."""
        ...

    # ----------------------------------------------------------------- arm

    def grasp_centre(self) -> NDArray[np.float64]:
        """The grasp centre's position now, (3,) m."""
        ...

    def all_joint_q(self) -> NDArray[np.float64]:
        """Every movable joint's angle now, rad."""
        ...

    def solve_ik(self, target: NDArray[np.float64], iterations: int,
                 orientation: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """Arm joint angles (6,) putting the grasp centre at ``target``, seeded at the arm's
        current joint target; the arm does not move."""
        ...

    def ik_error(self, target: NDArray[np.float64],
                 orientation: NDArray[np.float64] | None = None) -> float:
        """Position error of the last :meth:`solve_ik` answer, m (inf when tilted)."""
        ...

    def move_arm(self, start: NDArray[np.float64], target: NDArray[np.float64],
                 duration: float, orientation: NDArray[np.float64] | None = None,
                 guard: bool = False) -> Segment:
        """Track the straight line ``start -> target`` over ``duration`` s.

        With ``guard`` a point of the line out of reach raises
        :class:`TaskAbort` ``IK_MISS`` before the arm is sent toward it.
        """
        ...

    def hold_arm(self, q: NDArray[np.float64]) -> None:
        """Hold the arm at joint angles ``q`` (6,) (zero target velocity)."""
        ...

    def freeze(self, brake: bool = False) -> None:
        """Hold the arm and the open or closing hand where they are; a grip keeps gripping.

        With ``brake`` the arm is slowed to rest from its current velocity
        over a short ramp instead of stopped dead.
        """
        ...

    def set_tool_orientation(self, orientation: NDArray[np.float64]) -> None:
        """The tool orientation later translates keep."""
        ...

    # ---------------------------------------------------------------- hand

    def hand_shaped(self) -> bool:
        """The hand holds a shape (open or pre-shaped), neither closing nor gripping."""
        ...

    def open_shape(self, posture: Posture) -> dict[int, float]:
        """The open hand shape of ``posture`` (joint id -> angle, rad)."""
        ...

    def shape_hand(self, shape: dict[int, float], duration: float) -> Segment:
        """Move the hand smoothly into ``shape`` over ``duration`` s."""
        ...

    def set_hand_shape(self, shape: dict[int, float]) -> None:
        """Drive the hand toward ``shape`` at once (one step of a joint-space path)."""
        ...

    def close_hand(self, spec: PostureSpec) -> Segment:
        """The guarded close in ``spec``: until every finger touches or can close no more."""
        ...

    def grip(self, spec: PostureSpec) -> None:
        """Start the balancing law with the fingers of ``spec`` (its gain starts afresh)."""
        ...

    def set_grip_force(self, force_n: float) -> None:
        """The summed normal force the balancing law regulates to, N."""
        ...

    def release_grip(self) -> None:
        """End the balancing law (the fingers keep their place until reshaped)."""
        ...

    def finger_contacts(self) -> dict[str, FingerContact]:
        """What each touching finger feels now (fingers without contact absent)."""
        ...

    def holds(self, contacts: dict[str, FingerContact]) -> bool:
        """Whether ``contacts`` hold a movable body (two fingers or more on it)."""
        ...

    # ---------------------------------------------------------- autonomous

    def plan_grasp(self, candidate: Candidate) -> Generator[None, None, Plan]:
        """Plan a grasp of ``candidate`` on the planning twin (the robot does not move)."""
        ...

    def path_grasp_points(self, path: Sequence[NDArray[np.float64]]
                          ) -> list[NDArray[np.float64]]:
        """The grasp centre at each joint vector of a planned path (forward kinematics)."""
        ...

    def tallest_candidate(self) -> float:
        """Top of the tallest perceived object, m (0 without perception)."""
        ...
