"""Settings of the simulated robot (the ``[executor.robot]`` section)."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from telegrasp.shared.scenario import SCENARIO_DIR


class PerceptionConfig(BaseModel):
    """The depth-camera perception of the autonomous mode (``telegrasp.executor.perception``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    width: int = Field(
        480, ge=64, le=1920,
        description="Depth render width, pixels (same aspect as the stream: marker pixels "
        "are scaled to it). 320 x 240 gives about 4 mm per pixel on the table.",
    )
    height: int = Field(360, ge=48, le=1080, description="Depth render height, pixels.")
    table_clearance_mm: float = Field(
        4.0, gt=0.0, le=50.0,
        description="Points less than this above the table plane (z = 0) are table, mm.",
    )
    robot_margin_mm: float = Field(
        8.0, ge=0.0, le=50.0,
        description="The robot's link shapes are inflated by this for the self-filter, mm.",
    )
    fixture_margin_mm: float = Field(
        3.0, ge=0.0, le=100.0,
        description="The known boxes' footprints are masked with this margin, mm.",
    )
    gap_factor: float = Field(
        3.0, gt=0.5, le=20.0,
        description="Neighbouring depth pixels belong to one object when their points are "
        "closer than this many pixel footprints (range x pixel angle; 3 allows surfaces "
        "seen up to about 70 degrees off face-on), unitless.",
    )
    min_gap_mm: float = Field(
        2.0, gt=0.1, le=50.0, description="Floor of that neighbour distance, mm."
    )
    min_points: int = Field(
        40, ge=1, le=100000,
        description="Clusters with fewer depth pixels are dropped as specks (count).",
    )
    min_height_mm: float = Field(
        8.0, gt=0.0, le=200.0,
        description="Clusters lower than this are not objects (flat debris), mm.",
    )
    max_base_height_mm: float = Field(
        40.0, gt=0.0, le=500.0,
        description="A cluster whose lowest seen point is higher than this is not on the "
        "table (an object in the hand), mm; a sphere's lowest seen point is well above the "
        "table (the apple's: about 16 mm).",
    )
    attach_gap_mm: float = Field(
        20.0, gt=0.0, le=100.0,
        description="A cluster that does not reach the table (a cup's inner wall seen over "
        "its rim) joins the grounded cluster whose top-down outline is within this "
        "distance, mm; else it is dropped as not on the table.",
    )
    occluded_fraction: float = Field(
        0.15, ge=0.0, le=1.0,
        description="An object whose outline lies next to a nearer surface for more than "
        "this fraction is treated as partly hidden (its footprint is mirrored through its "
        "top layer's centre), unitless.",
    )
    model_cell_mm: float = Field(
        3.0, gt=0.5, le=20.0, description="Height-field cell of an object model, mm."
    )
    pole_spacing_mm: float = Field(
        6.0, gt=1.0, le=50.0, description="Spacing of the object point poles, mm."
    )
    match_radius_mm: float = Field(
        40.0, gt=0.0, le=500.0,
        description="A candidate keeps its id across scans if its centre moved less, mm.",
    )
    max_candidates: int = Field(
        9, ge=1, le=16,
        description="Most candidates a scan keeps and reports, count (the protocol lists at "
        "most 16 markers; the limit on what is sent is the 512-byte datagram: a reply that "
        "would not fit drops the markers farthest from the gripper).",
    )
    settle_s: float = Field(
        0.3, ge=0.0, le=5.0,
        description="Rescan this long after a motion ends (objects come to rest), s of "
        "simulated time.",
    )


class PlannerConfig(BaseModel):
    """The point-pole grasp planner (``telegrasp.executor.planner``; Reichert et al. 2015)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    distance_unit_mm: float = Field(
        10.0, gt=0.1, le=1000.0,
        description="Unit of the distance d in Eq. 1's force magnitude e^-d, mm (10: cm).",
    )
    pair_cos_max: float = Field(
        0.0, ge=-1.0, le=1.0,
        description="Eq. 2: an object pole attracts a manipulator pole only when the dot "
        "product of their normals is below this (0: opposing, as in the equation).",
    )
    max_iterations: int = Field(
        400, ge=1, le=100000,
        description="Iteration budget of the pole simulation per plan (count).",
    )
    stall_frames: int = Field(
        30, ge=1, le=10000,
        description="The pole simulation ends early after this many frames in a row that "
        "moved nothing (every candidate collided), count.",
    )
    iterations_per_step: int = Field(
        8, ge=1, le=1000,
        description="Planner iterations run per physics step while planning (count); the "
        "rest of the robot keeps stepping.",
    )
    dt_per_mm: float = Field(
        0.02, gt=0.0, le=10.0,
        description="Eqs. 5-6 time frame per mm of mean pole distance (arbitrary time "
        "unit / mm).",
    )
    damping: float = Field(
        0.5, ge=0.0, lt=1.0,
        description="Fraction of the joint velocities removed after every time frame "
        "(viscous damping, so the simulation comes to rest), unitless.",
    )
    max_step_mm: float = Field(
        4.0, gt=0.05, le=50.0,
        description="Largest pole displacement of one time frame (a trust region on the "
        "Eq. 6 update), mm.",
    )
    clearance_mm: float = Field(
        1.0, ge=0.0, le=20.0,
        description="An accepted posture keeps every robot link at least this far from the "
        "table, the perceived objects and the boxes, mm.",
    )
    contact_mm: float = Field(
        12.0, gt=0.0, le=30.0,
        description="A manipulator pole this close to the object's surface is a contact for "
        "the force-closure test, mm; the guarded close of the execution closes the rest "
        "of the gap against the real object.",
    )
    friction: float = Field(
        0.5, gt=0.0, le=3.0,
        description="Friction coefficient of the closure test's contact cones (8-edge "
        "pyramids), unitless; below the simulated fingers' 1.08 for margin.",
    )
    min_quality: float = Field(
        0.05, ge=0.0, le=1.0,
        description="Force closure needs the origin at least this deep inside the grasp "
        "wrench space hull (epsilon quality, unit wrenches, torque / characteristic length).",
    )
    approach_clearance_mm: float = Field(
        25.0, gt=0.0, le=200.0,
        description="The approach pose keeps the open hand this far above the object's "
        "top, mm.",
    )
    fingertip_table_mm: float = Field(
        8.0, gt=0.0, le=100.0,
        description="The approach descent stops with the fingertips this far above the "
        "table, mm.",
    )
    grasp_depth_mm: float = Field(
        45.0, gt=0.0, le=200.0,
        description="The approach lowers the fingertips this far below the object's top "
        "(no lower than fingertip_table_mm): a tall object is taken around its upper "
        "part, mm.",
    )
    room_mm: float = Field(
        8.0, gt=0.0, le=100.0,
        description="An approach whose hand keeps this clearance from everything at the "
        "bottom of its descent (room to close the fingers) is taken without trying further "
        "yaws, mm.",
    )
    open_margin_mm: float = Field(
        10.0, gt=0.0, le=100.0,
        description="The pre-shape opens the fingertips this far beyond the object's "
        "half-width along the closing line, mm.",
    )
    grip_level: int = Field(
        1, ge=1, le=3,
        description="Grip level of the autonomous grasp (1 = 20 %, 2 = 50 %, 3 = 100 % of "
        "max_grip_force_n); perception cannot tell a paper cup from a mug, and level 1 "
        "holds every scenario object.",
    )
    close_backoff_rad: float = Field(
        0.15, ge=0.0, le=1.0,
        description="The hand follows the planned path up to this far (per joint) short of "
        "the planned closure; the guarded close does the rest against real contact, rad.",
    )
    release_clearance_mm: float = Field(
        25.0, gt=0.0, le=200.0,
        description="A placed object is released with its bottom this far above the box "
        "floor, mm.",
    )
    travel_speed_mm_s: float = Field(
        200.0, gt=10.0, le=1000.0,
        description="Mean speed of the autonomous mode's straight-line moves, mm/s.",
    )


class AutonomousConfig(BaseModel):
    """Object-selection mode: ``[A,G,id]`` / ``[A,P,box]`` (PROTOCOL.md §2.1)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(
        True,
        description="Perceive the objects, report candidates and boxes in every reply and "
        "accept [A,G]/[A,P] (on/off); off refuses them UNSUPPORTED.",
    )
    perception: PerceptionConfig = Field(
        default_factory=PerceptionConfig, description="Depth perception."
    )
    planner: PlannerConfig = Field(
        default_factory=PlannerConfig, description="Point-pole grasp planner and execution."
    )


class RobotConfig(BaseModel):
    """The PyBullet robot: physics, motion, grasp and scene settings."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    physics_hz: float = Field(
        240.0, ge=60.0, le=2000.0,
        description="Physics step rate, Hz of simulated time (PyBullet's default 240).",
    )
    solver_iterations: int = Field(
        150, ge=10, le=1000,
        description=(
            "Constraint-solver iterations per step (count). About 150 are needed for "
            "joint force limits to bind; at PyBullet's default 50 a finger reaches "
            "only about 0.8 of its limit and grip levels blur."
        ),
    )
    solver_residual_threshold: float = Field(
        1e-5, gt=0.0, le=1e-2,
        description="The solver stops iterating early once its velocity residual is "
        "below this (m/s); 1e-5 halves the step cost against PyBullet's 1e-7 with the same "
        "grip forces.",
    )
    realtime: bool = Field(
        True,
        description="Pace the physics thread against the wall clock (on/off); off runs "
        "as fast as the CPU allows (benchmarks).",
    )
    raise_priority: bool = Field(
        True,
        description="Run the physics thread at a raised priority (nice -10) where the "
        "system allows it (CAP_SYS_NICE or a nice limit), so other work on the machine "
        "takes less of its real time; the log says what it got.",
    )
    clock_log_s: float = Field(
        0.0,
        ge=0.0,
        description="Log the physics clock (simulated and wall-clock time, the real-time "
        "factor since the last line) at info level this often, s; 0 = never. bench soak "
        "reads it to measure the physics real-time factor under load.",
    )
    scenario: Path = Field(
        SCENARIO_DIR / "default.toml",
        description="Scenario TOML file (path): table, objects, boxes.",
    )
    render: bool = Field(
        False,
        description="Load PyBullet's EGL renderer plugin so periodic hooks can render "
        "camera images (on/off).",
    )
    start_mm: tuple[float, float, float] = Field(
        (0.0, 0.0, 200.0),
        description="Start position of the grasp centre in the table frame, mm; the "
        "grasp's automatic ascent returns to its height.",
    )
    workspace_min_mm: tuple[float, float, float] = Field(
        (-250.0, -250.0, 20.0),
        description="Lower corner of the allowed grasp-centre box, table frame, mm.",
    )
    workspace_max_mm: tuple[float, float, float] = Field(
        (250.0, 250.0, 420.0),
        description="Upper corner of the allowed grasp-centre box, table frame, mm "
        "(default: the paper's 50 x 50 x 40 cm).",
    )
    base_mm: tuple[float, float, float] = Field(
        (-400.0, 0.0, 0.0),
        description="Arm base position in the table frame, mm (the workspace is centred "
        "40 cm in front of it).",
    )
    ik_tolerance_mm: float = Field(
        2.0, gt=0.0, le=20.0,
        description="A target whose inverse-kinematics residual exceeds this is refused "
        "(IK_MISS), mm.",
    )
    move_duration_s: float = Field(
        0.75, gt=0.05, le=0.95,
        description="Duration of a translate's minimum-jerk profile, s of simulated time "
        "(the rest of the 1 s budget settles the tracking error).",
    )
    move_tolerance_mm: float = Field(
        2.0, gt=0.0, le=20.0,
        description="A translate ends as done once the grasp centre is this close to the "
        "target, mm.",
    )
    ik_every_steps: int = Field(
        4, ge=1, le=16,
        description="Inverse kinematics is recomputed every this many physics steps "
        "(count); the joint targets are interpolated linearly in between, so every 4 is as "
        "smooth and accurate as every step at half the cost.",
    )
    max_grip_force_n: float = Field(
        30.0, gt=0.0, le=200.0,
        description="Summed normal force of all finger contacts at grip level 3 (100 %), "
        "N; levels 1 and 2 ask for 20 % and 50 % of it.",
    )
    guard_torque_nm: float = Field(
        0.1, gt=0.0, le=2.0,
        description="Joint torque limit while a finger closes toward first contact (the "
        "guarded close), N·m; low so the touch does not shove the object.",
    )
    close_timeout_s: float = Field(
        1.6, gt=0.1, le=10.0,
        description="Longest guarded close before the hand gives up waiting for contact "
        "on every finger, s of simulated time.",
    )
    squeeze_s: float = Field(
        0.5, gt=0.05, le=5.0,
        description="Time spent ramping and balancing the grip force before the ascent, s "
        "of simulated time.",
    )
    ascent_speed_mm_s: float = Field(
        150.0, gt=10.0, le=1000.0,
        description="Mean speed of the automatic ascent after a grasp, mm/s.",
    )
    release_s: float = Field(
        0.6, gt=0.05, le=5.0,
        description="Time to open into a posture's pre-shape, s of simulated time.",
    )
    autonomous: AutonomousConfig = Field(
        default_factory=AutonomousConfig,
        description="The autonomous object-selection mode (perception and grasp planner).",
    )
    state_hz: float = Field(
        60.0, gt=1.0, le=1000.0,
        description="Rate of the cached state snapshot and the laser-dot update, Hz of "
        "simulated time.",
    )

    @field_validator("scenario")
    @classmethod
    def _scenario_exists(cls, value: Path) -> Path:
        if not Path(value).is_file():
            raise ValueError(f"scenario file {value} does not exist")
        return Path(value)

    @model_validator(mode="after")
    def _check_box(self) -> RobotConfig:
        lo, hi = self.workspace_min_mm, self.workspace_max_mm
        if any(a >= b for a, b in zip(lo, hi, strict=False)):
            raise ValueError(f"workspace_min_mm {lo} must be below workspace_max_mm {hi} "
                             "on every axis")
        if any(not a <= s <= b for a, s, b in zip(lo, self.start_mm, hi, strict=False)):
            raise ValueError(f"start_mm {self.start_mm} lies outside the workspace")
        return self

    @property
    def dt(self) -> float:
        """Physics step, s."""
        return 1.0 / self.physics_hz
