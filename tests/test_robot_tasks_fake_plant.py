"""The command tasks and their runner against a test plant, without PyBullet.

The test plant is a point tool that goes where the arm is sent (an instant
servo), stopped by an optional wall, with a hand whose close and shaping take
a few steps and whose contacts are whatever the test says.  The tasks see it
only through the :class:`~telegrasp.executor.robot.plant.Plant` interface.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import Generator, Sequence

import numpy as np
import pytest
from numpy.typing import NDArray
from telegrasp.executor.robot import tasks
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.hand import PostureSpec
from telegrasp.executor.robot.plant import (
    FingerContact,
    JointLayout,
    Plant,
    RobotFacts,
    Segment,
    Task,
)
from telegrasp.protocol.commands import Axis, Grasp, Posture, Translate
from telegrasp.protocol.reasons import Reason
from telegrasp.protocol.robot_port import Outcome


class FakePlant:
    """A plant without physics (see the module doc).

    Parameters
    ----------
    wall_x_m : float
        The tool cannot pass this x (m): a translate beyond it stops short.
    reach_m : float
        Targets farther than this from the origin are out of reach (IK misses).
    touching : tuple of str
        Fingers that touch something once the hand grips.
    holds : bool
        What they touch is held (a movable body between two fingers or more).
    """

    def __init__(self, wall_x_m: float = math.inf, reach_m: float = 0.6,
                 touching: tuple[str, ...] = (), holds: bool = False) -> None:
        self.config = RobotConfig(autonomous={"enabled": False})
        self.time = 0.0
        self.facts = RobotFacts()
        self.layout = JointLayout(arm_cols=list(range(6)), hand_joints=[], hand_cols=[])
        self.tool = np.array([0.0, 0.0, 0.2])  # the grasp centre, m
        self.goal = self.tool.copy()  # where the arm is sent, m
        self.wall_x_m = wall_x_m
        self.reach_m = reach_m
        self.touching = touching
        self.object_held = holds
        self.mode = "shape"
        self.grip_force_n = 0.0
        self.freezes: list[bool] = []  # the brake flag of every freeze
        self.events: list[object] = []
        self.fail_move_at: int | None = None  # a move raises at this step

    def physics_step(self) -> None:
        """One physics step: the tool follows its goal up to the wall."""
        self.tool = self.goal.copy()
        self.tool[0] = min(self.tool[0], self.wall_x_m)
        self.time += self.config.dt

    def place(self, xyz_m: Sequence[float]) -> None:
        """Put the tool at ``xyz_m`` at rest."""
        self.tool = np.asarray(xyz_m, dtype=float)
        self.goal = self.tool.copy()

    # ------------------------------------------------------------ the plant

    def grasp_centre(self) -> NDArray[np.float64]:
        return self.tool.copy()

    def all_joint_q(self) -> NDArray[np.float64]:
        return np.concatenate([self.goal, np.zeros(3)])

    def solve_ik(self, target: NDArray[np.float64], iterations: int,
                 orientation: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        return np.concatenate([np.asarray(target, dtype=float), np.zeros(3)])

    def ik_error(self, target: NDArray[np.float64],
                 orientation: NDArray[np.float64] | None = None) -> float:
        return 0.0 if float(np.linalg.norm(target)) <= self.reach_m else math.inf

    def move_arm(self, start: NDArray[np.float64], target: NDArray[np.float64],
                 duration: float, orientation: NDArray[np.float64] | None = None,
                 guard: bool = False) -> Segment:
        self.events.append("move")
        n = max(1, round(duration / self.config.dt))
        for k in range(n):
            if k == self.fail_move_at:
                raise RuntimeError("motion bug")
            self.goal = start + (target - start) * (k + 1) / n
            yield

    def hold_arm(self, q: NDArray[np.float64]) -> None:
        self.goal = np.asarray(q[:3], dtype=float)

    def freeze(self, brake: bool = False) -> None:
        self.freezes.append(brake)
        self.goal = self.tool.copy()

    def set_tool_orientation(self, orientation: NDArray[np.float64]) -> None:
        self.events.append("orientation")

    def hand_shaped(self) -> bool:
        return self.mode == "shape"

    def open_shape(self, posture: Posture) -> dict[int, float]:
        return {0: float(list(Posture).index(posture))}

    def shape_hand(self, shape: dict[int, float], duration: float) -> Segment:
        self.mode = "shape"
        self.events.append(("shape", shape))
        for _ in range(round(duration / self.config.dt)):
            yield

    def set_hand_shape(self, shape: dict[int, float]) -> None:
        self.events.append(("hand", shape))

    def close_hand(self, spec: PostureSpec) -> Segment:
        self.mode = "close"
        self.events.append("close")
        for _ in range(10):
            yield

    def grip(self, spec: PostureSpec) -> None:
        self.mode = "grip"
        self.events.append("grip")

    def set_grip_force(self, force_n: float) -> None:
        self.grip_force_n = force_n

    def release_grip(self) -> None:
        self.events.append("release")

    def finger_contacts(self) -> dict[str, FingerContact]:
        if self.mode != "grip":
            return {}
        share = self.grip_force_n / max(len(self.touching), 1)
        return {f: FingerContact(np.zeros(3), np.array([0.0, 0.0, 1.0]), share, 0)
                for f in self.touching}

    def holds(self, contacts: dict[str, FingerContact]) -> bool:
        return self.object_held and len(contacts) >= 2

    def plan_grasp(self, candidate: object) -> Generator[None, None, object]:
        raise NotImplementedError("no planner on this plant")

    def path_grasp_points(self, path: Sequence[NDArray[np.float64]]
                          ) -> list[NDArray[np.float64]]:
        return [np.asarray(q[:3], dtype=float) for q in path]

    def tallest_candidate(self) -> float:
        return 0.0


def _run(plant: FakePlant, task: Task, seconds: float = 10.0) -> list[Outcome]:
    """Run ``task`` to its end as the simulation does: the task, then the physics."""
    got: list[Outcome] = []
    runner = tasks.TaskRunner(plant)
    runner.start(task, got.append)
    end = plant.time + seconds
    while runner.busy and plant.time < end:
        runner.step()
        plant.physics_step()
    assert not runner.busy, "the task did not end"
    return got


def _translate(plant: Plant, axis: Axis, mm: int) -> Task:
    refusal, task = tasks.plan_translate(plant, Translate(axis, mm))
    assert refusal is None and task is not None, refusal
    return task


# ------------------------------------------------------------------ translate


def test_a_translate_ends_ok_when_the_plant_reaches_the_target() -> None:
    plant = FakePlant()
    got = _run(plant, _translate(plant, Axis.X, 50))
    assert len(got) == 1 and got[0].ok and got[0].reason is None, got
    assert got[0].detail == "reached within 0.00 mm"
    assert plant.tool == pytest.approx([0.05, 0.0, 0.2])
    assert plant.facts.rest_target_mm == pytest.approx([50.0, 0.0, 200.0])
    assert plant.freezes == []


def test_a_translate_ends_blocked_when_the_plant_stops_short() -> None:
    plant = FakePlant(wall_x_m=0.02)
    t0 = plant.time
    got = _run(plant, _translate(plant, Axis.X, 50))
    assert got == [Outcome(False, Reason.BLOCKED, "ended 30.0 mm from the target")]
    # It settled for the rest of the 1 s budget before giving up, and the next
    # translate measures from the commanded point all the same.
    assert plant.time - t0 == pytest.approx(1.0, abs=2 * plant.config.dt)
    assert plant.facts.rest_target_mm == pytest.approx([50.0, 0.0, 200.0])


def test_translates_measure_from_the_last_commanded_point() -> None:
    plant = FakePlant()
    _run(plant, _translate(plant, Axis.Z, -50))
    plant.place(plant.tool + [0.0005, 0.0, 0.0])  # tracking error: 0.5 mm off
    _run(plant, _translate(plant, Axis.Y, 20))
    assert plant.facts.rest_target_mm == pytest.approx([0.0, 20.0, 150.0])


def test_translate_refusals_name_the_reason_and_start_nothing() -> None:
    plant = FakePlant(reach_m=0.35)
    plant.facts.rest_target_mm = np.array([200.0, 0.0, 200.0])
    assert tasks.plan_translate(plant, Translate(Axis.X, 60)) == (Reason.WORKSPACE, None)
    # Within 1 mm of the workspace's edge: put on the edge rather than refused.
    plant.facts.rest_target_mm = np.array([249.5, 0.0, 200.0])
    refusal, task = tasks.plan_translate(plant, Translate(Axis.X, 1))
    assert refusal is None and task is not None
    assert _run(plant, task)[0].ok
    assert plant.facts.rest_target_mm == pytest.approx([250.0, 0.0, 200.0])
    plant.events.clear()
    # In the workspace but out of reach.
    plant.facts.rest_target_mm = np.array([200.0, 0.0, 200.0])
    assert tasks.plan_translate(plant, Translate(Axis.Z, 100)) == (Reason.IK_MISS, None)
    assert plant.events == []


# ---------------------------------------------------------------------- grasp


def test_a_grasp_closes_ascends_and_ends_grasp_empty_when_nothing_is_held() -> None:
    plant = FakePlant()
    plant.place([0.0, 0.0, 0.05])
    cmd = Grasp(Posture.THREE_FINGER, 2)
    target_n = plant.config.max_grip_force_n * cmd.force_fraction
    got = _run(plant, tasks.grasp_task(plant, cmd))
    assert got == [Outcome(False, Reason.GRASP_EMPTY, "0 finger(s) touching (), summed "
                           f"normal force 0.0 N of {target_n:.1f} N asked")]
    # Already open in that posture: no pre-shape; close, grip, then the ascent.
    assert plant.events == ["close", "grip", "move"]
    assert plant.tool == pytest.approx([0.0, 0.0, plant.config.start_mm[2] / 1000])
    assert plant.grip_force_n == pytest.approx(target_n)
    facts = plant.facts
    assert facts.grip == 2 and not facts.holding and not facts.crushed
    assert facts.grasp_z == pytest.approx(0.05)
    assert facts.rest_target_mm == pytest.approx([0.0, 0.0, 200.0])
    assert facts.last_grasp is not None and not facts.last_grasp.holding
    assert facts.last_grasp.contacts == 0


def test_a_grasp_that_holds_ends_ok_and_reports_the_contacts() -> None:
    plant = FakePlant(touching=("f1", "f2", "thumb"), holds=True)
    plant.place([0.0, 0.0, 0.05])
    got = _run(plant, tasks.grasp_task(plant, Grasp(Posture.PARALLEL, 1)))
    assert got[0].ok, got
    assert got[0].detail.startswith("holding; 3 finger(s) touching (f1, f2, thumb)")
    # Not open in the parallel posture yet: pre-shaped first.
    assert plant.events[:2] == [("shape", plant.open_shape(Posture.PARALLEL)), "close"]
    report = plant.facts.last_grasp
    assert report is not None and report.holding and report.contacts == 3
    assert report.fingers_touching == ("f1", "f2", "thumb")
    assert plant.facts.holding and plant.facts.posture is Posture.PARALLEL


def test_a_grasp_that_crushed_its_object_ends_crushed() -> None:
    plant = FakePlant(touching=("f1", "thumb"), holds=True)
    task = tasks.grasp_task(plant, Grasp(Posture.THREE_FINGER, 3))
    got: list[Outcome] = []
    runner = tasks.TaskRunner(plant)
    runner.start(task, got.append)
    for _ in range(20):  # into the close; the hand's crush detection reports it
        runner.step()
        plant.physics_step()
    assert plant.facts.last_grasp is not None
    plant.facts.last_grasp.crushed = "paper_cup"
    while runner.busy:
        runner.step()
        plant.physics_step()
    assert got[0].reason == Reason.CRUSHED
    assert got[0].detail.startswith("paper_cup crushed; still held; 2 finger(s)")


def test_a_release_opens_the_hand_in_the_posture() -> None:
    plant = FakePlant()
    plant.facts.grip = 2
    got = _run(plant, tasks.release_task(plant, Posture.PARALLEL))
    assert got == [Outcome(True, None, "open in posture p")]
    assert plant.events == ["release", ("shape", plant.open_shape(Posture.PARALLEL))]
    assert plant.facts.grip == 0 and plant.facts.posture is Posture.PARALLEL


# ------------------------------------------------------------- stop and faults


def test_a_stop_ends_the_running_task_stopped_and_holds_the_arm_where_it_is() -> None:
    plant = FakePlant()
    got: list[Outcome] = []
    runner = tasks.TaskRunner(plant)
    task = _translate(plant, Axis.X, 100)
    runner.start(task, got.append)
    for _ in range(40):
        runner.step()
        plant.physics_step()
    here = plant.tool.copy()
    assert 0.0 < here[0] < 0.1  # on its way
    runner.halt(Reason.STOPPED, "stop command")
    assert got == [Outcome(False, Reason.STOPPED, "stop command")]
    assert not runner.busy
    # A halt is a dead stop (no braking ramp: that is for failures); the next
    # translate measures from where the arm stopped.
    assert plant.freezes == [False]
    assert plant.facts.rest_target_mm is None
    with pytest.raises(StopIteration):
        next(task)  # the task was closed
    for _ in range(40):
        runner.step()
        plant.physics_step()
    assert plant.tool == pytest.approx(here)
    runner.halt(Reason.STOPPED, "again")  # nothing running: only the hold
    assert len(got) == 1 and plant.freezes == [False, False]


def test_a_task_that_raises_ends_internal_and_the_arm_is_braked_to_rest() -> None:
    plant = FakePlant()
    plant.fail_move_at = 30
    got = _run(plant, _translate(plant, Axis.X, 100))
    assert got == [Outcome(False, Reason.INTERNAL, "RuntimeError: motion bug")]
    assert plant.freezes == [True]
    assert plant.facts.rest_target_mm is None
    assert 0.0 < plant.tool[0] < 0.1


def test_a_task_that_aborts_ends_with_the_abort_reason_and_is_braked() -> None:
    plant = FakePlant()

    def reach(target: NDArray[np.float64]) -> Task:
        yield from tasks.line(plant, target, None, 100.0)
        return Outcome(True, None, "there")

    got = _run(plant, reach(np.array([2.0, 0.0, 0.2])))
    assert len(got) == 1 and got[0].reason == Reason.IK_MISS, got
    assert got[0].detail.endswith("the arm did not start")
    assert plant.freezes == [True] and plant.events == []
    assert plant.tool == pytest.approx([0.0, 0.0, 0.2])


def test_the_runner_ends_each_task_once_after_its_on_end_hook() -> None:
    plant = FakePlant()
    order: list[object] = []
    runner = tasks.TaskRunner(plant, lambda: order.append(("end", runner.busy)))
    runner.start(_translate(plant, Axis.Z, 10), lambda o: order.append(o.ok))
    while runner.busy:
        runner.step()
        plant.physics_step()
    runner.cancel(Reason.CLOSED, "robot shut down")  # nothing running: nothing more
    assert order == [("end", False), True]


# -------------------------------------------------------------------- no physics


def test_the_tasks_run_on_this_plant_without_pybullet() -> None:
    """In a fresh interpreter (this suite's leak check imports PyBullet)."""
    here = Path(__file__).resolve().parent
    code = (
        "import sys\n"
        f"sys.path.insert(0, {str(here)!r})\n"
        "import test_robot_tasks_fake_plant as t\n"
        "t.test_a_translate_ends_ok_when_the_plant_reaches_the_target()\n"
        "t.test_a_grasp_closes_ascends_and_ends_grasp_empty_when_nothing_is_held()\n"
        "t.test_a_task_that_raises_ends_internal_and_the_arm_is_braked_to_rest()\n"
        "assert 'pybullet' not in sys.modules, 'pybullet was imported'\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
