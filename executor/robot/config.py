"""Settings of the simulated robot (the ``[executor.robot]`` section)."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from shared.config import default_config_dir

#: The scenario files shipped with the project (``$TELEGRASP_CONFIG_DIR/scenarios`` if set).
SCENARIO_DIR = default_config_dir() / "scenarios"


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
