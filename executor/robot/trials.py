"""Grasp and move trials in simulated time, shared by the tests and the benchmark.

A grasp trial is what an operator does in the paper's Task 3: the gripper
above the object (possibly off by up to a centimetre), pre-shaped in the
chosen posture, lowered to the object's grasp height; then ``[O,G,P,L]``, whose
automatic ascent lifts the object.  The trial measures, from the simulation's
ground truth, whether the object rose with the hand and how far it moved in
the hand during the ascent.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.hand import POSTURES
from telegrasp.executor.robot.sim import Simulation
from telegrasp.protocol.commands import Axis, Command, Grasp, Posture, Release, Translate
from telegrasp.protocol.robot_port import Outcome
from telegrasp.shared.scenario import Scenario

#: Lift (mm) and in-hand slip (mm) that make a grasp a success (issue text).
MIN_LIFT_MM = 100.0
MAX_SLIP_MM = 5.0


@dataclass(frozen=True, slots=True)
class GraspResult:
    """The result of one grasp trial.

    Attributes
    ----------
    outcome : Outcome
        What the robot reported for the grasp command.
    lift_mm : float
        How far the object's centre rose, mm.
    slip_mm : float
        How far the object moved relative to the fingers (the mean position
        of the distal links of the posture's fingers) between the start and
        the end of the ascent, mm: sliding through the fingers.
    shift_mm : float
        How far it moved relative to the grasp centre over the same time, mm
        (includes the fingers re-centring the object as the forces balance).
    crushed : bool
        The object was crushed.
    normal_force_n : float
        Summed normal force of the finger contacts after the ascent, N.
    """

    outcome: Outcome
    lift_mm: float
    slip_mm: float
    crushed: bool
    normal_force_n: float
    shift_mm: float = 0.0

    @property
    def success(self) -> bool:
        """Held, lifted at least 10 cm, slipped under 5 mm, not crushed."""
        return (self.outcome.ok and self.lift_mm >= MIN_LIFT_MM
                and self.slip_mm <= MAX_SLIP_MM and not self.crushed)


def run_grasp_trial(
    config: RobotConfig,
    scenario: Scenario,
    obj: str,
    posture: Posture,
    level: int,
    offset_mm: tuple[float, float] = (0.0, 0.0),
) -> GraspResult:
    """Place ``obj`` alone at the table centre plus ``offset_mm`` and grasp it.

    The gripper is put above the table centre at the object's grasp height
    (so the object is ``offset_mm`` off the gripper axis, like an operator's
    aim), pre-shaped with ``[O,R,P,0]``, then ``[O,G,P,L]`` runs to completion.
    """
    spec = scenario.object(obj)
    scene = scenario.only(obj, (offset_mm[0], offset_mm[1]))
    with Simulation(config, scene) as sim:
        sim.run_for(0.3)  # let the object settle on the table
        sim.teleport((0.0, 0.0, spec.grasp_height_mm))
        _run(sim, Release(posture))
        start, _ = sim.object_pose(obj)
        marks: dict[str, np.ndarray] = {}
        fingers = POSTURES[posture].active

        def watch() -> None:
            # Sample the object relative to the fingers and to the hand once
            # the ascent begins.
            here = sim.object_pose(obj)[0]
            rel = np.concatenate([here - sim.fingertips(fingers).mean(axis=0),
                                  here - sim.grasp_centre()])
            rising = sim.grasp_centre()[2] > spec.grasp_height_mm / 1000 + 0.003
            if "before" not in marks and rising:
                marks["before"] = rel
            marks["after"] = rel

        outcome = _run(sim, Grasp(posture, level), each_step=watch)
        end, _ = sim.object_pose(obj)
        before = marks.get("before", marks.get("after", np.zeros(6)))
        moved = (marks.get("after", before) - before) * 1000
        slip, shift = float(np.linalg.norm(moved[:3])), float(np.linalg.norm(moved[3:]))
        report = sim.last_grasp
        return GraspResult(
            outcome=outcome,
            lift_mm=float(end[2] - start[2]) * 1000,
            slip_mm=slip,
            crushed=sim.object_crushed(obj),
            normal_force_n=report.normal_force_n if report else 0.0,
            shift_mm=shift,
        )


def _run(sim: Simulation, command: Command, each_step: Callable[[], None] | None = None,
         timeout_s: float = 10.0) -> Outcome:
    """Start ``command`` and step until its outcome (refusals come back as outcomes)."""
    got: list[Outcome] = []
    refusal = sim.start(command, got.append)
    if refusal is not None:
        return Outcome(False, refusal, "refused")
    end = sim.time + timeout_s
    while not got and sim.time < end:
        sim.step()
        if each_step is not None:
            each_step()
    if not got:
        raise TimeoutError(f"{command} did not finish in {timeout_s} s of simulated time")
    return got[0]


@dataclass(frozen=True, slots=True)
class MoveResult:
    """One translate: its outcome, final error (mm) and simulated duration (s)."""

    command: Translate
    outcome: Outcome
    error_mm: float
    duration_s: float


def run_moves(config: RobotConfig, scenario: Scenario | None = None,
              distances_mm: tuple[int, ...] = (50, 100)) -> list[MoveResult]:
    """Move +-d along each axis from the start pose and back; measure each move."""
    scene = scenario if scenario is not None else Scenario.model_validate({})
    results = []
    with Simulation(config, scene) as sim:
        for axis in Axis:
            for d in distances_mm:
                for mm in (d, -d):
                    cmd = Translate(axis, mm)
                    target = sim.grasp_centre() * 1000
                    target[list(Axis).index(axis)] += mm
                    t0 = sim.time
                    outcome = _run(sim, cmd)
                    err = float(np.linalg.norm(sim.grasp_centre() * 1000 - target))
                    results.append(MoveResult(cmd, outcome, err, sim.time - t0))
    return results
