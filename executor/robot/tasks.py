"""The command tasks: translate, blind grasp, release, autonomous grasp and place.

A task is a generator advanced once per physics step that returns an
:class:`~telegrasp.protocol.robot_port.Outcome`.  It sequences motion segments
and reads the robot's facts through :class:`~telegrasp.executor.robot.plant.Plant`
only, so it knows nothing of the physics engine.  :class:`TaskRunner` runs one
task at a time: a task that must stop before a motion goes wrong raises
:class:`~telegrasp.executor.robot.plant.TaskAbort`, and one that fails raises
anything else (``INTERNAL``); either way the arm is braked to rest with the
grip kept.  A halt (a stop, the watchdog) holds the arm where it is at once.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Callable, Generator

import numpy as np
from numpy.typing import NDArray
from telegrasp.executor.robot.hand import POSTURES, PostureSpec
from telegrasp.executor.robot.motion import outside_workspace
from telegrasp.executor.robot.plant import GraspReport, Plant, Segment, Task, TaskAbort
from telegrasp.executor.robot.urdf import FINGERS
from telegrasp.protocol.commands import Grasp, Posture, Translate
from telegrasp.protocol.reasons import Reason
from telegrasp.protocol.robot_port import DoneCallback, Outcome
from telegrasp.shared.scenario import BoxSpec

if TYPE_CHECKING:
    from telegrasp.executor.perception.scanner import Candidate
    from telegrasp.executor.planner.planner import Plan

log = logging.getLogger(__name__)

_AXIS = {"x": 0, "y": 1, "z": 2}


class TaskRunner:
    """Runs one task at a time on ``plant``; every accepted task ends exactly once.

    Parameters
    ----------
    plant : Plant
        What the tasks drive.
    on_end : callable
        Called when a task has ended, before its ``done`` callback (the robot
        publishes its new state there, so the completion carries it).
    """

    def __init__(self, plant: Plant, on_end: Callable[[], None] = lambda: None) -> None:
        self._plant = plant
        self._on_end = on_end
        self._task: Task | None = None
        self._done: DoneCallback | None = None

    @property
    def busy(self) -> bool:
        """A task is running."""
        return self._task is not None

    def start(self, task: Task, done: DoneCallback) -> None:
        """Run ``task`` from the next :meth:`step`; ``done`` gets its outcome."""
        self._task, self._done = task, done

    def step(self) -> None:
        """Advance the running task once (before the physics step).

        A task that returns ends with its outcome.  One that aborts
        (:class:`TaskAbort`) ends with the abort's reason, one that raises
        anything else with ``INTERNAL`` and the exception; after either the
        arm is braked to rest with the grip kept, and the next translate
        measures from where the arm comes to rest.
        """
        if self._task is None:
            return
        try:
            next(self._task)
        except StopIteration as stop:
            self._finish(stop.value)
        except TaskAbort as abort:
            # The task has ended itself (the generator is finished).
            log.warning("command ended %s: %s", abort.reason, abort.detail)
            self._hold_after_failure()
            self._finish(Outcome(False, abort.reason, abort.detail))
        except Exception as exc:
            # A bug in a task (the planner runs inside one) must not
            # end the physics thread: hold, keep the grip, report it.
            log.exception("command failed inside the robot; holding")
            self._hold_after_failure()
            self._finish(Outcome(False, Reason.INTERNAL, f"{type(exc).__name__}: {exc}"))

    def halt(self, reason: str, detail: str) -> None:
        """Stop motion at once and keep the grip; the running task ends with ``reason``.

        The next translate measures from where the arm stopped, not from the
        target the halted motion was heading for (which made a [z,+10] after a
        halted [x,+100] jump back along x).
        """
        self._plant.freeze()
        self._plant.facts.rest_target_mm = None
        self.cancel(reason, detail)

    def cancel(self, reason: str, detail: str) -> None:
        """End the running task (if any) with ``reason``; nothing moves."""
        if self._task is not None:
            self._task.close()
            self._finish(Outcome(False, reason, detail))

    def _hold_after_failure(self) -> None:
        self._plant.freeze(brake=True)
        self._plant.facts.rest_target_mm = None

    def _finish(self, outcome: Outcome) -> None:
        done = self._done
        self._task, self._done = None, None
        self._on_end()
        if done is not None:
            done(outcome)


def wait(plant: Plant, seconds: float) -> Segment:
    """Do nothing for ``seconds`` (rounded to whole physics steps)."""
    for _ in range(round(seconds / plant.config.dt)):
        yield


# ------------------------------------------------------------------ translate


def rest_target_mm(plant: Plant) -> NDArray[np.float64]:
    """Where the grasp centre should be at rest (the last commanded point), mm."""
    facts = plant.facts
    if facts.rest_target_mm is None:
        facts.rest_target_mm = plant.grasp_centre() * 1000
    return facts.rest_target_mm


def plan_translate(plant: Plant, cmd: Translate) -> tuple[Reason | None, Task | None]:
    """The task of ``cmd``, or why it is refused (``WORKSPACE``, ``IK_MISS``).

    The step is measured from where the arm is meant to be (its last
    commanded point), so steps do not accumulate tracking error.
    """
    cfg = plant.config
    start = plant.grasp_centre()
    base = np.asarray(rest_target_mm(plant), dtype=float)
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
        return Reason.WORKSPACE, None
    target = target_mm / 1000
    q_goal = plant.solve_ik(target, 6)
    err = plant.ik_error(target)
    if err * 1000 > cfg.ik_tolerance_mm:
        log.info("refused %s: IK residual %.1f mm", cmd, err * 1000)
        return Reason.IK_MISS, None
    return None, translate_task(plant, start, target, q_goal)


def translate_task(plant: Plant, start: NDArray[np.float64], target: NDArray[np.float64],
                   q_goal: NDArray[np.float64]) -> Task:
    """Straight line ``start -> target`` (m), then settle; ``BLOCKED`` when it ends short."""
    cfg = plant.config
    yield from plant.move_arm(start, target, cfg.move_duration_s)
    # Settle until within tolerance, within the 1 s budget.
    plant.hold_arm(q_goal)
    deadline = plant.time + max(0.0, 1.0 - cfg.move_duration_s - 2 * cfg.dt)
    while True:
        err = float(np.linalg.norm(plant.grasp_centre() - target)) * 1000
        if err <= cfg.move_tolerance_mm * 0.5 or plant.time >= deadline:
            break
        yield
    plant.facts.rest_target_mm = target * 1000
    if err > cfg.move_tolerance_mm:
        return Outcome(False, Reason.BLOCKED, f"ended {err:.1f} mm from the target")
    return Outcome(True, None, f"reached within {err:.2f} mm")


def line(plant: Plant, target: NDArray[np.float64], orientation: NDArray[np.float64] | None,
         speed_mm_s: float) -> Segment:
    """Straight-line move of the grasp centre to ``target`` (m), then settle.

    Raises
    ------
    TaskAbort
        ``IK_MISS`` when inverse kinematics misses ``target`` (checked
        before the move: the arm does not start) or a point on the way
        (the arm is held where it is) by more than ``ik_tolerance_mm``.
    """
    tol = plant.config.ik_tolerance_mm
    plant.solve_ik(target, 6, orientation)
    err = plant.ik_error(target, orientation) * 1000
    if err > tol:
        raise TaskAbort(Reason.IK_MISS, f"{np.round(target * 1000, 1).tolist()} mm is not "
                        f"reachable (IK residual {err:.1f} mm); the arm did not start")
    here = plant.grasp_centre()
    dist = float(np.linalg.norm(target - here)) * 1000
    yield from plant.move_arm(here, target, max(0.3, dist / speed_mm_s), orientation,
                              guard=True)
    plant.hold_arm(plant.solve_ik(target, 4, orientation))
    err = plant.ik_error(target, orientation) * 1000
    if err > tol:
        raise TaskAbort(Reason.IK_MISS, f"{np.round(target * 1000, 1).tolist()} mm is not "
                        f"reachable (IK residual {err:.1f} mm)")
    yield from wait(plant, 0.15)


# ---------------------------------------------------------------------- grasp


def grasp_task(plant: Plant, cmd: Grasp, spec: PostureSpec | None = None) -> Task:
    """Blind grasp ``cmd``; ``spec`` replaces the posture's (the hand is then pre-shaped).

    Pre-shape, guarded close, force ramp to the level's target, automatic
    ascent to the start height; ``CRUSHED`` or ``GRASP_EMPTY`` when the hand
    crushed its object or holds nothing after the ascent.
    """
    cfg, facts = plant.config, plant.facts
    preshaped = spec is not None
    spec = spec if spec is not None else POSTURES[cmd.posture]
    facts.crushed = False
    report = GraspReport(cmd.posture, cmd.level, cfg.max_grip_force_n * cmd.force_fraction)
    facts.last_grasp = report
    facts.grip = cmd.level
    # 1. Pre-shape if the hand is not open in this posture already.
    if not preshaped and (facts.posture is not cmd.posture or not plant.hand_shaped()):
        yield from plant.shape_hand(plant.open_shape(cmd.posture), 0.4)
    facts.posture = cmd.posture
    # 2. Guarded close.
    yield from plant.close_hand(spec)
    # 3. Balance and ramp the force to the level's target.
    plant.grip(spec)
    t1 = plant.time
    while plant.time - t1 < cfg.squeeze_s:
        ramp = min(1.0, (plant.time - t1) / (0.6 * cfg.squeeze_s))
        plant.set_grip_force(report.target_force_n * (0.3 + 0.7 * ramp))
        yield
    plant.set_grip_force(report.target_force_n)
    # 4. Automatic ascent to the start height.
    top = yield from _ascend(plant)
    facts.rest_target_mm = top * 1000
    return _grasp_outcome(plant, report)


def _ascend(plant: Plant) -> Generator[None, None, NDArray[np.float64]]:
    """Up to the start height at the ascent speed, then settle; returns the top (m)."""
    cfg = plant.config
    here = plant.grasp_centre()
    plant.facts.grasp_z = float(here[2])
    top = np.array([here[0], here[1], cfg.start_mm[2] / 1000])
    dz = abs(top[2] - here[2]) * 1000
    if dz > 1.0:
        q_goal = plant.solve_ik(top, 6)
        yield from plant.move_arm(here, top, max(0.5, dz / cfg.ascent_speed_mm_s))
        plant.hold_arm(q_goal)
    yield from wait(plant, 0.25)
    return top


def _grasp_outcome(plant: Plant, report: GraspReport) -> Outcome:
    """Measure the grip after the ascent into ``report``; the grasp's outcome."""
    contacts = plant.finger_contacts()
    report.contacts = len(contacts)
    report.fingers_touching = tuple(f for f in FINGERS if f in contacts)
    report.normal_force_n = sum(fc.force for fc in contacts.values())
    report.holding = plant.holds(contacts)
    plant.facts.holding = report.holding
    crushed = report.crushed
    touch = (f"{len(contacts)} finger(s) touching ({', '.join(report.fingers_touching)}), "
             f"summed normal force {report.normal_force_n:.1f} N of "
             f"{report.target_force_n:.1f} N asked")
    if crushed:
        return Outcome(False, Reason.CRUSHED,
                       f"{crushed} crushed; {'still' if report.holding else 'not'} held; "
                       + touch)
    if not report.holding:
        return Outcome(False, Reason.GRASP_EMPTY, touch)
    return Outcome(True, None, "holding; " + touch)


def release_task(plant: Plant, posture: Posture) -> Task:
    """Open the hand into ``posture``'s open shape."""
    plant.facts.grip = 0
    plant.release_grip()
    yield from plant.shape_hand(plant.open_shape(posture), plant.config.release_s)
    plant.facts.posture = posture
    yield from wait(plant, 0.1)
    return Outcome(True, None, f"open in posture {posture.value}")


# ----------------------------------------------------------------- autonomous


def plan_outside(plant: Plant, plan: Plan, safe: float) -> str | None:
    """``None`` when every point the planned grasp takes the grasp centre to
    lies in the workspace, else which one does not.

    The points: up to the safe height ``safe`` (m) where the hand is, across
    above the object, the approach's end, every posture of the pole
    simulation's path (forward kinematics on the planning twin) and the
    lift to the start height.
    """
    cfg = plant.config
    here = plant.grasp_centre()
    points: list[tuple[str, NDArray[np.float64]]] = [
        ("up", np.array([here[0], here[1], safe])),
        ("above", np.array([plan.above[0], plan.above[1], safe])),
        ("approach", np.asarray(plan.start, dtype=float)),
    ]
    for k, pt in enumerate(plant.path_grasp_points(plan.path)):
        points.append((f"path frame {k}", pt))
    final = points[-1][1]
    points.append(("lift", np.array([final[0], final[1], cfg.start_mm[2] / 1000])))
    for name, pt in points:
        where = outside_workspace((pt * 1000).tolist(), cfg.workspace_min_mm,
                                  cfg.workspace_max_mm)
        if where is not None:
            return f"{name} at {np.round(pt * 1000, 1).tolist()} mm: {where}"
    return None


def auto_grasp_task(plant: Plant, cand: Candidate) -> Task:
    """[A,G,id]: plan on the twin (the robot does not move), then execute and lift."""
    cfg = plant.config
    planning = plant.plan_grasp(cand)
    while True:
        try:
            next(planning)
        except StopIteration as stop:
            plan = stop.value
            break
        yield
    plant.facts.last_plan = plan
    log.info("plan for candidate %d: ok=%s %s (%d frames, %d rejected, %.2f s)", cand.id,
             plan.ok, plan.reason, plan.iterations, plan.rejected, plan.wall_s)
    if not plan.ok:
        return Outcome(False, Reason.PLAN_FAILED, plan.reason)
    safe = max(float(plant.grasp_centre()[2]), cfg.start_mm[2] / 1000, float(plan.above[2]))
    # The workspace is a hard limit: a grasp that would leave it is not
    # started (else every Table 2 translate after it is refused).
    where = plan_outside(plant, plan, safe)
    if where is not None:
        log.info("plan for candidate %d leaves the workspace: %s", cand.id, where)
        return Outcome(False, Reason.PLAN_FAILED, f"the planned grasp leaves the workspace: "
                       f"{where}")
    posture = Posture.PARALLEL if plan.spread == "parallel" else Posture.THREE_FINGER
    yield from _approach(plant, plan, posture, safe)
    # 4. Guarded close, balanced grip, ascent: the blind grasp's steps with
    #    the planned spread.
    final, cols = plan.path[-1], plant.layout.hand_cols
    base = POSTURES[posture]
    spec = PostureSpec(
        spread=(float(final[cols[0]]), float(final[cols[1]])),
        open_shape=base.open_shape, close_velocity=base.close_velocity,
        torque_share=base.torque_share, grip_synergy=base.grip_synergy)
    plant.facts.rest_target_mm = None
    outcome = yield from grasp_task(plant, Grasp(posture, cfg.autonomous.planner.grip_level),
                                    spec)
    return Outcome(outcome.ok, outcome.reason,
                   f"candidate {cand.id}: {outcome.detail}; plan {plan.iterations} frames, "
                   f"closure quality {plan.closure.quality if plan.closure else 0:.3f}")


def _approach(plant: Plant, plan: Plan, posture: Posture, safe: float) -> Segment:
    """Steps 1-3 of a planned grasp: to the safe height ``safe`` (m) and across above
    the object pre-shaping the hand, down to the approach's start, then the pole
    simulation's path in joint space."""
    auto = plant.config.autonomous.planner
    pre, final = plan.preshape, plan.path[-1]
    layout = plant.layout
    hand_joints, cols, arm_cols = layout.hand_joints, layout.hand_cols, layout.arm_cols
    # 1. Up to a safe height, across above the object turning to the grasp yaw.
    here = plant.grasp_centre()
    if safe - here[2] > 0.002:
        yield from line(plant, np.array([here[0], here[1], safe]), None, auto.travel_speed_mm_s)
    plant.facts.posture = posture
    plant.facts.grip = 0
    plant.release_grip()
    shaping = plant.shape_hand(dict(zip(hand_joints, pre[cols].tolist(), strict=True)), 0.4)
    above = np.array([plan.above[0], plan.above[1], safe])
    for _ in line(plant, above, plan.orientation, auto.travel_speed_mm_s):
        next(shaping, None)
        yield
    yield from shaping
    plant.set_tool_orientation(np.asarray(plan.orientation, dtype=float))
    # 2. Down to where the pole simulation started.
    yield from line(plant, plan.start, None, 0.5 * auto.travel_speed_mm_s)
    # 3. The pole simulation's path in joint space; the hand stops short of
    #    the planned closure by the backoff (the guarded close finishes it).
    sign = np.sign(final[cols] - pre[cols])
    stop_at = final[cols] - sign * auto.close_backoff_rad
    stop_at = np.where(sign * (stop_at - pre[cols]) < 0, pre[cols], stop_at)
    for q in plan.path[1:]:
        hand = np.where(sign > 0, np.minimum(q[cols], stop_at), np.maximum(q[cols], stop_at))
        plant.hold_arm(q[arm_cols].copy())
        plant.set_hand_shape(dict(zip(hand_joints, hand.tolist(), strict=True)))
        for _ in range(2):
            yield
    yield from wait(plant, 0.2)


def auto_place_task(plant: Plant, box: BoxSpec) -> Task:
    """[A,P,box]: carry above the box at a safe height, lower, open, go back up.

    The carry height keeps the held object's bottom 30 mm above the box's
    walls and 20 mm above the tallest object the perception sees.
    """
    cfg, auto = plant.config, plant.config.autonomous.planner
    # The held object hangs about as far below the grasp centre as the
    # grasp centre was above the table when the hand closed.
    hang = max(plant.facts.grasp_z, 0.0)
    floor = box.wall_mm / 1000
    tallest = plant.tallest_candidate()
    carry = min(max(cfg.start_mm[2] / 1000, box.size_mm[2] / 1000 + hang + 0.03,
                    tallest + hang + 0.02), cfg.workspace_max_mm[2] / 1000)
    here = plant.grasp_centre()
    if carry - here[2] > 0.002:
        yield from line(plant, np.array([here[0], here[1], carry]), None,
                        auto.travel_speed_mm_s)
    x, y = (v / 1000 for v in box.position_mm)
    yield from line(plant, np.array([x, y, carry]), None, auto.travel_speed_mm_s)
    low = max(floor + hang + auto.release_clearance_mm / 1000, cfg.workspace_min_mm[2] / 1000)
    if low < carry:
        yield from line(plant, np.array([x, y, low]), None, 0.5 * auto.travel_speed_mm_s)
    plant.facts.grip = 0
    plant.release_grip()
    yield from plant.shape_hand(plant.open_shape(plant.facts.posture), cfg.release_s)
    yield from wait(plant, 0.2)
    # Back up, turned to the default tool orientation for the Table 2 commands.
    down = np.array([0.0, 0.0, 0.0, 1.0])
    plant.set_tool_orientation(down)
    yield from line(plant, np.array([x, y, carry]), down, auto.travel_speed_mm_s)
    plant.facts.rest_target_mm = plant.grasp_centre() * 1000
    return Outcome(True, None, f"released into box {box.name}")
