"""The simulated world as data: everything a state file keeps of a :class:`Simulation`.

:meth:`telegrasp.executor.robot.sim.Simulation.capture_world` fills a
:class:`WorldState` from the live simulation and
:meth:`~telegrasp.executor.robot.sim.Simulation.restore_world` puts one back
into a freshly built simulation of the same scenario and robot settings.  The
models are plain values (numbers, names, lists), so a state file can be read
by a person; validating them is how a damaged file is told from a good one.

Units: m, rad, s, N in the world frame of the live client (the table frame:
origin at the table centre on its surface, z up), quaternions xyzw; joints
and objects are named, not numbered, so that the file does not depend on
PyBullet's body and joint ids.  What the hand holds is not a separate record:
the robot holds by contact (the guarded close and the balancing law, no
constraint), so the finger joints, the object's pose and the balancing law's
state are what hold it, and restoring them holds it again.
"""

from __future__ import annotations

from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field
from telegrasp.protocol.commands import Posture

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Arm6 = tuple[float, float, float, float, float, float]
Triple = tuple[float, float, float]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class JointState(_Model):
    """One movable joint of the robot."""

    position: float = Field(description="Angle, rad.")
    velocity: float = Field(description="Angular velocity, rad/s.")


class ObjectState(_Model):
    """One scenario object's body."""

    position: Vec3 = Field(description="Base position, m.")
    orientation: Quat = Field(description="Base orientation, xyzw.")
    linear_velocity: Vec3 = Field(description="m/s.")
    angular_velocity: Vec3 = Field(description="rad/s.")
    crushed: bool = Field(False, description="Swapped for its crushed shape.")
    squash: Optional[Vec3] = Field(
        None, description="The crushed shape's squash direction, object frame (unit)."
    )


class BrakeState(_Model):
    """A braked stop of the arm in progress (see ``Arm.freeze``)."""

    position: Arm6 = Field(description="Arm joint angles at its start, rad.")
    velocity: Arm6 = Field(description="Arm joint velocities at its start, rad/s.")
    since_s: float = Field(description="Its start, simulated s.")


class ArmState(_Model):
    """The arm's position servo."""

    target: Arm6 = Field(description="Joint targets, rad.")
    velocity: Arm6 = Field(description="Target joint velocities, rad/s.")
    brake: Optional[BrakeState] = None
    tool_orientation: Quat = Field(description="Grasp-centre orientation translates keep.")


class GripSpecState(_Model):
    """The posture the balancing law grips with (a planned grasp's has its own spread)."""

    spread: tuple[float, float]
    open_shape: dict[str, Triple]
    close_velocity: dict[str, Triple]
    torque_share: dict[str, float]
    grip_synergy: Optional[Triple]


class HeldFingerState(_Model):
    """Joint angles a gripping finger's synergy follows (``Hand._hold_angles``)."""

    finger: str
    joints: list[str]
    angles: list[float]


class ForceWindowState(_Model):
    """The moving mean of one fragile object's squeeze (crush detection)."""

    n: int = Field(ge=1)
    values: list[float]


class CrushState(_Model):
    """One crush of the run."""

    time_s: float
    object: str
    force_n: float


class HandState(_Model):
    """The hand's controller: its mode, the held shape and the balancing law."""

    mode: Literal["shape", "close", "grip"]
    target: dict[str, float] = Field(description="Joint name -> held angle, rad.")
    grip_spec: Optional[GripSpecState] = None
    grip_target_n: float = Field(description="Summed normal force regulated to, N.")
    grip_gain: float
    grip_measured_n: float
    hold_angles: list[HeldFingerState] = Field(default_factory=list)
    force_windows: dict[str, ForceWindowState] = Field(default_factory=dict)
    last_grip_force_n: float = 0.0
    crush_log: list[CrushState] = Field(default_factory=list)


class GraspReportState(_Model):
    """What the last grasp measured."""

    posture: Posture
    level: int = Field(ge=1, le=3)
    target_force_n: float
    contacts: int = Field(ge=0)
    fingers_touching: tuple[str, ...]
    normal_force_n: float
    holding: bool
    crushed: Optional[str]


class FactsState(_Model):
    """What the state reports: posture, grip level, holding, crushed, the rest target."""

    posture: Posture
    grip: int = Field(ge=0, le=3)
    holding: bool
    crushed: bool
    rest_target_mm: Optional[Vec3] = Field(description="Last commanded point, mm.")
    grasp_z: float = Field(description="Grasp-centre height of the last close, m.")
    last_grasp: Optional[GraspReportState] = None


class CandidateState(_Model):
    """An object candidate of the last scan: its id and footprint centre."""

    id: int = Field(ge=1, le=99)
    x_mm: float
    y_mm: float


class WorldState(_Model):
    """The whole simulated world at one physics step."""

    steps: int = Field(ge=0, description="Physics steps since the world began.")
    time_s: float = Field(ge=0.0, description="Simulated time, s.")
    running: Optional[str] = Field(
        description="The command that was running; it does not resume (the arm is braked "
        "to rest and a grip keeps gripping, as after a failed command)."
    )
    joints: dict[str, JointState] = Field(description="Every movable joint, by name.")
    arm: ArmState
    hand: HandState
    facts: FactsState
    objects: dict[str, ObjectState] = Field(description="Every scenario object, by name.")
    held_object: Optional[str] = Field(
        None, description="The object two or more fingers touch (for a person reading the "
        "file: restoring the fingers and the object is what holds it again)."
    )
    candidates: Optional[list[CandidateState]] = Field(
        description="The autonomous mode's candidates (None without it); their ids are "
        "kept across a restart."
    )
    scan_failures: int = Field(0, ge=0)
