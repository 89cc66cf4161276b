"""The simulated operator: a stand-in for the person who looks at the blocks.

It knows the task as a person is told it: which object to take to which box
(from the scenario file), and where on the table they stand (a person sees
them in the video).  It sees what a person sees: the GUI (the substep and its
block symbols: the FSM's state and block table) and the robot's reported
state (gripper position, posture, holding, crushed).  It does not see the
decoder's scores or the simulation.

Before each trial it chooses the block to look at (:meth:`SimulatedOperator.choose`),
by a table of what each substep's blocks do (the same table the GUI draws), so
it also fixes the robot's mistakes after a wrong decision: a move the wrong
way is undone by the next choice, a wrong "next" is answered with "previous",
a wrong posture is chosen again, a grasp that came up empty is followed by
descending again.

:class:`SelectOperator` does the same for the selection mode
(:mod:`telegrasp.commander.select`): it recognises the task's object and box among the
executor's markers by their table positions and looks at the blocks that
select them.

Pure: no I/O, no clock (``now`` only stamps the log).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from telegrasp.commander import fsm, select
from telegrasp.commander.fsm import BlockTable, FsmState, Substep
from telegrasp.commander.session import Operator
from telegrasp.commander.trials import TrialEnded
from telegrasp.protocol.commands import AutoGrasp, AutoPlace, Axis, Posture
from telegrasp.protocol.state import Marker, RobotState

log = logging.getLogger(__name__)

#: The grip a person would choose per object shape (Kim et al. 2023 §2.3.2 and
#: the executor's grasp matrix, tests/test_robot_grasp.py): posture and level.
GRIP_BY_SHAPE: dict[str, tuple[Posture, int]] = {
    "sphere": (Posture.THREE_FINGER, 2),
    "box": (Posture.PARALLEL, 2),
    "cylinder": (Posture.ENVELOPE, 2),
    "mug": (Posture.THREE_FINGER, 3),
    "cup": (Posture.THREE_FINGER, 1),  # fragile: only the minimum force keeps its shape
    "urdf": (Posture.THREE_FINGER, 3),
}


@dataclass(frozen=True, slots=True)
class Task:
    """What the operator is asked to do, in the table frame (mm).

    Attributes
    ----------
    object_name : str
    object_xy : tuple of float
        Where the object stands.
    grasp_z : float
        The gripper height at which the hand closes around it.
    box_name : str
    box_xy : tuple of float
        Centre of the box.
    box_half : float
        Half the box's inner side, less a margin for the object.
    posture : Posture
    level : int
        Grip level 1..3.
    """

    object_name: str
    object_xy: tuple[float, float]
    grasp_z: float
    box_name: str
    box_xy: tuple[float, float]
    box_half: float
    posture: Posture
    level: int


def task_from_scenario(path: Path | str, object_name: str,
                       posture: Posture | None = None, level: int | None = None) -> Task:
    """The task "take ``object_name`` to its box" from a scenario file.

    Raises
    ------
    KeyError
        When the scenario has no such object, or the object has no box.
    """
    from telegrasp.shared.scenario import load_scenario

    sc = load_scenario(path)
    obj = sc.object(object_name)
    if obj.box is None:
        raise KeyError(f"object {object_name!r} has no box in {path}")
    box = next(b for b in sc.boxes if b.name == obj.box)
    p, lv = GRIP_BY_SHAPE.get(obj.shape, (Posture.THREE_FINGER, 2))
    grasp_z = obj.grasp_height_mm if obj.grasp_height_mm is not None else 50.0
    half = min(box.size_mm[0], box.size_mm[1]) / 2 - 35.0
    return Task(obj.name, (float(obj.position_mm[0]), float(obj.position_mm[1])),
                float(grasp_z), box.name, (float(box.position_mm[0]), float(box.position_mm[1])),
                max(half, 10.0), posture or p, level or lv)


def _moves(substep: Substep, table: BlockTable) -> dict[int, tuple[float, float]]:
    """Block -> (dx, dy) in mm of the translations offered in ``substep``."""
    out: dict[int, tuple[float, float]] = {}
    for b in fsm.BLOCKS:
        a = fsm.action_for(substep, b, table)
        if isinstance(a, fsm.Send) and a.command.axis in (Axis.X, Axis.Y):
            mm = float(a.command.mm)
            out[b] = (mm, 0.0) if a.command.axis is Axis.X else (0.0, mm)
    return out


def _block_of(substep: Substep, table: BlockTable, kind: type, **match: object) -> int:
    """The block whose action in ``substep`` is a ``kind`` with these attributes."""
    for b in fsm.BLOCKS:
        a = fsm.action_for(substep, b, table)
        if isinstance(a, kind) and all(getattr(a, k) == v for k, v in match.items()):
            return b
    raise fsm.FsmTableError(f"no {kind.__name__} {match} in substep {substep.value}")


def _toward(pos: tuple[float, float], goal: tuple[float, float],
            moves: dict[int, tuple[float, float]]) -> int:
    """The move that brings ``pos`` closest to ``goal`` (ties: the lower block)."""
    def dist(b: int) -> float:
        dx, dy = moves[b]
        return abs(pos[0] + dx - goal[0]) + abs(pos[1] + dy - goal[1])
    return min(sorted(moves), key=dist)


class SimulatedOperator(Operator[FsmState]):
    """Chooses the gaze for each trial to get the task done.

    Parameters
    ----------
    task : Task
    table : mapping
        The block table the GUI draws (``Compositor.table``).
    over_tol_mm : float
        How close above the object the laser dot must be to go on (a person
        judges "on the object" from the video).
    max_grasps : int
        Grasp attempts after which the operator gives up (the object has
        probably been knocked over).
    """

    def __init__(self, task: Task, table: BlockTable = fsm.BLOCK_TABLE,
                 over_tol_mm: float = 20.0, max_grasps: int = 3) -> None:
        self.task = task
        self.table = table
        self.over_tol_mm = over_tol_mm
        self.max_grasps = max_grasps
        self.grasps = 0
        self._empty_looks = 0  # consecutive looks at an empty hand over the box substep
        self.finished = False
        self.success = False
        self.outcome = ""
        self._preshaped = False  # the posture was chosen in this attempt
        self._grasped = False  # a grasp came up holding the object
        self.intentions: list[int | None] = []

    # -- what the operator sees -------------------------------------------------
    def _over(self, robot: RobotState, xy: tuple[float, float], tol: float) -> bool:
        return abs(robot.x_mm - xy[0]) <= tol and abs(robot.y_mm - xy[1]) <= tol

    def _low_enough(self, robot: RobotState) -> bool:
        # one more 5 cm step would not be needed: within half a step of the grasp height
        return robot.z_mm <= self.task.grasp_z + fsm.DESCEND_STEP_MM / 2

    # -- the choice ---------------------------------------------------------------
    def choose(self, state: FsmState, robot: RobotState | None, now: float = 0.0) -> int | None:
        """The block (1..6) to look at in the next trial, or None (look at the video)."""
        choice = self._choose(state, robot)
        self.intentions.append(choice)
        log.debug("operator at %.2f s in %s: look at %s", now, state.substep.value, choice)
        return choice

    def _choose(self, state: FsmState, robot: RobotState | None) -> int | None:
        if robot is None or self.finished:
            return None
        t, s, tab = self.task, state.substep, self.table
        if s in (Substep.ASCENDING, Substep.RELEASING):
            return None  # the robot works on its own: watch it
        if robot.crushed:
            self._end(False, f"{t.object_name} crushed")
            return None
        if s is Substep.TRANSLATE:
            self._preshaped = False
            if self._grasped and not robot.holding:
                # the hand opened with the object in it (release does not move the gripper,
                # so where it is now is where the object went down)
                inside = self._over(robot, t.box_xy, t.box_half)
                self._end(inside, f"released {'in' if inside else 'outside'} the "
                          f"{t.box_name} box")
                return None
            if self._over(robot, t.object_xy, self.over_tol_mm):
                return _block_of(s, tab, fsm.Goto, target=Substep.POSTURE)
            return _toward((robot.x_mm, robot.y_mm), t.object_xy, _moves(s, tab))
        if s is Substep.POSTURE:
            if not self._over(robot, t.object_xy, self.over_tol_mm):
                return _block_of(s, tab, fsm.Goto, target=Substep.TRANSLATE)
            if self._preshaped and robot.posture is t.posture and state.posture is t.posture:
                return _block_of(s, tab, fsm.Goto, target=Substep.DESCEND)
            return _block_of(s, tab, fsm.PreShape, posture=t.posture)
        if s is Substep.DESCEND:
            if state.posture is not t.posture or robot.posture is not t.posture:
                return _block_of(s, tab, fsm.Goto, target=Substep.POSTURE)
            if not self._over(robot, t.object_xy, self.over_tol_mm):
                return _block_of(s, tab, fsm.Goto, target=Substep.POSTURE)
            if self._low_enough(robot):
                return _block_of(s, tab, fsm.Goto, target=Substep.GRIP_FORCE)
            return _lower_block(s, tab)
        if s is Substep.GRIP_FORCE:
            if not self._low_enough(robot) or not self._over(robot, t.object_xy,
                                                             self.over_tol_mm):
                return _block_of(s, tab, fsm.Goto, target=Substep.DESCEND)
            if self.grasps >= self.max_grasps:
                self._end(False, f"gave up after {self.grasps} grasps")
                return None
            self.grasps += 1
            # the force arrow's blocks: tail = 1, middle = 2, head = 3 (first match)
            return _block_of(s, tab, fsm.GraspAt, level=t.level)
        if s is Substep.TO_BOX:
            # The grasp's reply said it holds (else the FSM would not be here), but the
            # reported flag can lag the reply by a moment: look twice at an empty hand
            # before believing the object slipped out and releasing to start over.
            self._empty_looks = 0 if robot.holding else self._empty_looks + 1
            if self._empty_looks >= 2:
                self._grasped = False
                return _block_of(s, tab, fsm.ReleaseHeld)
            self._grasped = True
            if self._over(robot, t.box_xy, t.box_half):
                return _block_of(s, tab, fsm.ReleaseHeld)
            return _toward((robot.x_mm, robot.y_mm), t.box_xy, _moves(s, tab))
        raise fsm.FsmTableError(f"operator has no rule for substep {s.value}")

    def observe(self, ended: TrialEnded, state: FsmState, robot: RobotState | None) -> None:
        """After a trial: remember the posture was chosen (the GUI showed the decided block)."""
        shape = _block_of(Substep.POSTURE, self.table, fsm.PreShape, posture=self.task.posture)
        if state.substep is Substep.POSTURE and ended.outcome == "block" and \
                ended.block == shape:
            # the robot's reported posture confirms it on the next choice
            self._preshaped = True

    def _end(self, success: bool, outcome: str) -> None:
        self.finished, self.success, self.outcome = True, success, outcome
        log.info("operator: task %s (%s)", "done" if success else "failed", outcome)


def _lower_block(substep: Substep, table: BlockTable) -> int:
    for b in fsm.BLOCKS:
        a = fsm.action_for(substep, b, table)
        if isinstance(a, fsm.Send) and a.command.axis is Axis.Z and a.command.mm < 0:
            return b
    raise fsm.FsmTableError(f"no descend block in substep {substep.value}")


# --------------------------------------------------------------------------
# The selection mode (commander/select.py).


def _nearest(markers: tuple[Marker, ...], xy: tuple[float, float]) -> tuple[Marker, float]:
    """The marker whose table position is nearest ``xy``, and its distance in mm."""
    best = min(markers, key=lambda m: (np.hypot(m.x_mm - xy[0], m.y_mm - xy[1]), m.id))
    return best, float(np.hypot(best.x_mm - xy[0], best.y_mm - xy[1]))


class SelectOperator(Operator[select.SelectState]):
    """Chooses the gaze in the selection mode to get the task done.

    A person recognises the task's object in the video: here, the candidate
    whose reported table position is nearest the object's place in the
    scenario, and likewise the box; once found, the object is followed by its
    id (also when a failed or halted grasp moved it).  The operator sees the GUI (the screen, the
    blocks' badges and the marks beside the objects: the selection state) and
    the robot's reported state, nothing else.

    Wrong decisions are fixed where they can be: a wrong page is paged on
    (the pages wrap around); a grasp of the wrong object, or a place into the
    wrong box, is halted with the stop block while the robot still works on
    it (otherwise the operator looks at "go on"); a wrong object that ends up
    in the hand anyway is put away in a box
    (the nearest one other than the task's, if there is one) and the task's
    object chosen again.  The task object released into the wrong box cannot be
    undone: that ends the task as failed, and so do ``max_attempts`` grasps of
    it that did not hold it, or an executor that reports no objects.

    Parameters
    ----------
    task : Task
        What to take where (:func:`task_from_scenario`).
    recognise_mm : float
        The farthest a candidate may be from the object's place (or a box's
        from the box's centre) and still be taken for it.
    max_attempts : int
        Grasps of the task's object after which the operator gives up.
    patience : int
        Choices made while the executor reports no objects at all before the
        operator concludes it has no autonomous mode.
    """

    def __init__(self, task: Task, recognise_mm: float = 60.0, max_attempts: int = 4,
                 patience: int = 3) -> None:
        self.task = task
        self.recognise_mm = recognise_mm
        self.max_attempts = max_attempts
        self.patience = patience
        self.finished = False
        self.success = False
        self.outcome = ""
        self.target: int | None = None  # the task object's candidate id, as recognised
        self.box: int | None = None  # the task box's id
        self.attempts = 0  # grasps of the task object started
        self.wrong_grasps = 0  # wrong objects that ended up in the hand
        self.stops = 0  # stop blocks looked at
        self.intentions: list[int | None] = []
        self._blind = 0
        self._seen_place: tuple[int | None, int] | None = None
        self._prev: select.SelectState | None = None
        self._last_screen: select.Screen | None = None

    def choose(self, state: Any, robot: RobotState | None, now: float = 0.0) -> int | None:
        """The block (1..6) to look at in the next trial, or None (watch the robot)."""
        if not isinstance(state, select.SelectState):
            raise TypeError(f"SelectOperator needs the selection mode, got {type(state).__name__}")
        if state.screen is select.Screen.BOXES and self._last_screen is not select.Screen.BOXES \
                and state.held != self.target:
            self.wrong_grasps += 1  # the wrong object came up in the hand
        self._last_screen = state.screen
        choice = self._choose(state, robot)
        self.intentions.append(choice)
        log.debug("select operator at %.2f s on %s: look at %s", now, state.screen.value, choice)
        return choice

    def _choose(self, state: select.SelectState, robot: RobotState | None) -> int | None:
        if robot is None or self.finished:
            return None
        if state.last_placed is not None and state.last_placed != self._seen_place:
            self._seen_place = state.last_placed
            obj, box = state.last_placed
            if obj is not None and obj == self.target:
                ok = box == self.box
                self._end(ok, f"{self.task.object_name} released in box {box} "
                          f"({'the' if ok else 'not the'} {self.task.box_name} box)")
                return None
            log.info("select operator: a wrong object (%s) put away in box %s", obj, box)
        screen = state.screen
        if screen is select.Screen.OBJECTS:
            return self._choose_object(state)
        if screen is select.Screen.BOXES:
            return self._choose_box(state, robot)
        # while the robot works: "stop" when it works on the wrong thing, else "go on"
        # (looking at nothing would let the decoder pick any block, "stop" among them)
        if screen is select.Screen.GRASPING:
            wrong = isinstance(state.awaiting, AutoGrasp) and state.awaiting.obj != self.target
            return self._stop() if wrong else select.GO_ON_BLOCK
        if screen is select.Screen.PLACING:
            carrying_task = state.held is not None and state.held == self.target
            wrong = isinstance(state.awaiting, AutoPlace) and carrying_task and \
                state.awaiting.box != self.box
            return self._stop() if wrong else select.GO_ON_BLOCK
        return None  # stopping: wait for the robot

    def _stop(self) -> int:
        self.stops += 1
        return select.NEXT_BLOCK

    def _find(self, state: select.SelectState, marker_id: int) -> int | None:
        """The block selecting ``marker_id``, or "next page" when it is on another page."""
        block = select.block_of(state, marker_id)
        if block is not None:
            return block
        if select.page_of(state, marker_id) is not None:
            return select.NEXT_BLOCK
        return None

    def _choose_object(self, state: select.SelectState) -> int | None:
        if state.objects is None:
            self._blind += 1
            if self._blind >= self.patience:
                self._end(False, "executor reports no objects: it has no autonomous mode")
            return None
        self._blind = 0
        if not state.objects:
            self._end(False, "no objects on the table")
            return None
        if self.attempts >= self.max_attempts:
            self._end(False, f"gave up after {self.attempts} grasps of "
                      f"{self.task.object_name}")
            return None
        ids = {m.id for m in state.objects}
        if self.target is not None and self.target in ids:
            # a person keeps track of the object once found, also after a failed or
            # halted grasp moved it (the executor's ids name the same object, §4.1)
            return self._find(state, self.target)
        marker, dist = _nearest(state.objects, self.task.object_xy)
        if dist > self.recognise_mm:
            self._end(False, f"{self.task.object_name} is not among the candidates "
                      f"(nearest {dist:.0f} mm away)")
            return None
        self.target = marker.id
        return self._find(state, marker.id)

    def _choose_box(self, state: select.SelectState, robot: RobotState) -> int | None:
        if not state.boxes:
            self._end(False, "executor reports no boxes")
            return None
        box, dist = _nearest(state.boxes, self.task.box_xy)
        if dist > self.recognise_mm:
            self._end(False, f"the {self.task.box_name} box is not among the boxes")
            return None
        self.box = box.id
        if state.held is not None and state.held == self.target:
            return self._find(state, box.id)
        # a wrong object in the hand: put it away, preferably not in the task's box
        others = tuple(m for m in state.boxes if m.id != box.id) or state.boxes
        away, _ = _nearest(others, (robot.x_mm, robot.y_mm))
        return self._find(state, away.id)

    def observe(self, ended: TrialEnded, state: Any, robot: RobotState | None) -> None:
        """After a trial: count the grasps begun and the wrong objects that came up."""
        if not isinstance(state, select.SelectState):
            return
        prev, self._prev = self._prev, state
        if state.screen is select.Screen.GRASPING and isinstance(state.awaiting, AutoGrasp) \
                and (prev is None or prev.screen is not select.Screen.GRASPING) \
                and state.awaiting.obj == self.target:
            self.attempts += 1

    def _end(self, success: bool, outcome: str) -> None:
        self.finished, self.success, self.outcome = True, success, outcome
        log.info("select operator: task %s (%s)", "done" if success else "failed", outcome)
