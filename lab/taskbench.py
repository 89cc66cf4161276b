"""The paper's experiments (Kim et al. 2023 §3.2, Table 3) in simulated time.

``telegrasp bench task`` runs Task 1 (2D movement), Task 2 (selection of the
grasping posture), Task 3 (approaching and grasping), Task 4 (2D movement and
releasing) and the whole task, each several times with the object and the box
placed at random on the 5 cm grid, with the virtual-subject population, once
with the paper's settings (standard CCA, fixed 4 s gaze) and once with the
project's best decoder (TDCA with dynamic stopping).

What runs is the live system's own parts, in one process and in simulated
time so that dozens of sessions fit in minutes:

- the commander's session (:class:`telegrasp.commander.session.CommanderSession`: the
  trial loop's announcement, gaze shift, gaze window, decision, command, motion display,
  next trial, the link health) and the substep FSM;
- the virtual subject and its phase-locked stimulus (the GUI's flicker), the
  signal buffer with the live filters and quality checks, and the decoder with
  its stopping rule (:class:`telegrasp.commander.decoding.online.GazeDecider`);
- the simulated operator (:class:`telegrasp.commander.operator.SimulatedOperator`), which
  sees only the substep and the robot's reported state;
- the executor's PyBullet robot (:class:`telegrasp.executor.robot.sim.Simulation`, the
  same physics the executor process steps in real time), stepped in lockstep
  with the EEG clock.

What is left out: the UDP link and the video (sub-millisecond on loopback,
measured by ``bench protocol`` and ``bench video``), and rendering the GUI (the
stimulus generator is the GUI's luminance formula at the same refresh rate).
The live ``telegrasp demo`` measures the same whole task over real sockets;
the README puts both side by side.

Success and completion time follow the paper's definitions (§3.2):

- Task 1: the object two 5 cm moves from the start; done when the gripper is
  over the object's centre (the laser on it); fails after ``max_trials``.
- Task 2: over the object; one posture decision; success when the first
  posture chosen is the task's.
- Task 3: the posture chosen, the gripper three 5 cm descents above the grasp
  height; descend, choose the grip force, grasp, automatic ascent; success
  when the object is held after the ascent (no drop, not crushed).
- Task 4: holding the object after the ascent, the box two 10 cm moves away;
  success when the object, released, lies in the box.
- Whole: from the gripper's origin to the release, object and box placed at
  random; success when the object lies in its box.

Completion time runs from the first trial's announcement to the end of the
motion that completes the task, averaged over successful runs.  Success is
judged from the physics (ground truth), not from what the operator believes.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import logging
import math
import pickle
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from telegrasp.commander import fsm
from telegrasp.commander.blocks import to_index
from telegrasp.commander.fsm import Substep
from telegrasp.commander.modes import SubstepMode
from telegrasp.commander.session import CommanderSession, LookAt, ShowOnset, Submit, TrialDone
from telegrasp.commander.trials import LoopConfig
from telegrasp.protocol.client_core import Completed, Refused, StateUpdate
from telegrasp.protocol.commands import Axis, Command, Grasp, Posture, Release, Translate

log = logging.getLogger(__name__)

TASKS = ("task1", "task2", "task3", "task4", "whole")

#: The paper's Table 3 (means over ten subjects): success %, completion s.
PAPER_TABLE3: dict[str, dict[str, float | None]] = {
    "task1": {"success_rate": 0.883, "completion_s": 19.8},
    "task2": {"success_rate": 0.806, "completion_s": 5.0},
    "task3": {"success_rate": 0.786, "completion_s": 31.5},
    "task4": {"success_rate": 0.727, "completion_s": 37.1},
    "whole": {"success_rate": None, "completion_s": 115.3},
}

#: Objects the runs draw from: each has a posture and level that hold it
#: (tests/test_robot_grasp.py).  Left out: the apple (it rolls from where it is
#: put), the lying cylinder (the envelope posture's common approach height
#: presses it into the table) and the random shapes (no reliable substep grip).
OBJECTS = ("standing_cylinder", "cube", "mug", "paper_cup")

#: The grip the operator chooses per object in these runs, where it differs from
#: the operator's default by shape.  The 5 cm descents from 200 mm reach 50 mm,
#: 20 mm below the standing cylinder's grasp height; measured over nine grid
#: placements there: envelope level 2 held 3/9, three-finger level 2 9/9.
GRIPS = {"standing_cylinder": (Posture.THREE_FINGER, 2)}

#: The trial budget of a sub-task before an attempt counts as failed.
#: Rough relative wall time of a run of each task (the whole task's runs start first).
TASK_COST = {"whole": 10.0, "task4": 6.0, "task3": 3.0, "task1": 1.5, "task2": 0.7}

MAX_TRIALS = {"task1": 12, "task2": 6, "task3": 16, "task4": 12}


#: The outcome of a run whose calibration the live commander would refuse.
REFUSED = "refused: calibration near chance (decoder.min_calibration_accuracy)"


@dataclass(frozen=True, slots=True)
class Setting:
    """A decoder setting to compare."""

    name: str
    method: str
    steps_s: tuple[float, ...]
    dynamic: bool
    #: The dynamic stopping rule's target accuracy (margins learned from the calibration).
    target_accuracy: float = 0.95
    #: The margin a decision at the longest window must reach, learned at this accuracy
    #: (None: the longest window decides anyway).
    final_accuracy: float | None = None

    @property
    def gaze_s(self) -> float:
        return self.steps_s[-1]


def default_settings(best_gaze_s: float = 2.0,
                     best_final_accuracy: float | None = None) -> tuple[Setting, Setting]:
    """``paper`` (standard CCA, fixed 4 s) and ``best`` (TDCA, dynamic stopping)."""
    from telegrasp.lab.demo import gaze_steps

    return (Setting("paper", "cca", (4.0,), False),
            Setting("best", "tdca", gaze_steps(best_gaze_s), True,
                    final_accuracy=best_final_accuracy))


def decoder_config(setting: Setting, calibration: Path | None) -> Any:
    """The live decoder's settings for ``setting`` (by default the demo's target accuracy,
    0.95)."""
    from telegrasp.commander.decoding.config import DecoderConfig

    return DecoderConfig(method=setting.method, steps_s=setting.steps_s,
                         dynamic=setting.dynamic, target_accuracy=setting.target_accuracy,
                         final_accuracy=setting.final_accuracy,
                         calibration=calibration if setting.method not in ("cca", "fbcca")
                         else None)


def build_subject_stopper(setting: Setting, calibration: Path | None, subject: int,
                          seed: int = 0) -> Any:
    """The decoder and stopping rule of ``setting`` for one virtual subject."""
    from telegrasp.commander.decoding.config import build_stopper
    from telegrasp.commander.eeg.config import EEGConfig
    from telegrasp.commander.eeg.virtual import VirtualSource
    from telegrasp.commander.signal.online import SignalBuffer
    from telegrasp.commander.virtual.config import PRESETS, VirtualSubjectConfig

    eeg = EEGConfig(source="virtual", virtual=VirtualSubjectConfig(subject=subject, seed=seed))
    src = VirtualSource.from_config(eeg)
    buffer = SignalBuffer(src.info, eeg.filters, eeg.quality)  # its output rate and montage
    freqs = np.array(PRESETS[eeg.virtual.preset].freqs)
    return build_stopper(decoder_config(setting, calibration), freqs, buffer.rate,
                         src.info.ch_names)


def calibration_path(out: Path, seed: int, subject: int) -> Path:
    """Where the calibration of virtual subject ``subject`` lives (one per seed)."""
    return out / f"calibration-seed{seed}-s{subject:02d}.npz"


def calibrate_unit(out: str, seed: int, subject: int, trials: int) -> dict[str, Any]:
    """A unit: the paper's calibration session for ``subject`` in simulated time, written
    once (to a temporary name, then renamed: a killed worker leaves no half file)."""
    import os

    from telegrasp.commander.virtual.config import VirtualSubjectConfig
    from telegrasp.lab.demo import calibrate_virtual

    path = calibration_path(Path(out), seed, subject)
    if not path.exists():
        tmp = path.with_name(f".{path.stem}-{os.getpid()}.npz")
        calibrate_virtual(VirtualSubjectConfig(subject=subject, seed=seed), tmp, trials)
        tmp.replace(path)
    return {"subject": subject, "file": str(path)}


def needs_calibration(setting: Setting) -> bool:
    return setting.method not in ("cca", "fbcca")


def calibrate_subjects(out: Path, seed: int, subjects: list[int], trials: int, *,
                       workers: int = 1, scheduler: str | None = None,
                       progress: Callable[[str], None] | None = None) -> None:
    """Every missing calibration of ``subjects``, fanned out like the runs.

    Raises
    ------
    RuntimeError
        When a calibration failed (no run of that subject could use it).
    """
    from telegrasp.shared.fanout import Unit, failures, fan_out

    say = progress or (lambda s: None)
    missing = [s for s in subjects if not calibration_path(out, seed, s).exists()]
    if not missing:
        return
    say(f"calibrating virtual subjects {missing} ({trials} trials each, simulated time)")
    done = fan_out([Unit(f"calibrate/s{s:02d}", calibrate_unit, (str(out), seed, s, trials))
                    for s in missing], workers=workers, scheduler=scheduler,
                   desc="calibrations")
    bad = failures(done)
    if bad:
        key, why = next(iter(bad.items()))
        raise RuntimeError(f"{key} failed: {why['error']}\n{why['traceback']}")


@functools.lru_cache(maxsize=128)
def subject_stopper(setting: Setting, calibration: str | None, subject: int,
                    seed: int, built: str | None = None) -> Any:
    """The decoder and stopping rule of ``setting`` for ``subject``, once per process (it
    keeps no state between gaze windows: sharing it changes no decision); read from
    ``built`` (:func:`stopper_unit`'s file) when given, else built here."""
    if built is not None:
        with open(built, "rb") as f:
            return pickle.load(f)  # noqa: S301 - this sweep's own file
    return build_subject_stopper(setting, Path(calibration) if calibration else None,
                                 subject, seed)


def stopper_unit(setting: Setting, calibration: str, subject: int, seed: int,
                 path: str) -> dict[str, Any]:
    """A unit: build the calibrated decoder of ``setting`` for ``subject`` (a TDCA fit
    and its stopping margins, seconds each) once for the whole sweep, into ``path``."""
    import os

    stopper = build_subject_stopper(setting, Path(calibration), subject, seed)
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "wb") as f:
        pickle.dump(stopper, f)
    os.replace(tmp, path)
    return {"file": path}


@contextlib.contextmanager
def built_stoppers(out: Path, pairs: list[tuple[Setting, int]], seed: int, *,
                   workers: int = 1, scheduler: str | None = None,
                   ) -> Iterator[dict[tuple[str, int], str]]:
    """The calibrated decoders of ``pairs`` (setting, subject), built once, fanned out, into
    a folder of ``out`` that lives as long as the sweep (so no later code reads them);
    ``{(setting name, subject): file}``.  One worker: none (each is built in-process).

    Raises
    ------
    RuntimeError
        When a build failed.
    """
    from telegrasp.shared.fanout import Unit, failures, fan_out

    need = sorted({(st, n) for st, n in pairs if needs_calibration(st)},
                  key=lambda p: (p[0].name, p[1]))
    if (workers == 1 and not scheduler) or not need:
        yield {}
        return
    folder = Path(tempfile.mkdtemp(prefix=".stoppers-", dir=out))
    try:
        files = {(st.name, n): str(folder / f"{st.method}-{i:03d}-s{n:02d}.pkl")
                 for i, (st, n) in enumerate(need)}
        done = fan_out([Unit(f"stopper/{st.name}/s{n:02d}", stopper_unit,
                             (st, str(calibration_path(out, seed, n)), n, seed,
                              files[(st.name, n)])) for st, n in need],
                       workers=workers, scheduler=scheduler, desc="decoders")
        bad = failures(done)
        if bad:
            key, why = next(iter(bad.items()))
            raise RuntimeError(f"{key} failed: {why['error']}\n{why['traceback']}")
        yield files
    finally:
        shutil.rmtree(folder, ignore_errors=True)


@dataclass(frozen=True, slots=True)
class Placement:
    """One run's scene: the object's and the box's centres, table frame, mm."""

    object_name: str
    object_xy: tuple[float, float]
    box_xy: tuple[float, float]


@dataclass
class RunResult:
    """One run of one task."""

    task: str
    setting: str
    subject: int
    placement: Placement
    success: bool
    completion_s: float | None
    outcome: str
    trials: int
    commands: int
    wrong_decisions: int
    sim_s: float
    wall_s: float
    commands_sent: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------
# Placements on the 5 cm grid.


def _two_moves(step: float) -> list[tuple[float, float]]:
    """Offsets exactly two ``step`` moves away (the paper's minimum of two commands)."""
    out = {(2 * step * sx, 0.0) for sx in (-1, 1)} | {(0.0, 2 * step * sy) for sy in (-1, 1)}
    out |= {(step * sx, step * sy) for sx in (-1, 1) for sy in (-1, 1)}
    return sorted(out)


def draw_placement(rng: np.random.Generator, objects: tuple[str, ...] = OBJECTS,
                   start_xy: tuple[float, float] = (0.0, 0.0)) -> Placement:
    """A random object two 5 cm moves from ``start_xy``, its box two 10 cm moves from it.

    Every position lies on the 5 cm grid; the box stays inside the table and
    the arm's workspace (|x|, |y| <= 250 mm) and does not cover the start.
    """
    name = objects[int(rng.integers(len(objects)))]
    obj_moves = _two_moves(50.0)
    ox, oy = obj_moves[int(rng.integers(len(obj_moves)))]
    ox, oy = ox + start_xy[0], oy + start_xy[1]
    # two 10 cm moves along one axis: a diagonal placement would put the box's
    # wall 15 mm from the object, where the open hand lands on it
    box_moves = [(bx + ox, by + oy) for bx, by in _two_moves(100.0) if bx == 0 or by == 0
                 if abs(bx + ox) <= 250 and abs(by + oy) <= 250
                 and max(abs(bx + ox - start_xy[0]), abs(by + oy - start_xy[1])) >= 100]
    bx, by = box_moves[int(rng.integers(len(box_moves)))]
    return Placement(name, (ox, oy), (bx, by))


def placed_scene(scenario: Any, placement: Placement) -> tuple[Any, Any]:
    """The scenario with only the placed object and its box (moved there)."""
    obj = scenario.object(placement.object_name)
    box = next(b for b in scenario.boxes if b.name == obj.box)
    box = box.model_copy(update={"position_mm": tuple(placement.box_xy)})
    obj = obj.model_copy(update={"position_mm": tuple(placement.object_xy)})
    return scenario.model_copy(update={"objects": (obj,), "boxes": (box,)}), box


# --------------------------------------------------------------------------
# One session in simulated time.


class SimulatedSession:
    """The commander's session, the virtual subject and the robot, in lockstep.

    It drives the live commander's own :class:`~telegrasp.commander.session.CommanderSession`
    in simulated time: it feeds it the virtual subject's EEG chunk by chunk, the
    robot's state (as the executor's heartbeat answers would) and its replies
    (as the command link's events), with the EEG clock as ``now``, and performs
    its effects: the subject's gaze, the onset on the next display flip (the
    stimulus generator is the GUI's luminance formula), the commands started on
    the physics.  The physics is stepped to the EEG clock.

    Parameters
    ----------
    sim : telegrasp.executor.robot.sim.Simulation
        The robot and scene, already set up for the task.
    decoder : DecoderConfig
        The live decoder's settings (with its calibration file if it needs one).
    virtual : VirtualSubjectConfig
        Which virtual subject looks at the blocks.
    operator : SimulatedOperator
    initial : FsmState
        Where the substep machine starts.
    loop_config : LoopConfig
    poll_s : float
        The lockstep's period (EEG chunk and physics step), s.
    stopper : DynamicStopper, optional
        The decoder, built once per subject (else from ``decoder``).
    mode : telegrasp.commander.modes.Mode, optional
        The machine behind the blocks (default: the substep mode); ``initial``
        is that mode's state.
    """

    def __init__(self, sim: Any, decoder: Any, virtual: Any, operator: Any,
                 initial: Any, loop_config: Any, eeg: Any = None,
                 poll_s: float = 0.05, stopper: Any = None, mode: Any = None) -> None:
        from telegrasp.commander.decoding.config import build_stopper
        from telegrasp.commander.decoding.online import GazeDecider
        from telegrasp.commander.eeg.config import EEGConfig
        from telegrasp.commander.eeg.virtual import VirtualSource
        from telegrasp.commander.signal.online import SignalBuffer
        from telegrasp.commander.virtual.config import PRESETS

        eeg = eeg or EEGConfig(source="virtual", virtual=virtual)
        self.sim = sim
        self.operator = operator
        self.lc = loop_config
        self.poll_s = poll_s
        self.src = VirtualSource.from_config(eeg.model_copy(update={"virtual": virtual}))
        self.src.chunk_s = poll_s
        self.subject = self.src.subject
        if self.src.stimulus is None:
            raise ValueError("the virtual source needs its stimulus generator")
        self.stim = self.src.stimulus
        preset = PRESETS[virtual.preset]
        self.freqs = np.array(preset.freqs)
        info = self.src.info
        buffer = SignalBuffer(info, eeg.filters, eeg.quality)
        if stopper is None:
            stopper = build_stopper(decoder, self.freqs, buffer.rate, info.ch_names)
        self.decider = GazeDecider(buffer, stopper, latency_s=decoder.latency_s)
        self.refresh_hz = preset.refresh_hz
        self.mode = mode or SubstepMode()
        self.core: CommanderSession[Any] = CommanderSession(
            self.mode, self.decider, loop_config, operator=operator, initial=initial)
        # warm the filters up: the live loop starts trials only when the links are up
        self.now = 0.0
        self._feed(1.0)
        self.t0 = self.now
        self._sim_at = (self.sim.time, self.now)  # the physics clock follows the EEG clock
        self._plan = getattr(self.sim, "last_plan", None)
        self.planning_hold_s = 0.0
        self.done: list[tuple[int, Command, Any]] = []
        self.commands: list[str] = []
        self.events: list[tuple[float, str, Any]] = []
        self._seq = itertools.count(1)

    @property
    def state(self) -> Any:
        """The trial loop's state (``state.fsm``: the mode's)."""
        return self.core.state

    @property
    def trials(self) -> int:
        return len(self.core.trials)

    @property
    def wrong(self) -> int:
        return self.core.wrong_decisions

    def _feed(self, seconds: float) -> None:
        end = self.now + seconds
        while self.now < end - 1e-9:
            chunk = self.src.read()
            if chunk is None:
                continue
            self.now = float(chunk.timestamps[-1])
            self.core.receive_eeg(chunk, self.now)

    def _perform(self, effects: list[Any]) -> None:
        for e in effects:
            if isinstance(e, LookAt):
                self.subject.look_at(to_index(e.block), self.now)
            elif isinstance(e, ShowOnset):
                t = (math.floor(self.now * self.refresh_hz) + 1) / self.refresh_hz
                self.stim.onset(t, -1 if e.intended is None else to_index(e.intended))
                self._perform(self.core.frame_shown(e.trial, t, self.now))
            elif isinstance(e, Submit):
                self._start(e.command)
            elif isinstance(e, TrialDone):
                self.events.append((self.now, "decided", (e.ended, e.record.intended)))

    def _start(self, cmd: Command) -> None:
        """Hand ``cmd`` to the physics, as the executor does with a command it receives."""
        seq = next(self._seq)
        self.core.submitted(seq, cmd, self.now)
        self.commands.append(str(cmd))
        self.events.append((self.now, "send", cmd))
        refusal = self.sim.start(cmd, lambda o, c=cmd, n=seq: self.done.append((n, c, o)))
        if refusal is not None:
            self._reply(fsm.CommandRefused(cmd, refusal),
                        Refused(seq, cmd, refusal, self.sim.state()))

    def _reply(self, reply: Any, event: Any) -> None:
        self.events.append((self.now, "reply", reply))
        self._perform(self.core.handle_link_event(event, self.now))

    def poll(self) -> None:
        """One period: EEG, physics, replies, the robot's state, the session's tick."""
        self._feed(self.poll_s)
        plan = getattr(self.sim, "last_plan", None)
        if plan is not None and plan is not self._plan:
            # the live executor plans on its physics thread: the robot stands still for
            # the planner's wall time while the operator's clock runs on
            self._plan = plan
            self.planning_hold_s += float(plan.wall_s)
            self._sim_at = (self._sim_at[0], self._sim_at[1] + float(plan.wall_s))
        sim_t, eeg_t = self._sim_at
        behind = (self.now - eeg_t) - (self.sim.time - sim_t)
        if behind > 0:
            self.sim.run_for(behind)
        while self.done:
            seq, cmd, outcome = self.done.pop(0)
            self._reply(fsm.CommandDone(cmd, outcome.ok, outcome.reason),
                        Completed(seq, cmd, outcome.ok, outcome.reason, self.sim.state()))
        self._perform(self.core.handle_link_event(StateUpdate(self.sim.state()), self.now))
        self._perform(self.core.handle_timer(self.now))

    def run_physics_ahead(self, seconds: float) -> None:
        """Step the physics ``seconds`` ahead of the EEG clock (a ground-truth check:
        an object let go comes to rest) and keep the lockstep from then on."""
        t = self.sim.time
        self.sim.run_for(seconds)
        sim_t, eeg_t = self._sim_at
        self._sim_at = (sim_t + (self.sim.time - t), eeg_t)

    @property
    def elapsed(self) -> float:
        return self.now - self.t0

    def close(self) -> None:
        self.src.close()


# --------------------------------------------------------------------------
# Set-up helpers (not timed).


def _run(sim: Any, cmd: Command, timeout_s: float = 10.0) -> Any:
    outcome: list[Any] = []
    refusal = sim.start(cmd, outcome.append)
    if refusal is not None:
        raise RuntimeError(f"set-up command {cmd} refused: {refusal}")
    t = 0.0
    while not outcome and t < timeout_s:
        sim.run_for(0.05)
        t += 0.05
    if not outcome:
        raise RuntimeError(f"set-up command {cmd} did not finish in {timeout_s} s")
    return outcome[0]


def _moves_to(sim: Any, z_mm: float) -> None:
    """Lower (or raise) the gripper to ``z_mm`` with real moves (50 mm at most each)."""
    z = sim.state().z_mm
    while abs(z_mm - z) > 1.0:
        d = int(round(max(-50.0, min(50.0, z_mm - z))))
        out = _run(sim, Translate(Axis.Z, d))
        if not out.ok:
            raise RuntimeError(f"set-up descent refused/failed: {out.reason}")
        z = sim.state().z_mm


def object_in_box(sim: Any, name: str, box: Any) -> bool:
    """Ground truth: the object's centre inside the box's footprint, and low (within 60 mm
    above the rim: a tall object stands in the box with its centre above the rim)."""
    pos, _ = sim.object_pose(name)
    x, y, z = (1000 * float(v) for v in pos)
    hx, hy = box.size_mm[0] / 2, box.size_mm[1] / 2
    return bool(abs(x - box.position_mm[0]) < hx and abs(y - box.position_mm[1]) < hy
                and z < box.size_mm[2] + 60)


def object_held(sim: Any, name: str, start_z_mm: float) -> bool:
    """Ground truth: the object is off the table by at least 5 cm and the hand reports it."""
    pos, _ = sim.object_pose(name)
    return sim.state().holding and 1000 * float(pos[2]) > start_z_mm + 50


# --------------------------------------------------------------------------
# One run.


def run_task(task_name: str, setting: Setting, subject: int, placement: Placement,
             scenario_path: Path, calibration: Path | None, seed: int = 0,
             max_sim_s: float = 300.0, robot_config: Any = None,
             stopper: Any = None,
             watch: Callable[[SimulatedSession], None] | None = None) -> RunResult:
    """Run ``task_name`` once for virtual subject ``subject``; see the module's docstring.

    ``stopper`` is the decoder built for this subject and setting
    (:func:`build_stopper`), to share between runs; built here when None.
    ``watch`` is called with the session after each of its periods (to look at it).
    A calibration the live commander would refuse (near chance,
    ``decoder.min_calibration_accuracy``) is refused here too: the run fails at once
    with the outcome :data:`REFUSED` and no trial.
    """
    from telegrasp.commander.decoding.config import check_calibration
    from telegrasp.commander.operator import SimulatedOperator
    from telegrasp.commander.virtual.config import VirtualSubjectConfig
    from telegrasp.executor.robot.config import RobotConfig
    from telegrasp.executor.robot.sim import Simulation
    from telegrasp.shared.scenario import load_scenario

    wall0 = time.perf_counter()
    if stopper is None:
        stopper = build_subject_stopper(setting, calibration, subject, seed)
    try:
        check_calibration(stopper, decoder_config(setting, calibration))
    except ValueError:  # as a live session: nothing is sent, the robot never moves
        return RunResult(task_name, setting.name, subject, placement, False, None, REFUSED,
                         0, 0, 0, 0.0, round(time.perf_counter() - wall0, 2))
    scene, box = placed_scene(load_scenario(scenario_path), placement)
    # the substep mode needs no perception: switched off, the physics is the same and the
    # scans after each motion cost no wall time
    rc = robot_config or RobotConfig(autonomous={"enabled": False})
    with Simulation(rc, scene) as sim:
        task = _operator_task(scenario_path, placement, box)
        name = placement.object_name
        z0 = 1000 * float(sim.object_pose(name)[0][2])
        ox, oy = placement.object_xy
        sim.run_for(0.5)  # let the object settle
        initial = fsm.initial_state()
        if task_name in ("task2", "task3", "task4"):
            sim.teleport((ox, oy, 200.0))
            sim.run_for(0.2)
            initial = replace(initial, substep=Substep.POSTURE)
        if task_name in ("task3", "task4"):
            _run(sim, Release(task.posture))
            initial = replace(initial, substep=Substep.DESCEND, posture=task.posture)
            if task_name == "task3":
                _moves_to(sim, task.grasp_z + 3 * fsm.DESCEND_STEP_MM)
        if task_name == "task4":
            _moves_to(sim, task.grasp_z)
            out = _run(sim, Grasp(task.posture, task.level), timeout_s=20.0)
            if not (out.ok and object_held(sim, name, z0)):
                raise RuntimeError(f"set-up grasp of {name} at {placement.object_xy} failed: "
                                   f"{out.reason} {out.detail}")
            initial = replace(initial, substep=Substep.TO_BOX)
        operator = SimulatedOperator(task)
        if task_name == "task4":
            operator._grasped = True  # it saw its own grasp come up holding
        decoder = decoder_config(setting, calibration)
        virtual = VirtualSubjectConfig(subject=subject, seed=seed)
        lc = LoopConfig(gaze_s=setting.gaze_s)
        sess = SimulatedSession(sim, decoder, virtual, operator, initial, lc, stopper=stopper)
        try:
            success, outcome = _play(task_name, sess, task, placement, box, z0, max_sim_s,
                                     watch)
        finally:
            sess.close()
        end_t = sess.now
        return RunResult(task_name, setting.name, subject, placement, success,
                         round(end_t - sess.t0, 2) if success else None, outcome,
                         sess.trials, len(sess.commands), sess.wrong, round(sess.elapsed, 2),
                         round(time.perf_counter() - wall0, 2), list(sess.commands))


def _operator_task(scenario_path: Path, placement: Placement, box: Any) -> Any:
    """The operator's task: the scenario's object and box, at this run's placement."""
    from telegrasp.commander.operator import task_from_scenario

    posture, level = GRIPS.get(placement.object_name, (None, None))
    base = task_from_scenario(scenario_path, placement.object_name, posture, level)
    return replace(base, object_xy=placement.object_xy,
                   box_xy=(float(box.position_mm[0]), float(box.position_mm[1])))


def _play(task_name: str, sess: SimulatedSession, task: Any, placement: Placement, box: Any,
          z0: float, max_sim_s: float,
          watch: Callable[[SimulatedSession], None] | None = None) -> tuple[bool, str]:
    """Drive the session until the task's end condition; returns (success, outcome)."""
    sim, name = sess.sim, placement.object_name
    budget = MAX_TRIALS.get(task_name)
    seen = 0
    while sess.elapsed < max_sim_s:
        sess.poll()
        if watch is not None:
            watch(sess)
        if sim.object_crushed(name):
            return False, f"{name} crushed"
        new = sess.events[seen:]
        seen = len(sess.events)
        for _t, kind, what in new:
            if kind == "decided" and task_name == "task2":
                ended, _intended = what
                if ended.outcome == "block":
                    action = fsm.action_for(Substep.POSTURE, ended.block, fsm.BLOCK_TABLE)
                    if not (isinstance(action, fsm.PreShape) and action.posture is task.posture):
                        return False, f"chose block {ended.block} ({type(action).__name__})"
            if kind != "reply" or not isinstance(what, fsm.CommandDone):
                continue
            cmd = what.command
            if task_name == "task1" and isinstance(cmd, Translate):
                s = sim.state()
                pos, _ = sim.object_pose(name)
                if math.hypot(s.x_mm - 1000 * pos[0], s.y_mm - 1000 * pos[1]) <= 15.0:
                    return True, "over the object"
            if task_name == "task2" and isinstance(cmd, Release):
                return (cmd.posture is task.posture), f"posture {cmd.posture.name.lower()}"
            if task_name == "task3" and isinstance(cmd, Grasp):
                if what.ok and object_held(sim, name, z0):
                    return True, "held after the ascent"
                return False, f"grasp {what.reason or 'did not hold'}"
            if task_name in ("task4", "whole") and isinstance(cmd, Release) and \
                    sess.state.fsm.substep is Substep.TRANSLATE:
                sess.run_physics_ahead(1.0)  # let it come to rest
                inside = object_in_box(sim, name, box)
                if task_name == "task4" or inside:
                    return inside, f"released {'in' if inside else 'outside'} the box"
        if budget is not None and sess.trials >= budget:
            return False, f"not done in {budget} trials"
        if sess.operator.finished and not sess.operator.success:
            return False, sess.operator.outcome
    return False, f"not done in {max_sim_s:.0f} s"


# --------------------------------------------------------------------------
# The benchmark.


def run_record(task_name: str, setting: str, run: int, r: RunResult) -> dict[str, Any]:
    """One run as the per-run list (``runs.json``) and the journal hold it."""
    pl = r.placement
    return {"setting": setting, "task": task_name, "run": run, "subject": r.subject,
            "object": pl.object_name, "object_xy": list(pl.object_xy),
            "box_xy": list(pl.box_xy), "success": r.success, "completion_s": r.completion_s,
            "outcome": r.outcome, "trials": r.trials, "commands": r.commands_sent,
            "wrong_decisions": r.wrong_decisions, "wall_s": r.wall_s}


def task_unit(task_name: str, setting: Setting, run: int, subject: int, placement: Placement,
              scenario_path: str, calibration: str | None, seed: int,
              stopper_file: str | None = None) -> dict[str, Any]:
    """A unit: run ``run`` of ``task_name`` with ``setting``, a pure function of its
    arguments (``stopper_file``: the decoder :func:`built_stoppers` made for it, the same
    as one built here); a set-up that physics would not allow is a record with
    ``skipped``."""
    stopper = subject_stopper(setting, calibration, subject, seed, stopper_file)
    try:
        r = run_task(task_name, setting, subject, placement, Path(scenario_path),
                     Path(calibration) if calibration else None, seed=seed, stopper=stopper)
    except RuntimeError as e:
        return {"setting": setting.name, "task": task_name, "run": run, "subject": subject,
                "object": placement.object_name, "skipped": str(e)}
    return run_record(task_name, setting.name, run, r)


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """A task's figures over its runs (records of :func:`run_record`): the success rate
    with its 95 % Wilson interval, the successful runs' mean completion time with its
    95 % Student-t interval."""
    from telegrasp.shared.stats import mean_ci, wilson

    ok = [r for r in runs if r["success"]]
    times = [r["completion_s"] for r in ok if r["completion_s"] is not None]
    return {
        "runs": len(runs),
        "successes": len(ok),
        "success_rate": round(len(ok) / len(runs), 3) if runs else None,
        "success_ci95": wilson(len(ok), len(runs)),
        "completion_s": round(float(np.mean(times)), 2) if times else None,
        "completion_sd_s": round(float(np.std(times, ddof=1)), 2) if len(times) > 1 else None,
        "completion_ci95": mean_ci(times),
        "trials_mean": round(float(np.mean([r["trials"] for r in runs])), 2) if runs else None,
        "wrong_decisions_mean": round(float(np.mean([r["wrong_decisions"] for r in runs])), 2)
        if runs else None,
        "failures": sorted({r["outcome"] for r in runs if not r["success"]}),
    }


def setting_json(setting: Setting) -> dict[str, Any]:
    return {"method": setting.method, "steps_s": list(setting.steps_s),
            "dynamic": setting.dynamic, "target_accuracy": setting.target_accuracy,
            "final_accuracy": setting.final_accuracy}


def task_units(points: list[tuple[Setting, int]], tasks: tuple[str, ...] | list[str],
               placements: list[Placement], out: Path, seed: int, scenario_path: Path,
               built: dict[tuple[str, int], str]) -> list[Any]:
    """The units of a task sweep: per (setting, its subject count), task and placement
    ``i``, run ``i`` with subject ``i mod subjects``, keyed ``setting/task/i``."""
    from telegrasp.shared.fanout import Unit

    units = []
    for st, n in points:
        for task_name in tasks:
            for i, pl in enumerate(placements):
                subj = i % n
                cal = str(calibration_path(out, seed, subj)) if needs_calibration(st) else None
                units.append(Unit(f"{st.name}/{task_name}/{i}", task_unit,
                                  (task_name, st, i, subj, pl, str(scenario_path), cal, seed,
                                   built.get((st.name, subj))),
                                  cost=TASK_COST[task_name] * st.gaze_s))
    return units


def unit_error_line(d: Any) -> str:
    """The progress line of a unit that raised (its record is in ``failed_units``)."""
    return f"{d.key}: FAILED with an error ({d.error}); it is in failed_units"


def run_result(r: Mapping[str, Any]) -> str:
    """``ok 38.2`` or ``FAILED <outcome>``: a run's result in a progress line."""
    return f"ok {r['completion_s']}" if r["success"] else f"FAILED {r['outcome']}"


def say_run(say: Callable[[str], None], runs: int) -> Callable[[Any], None]:
    def line(d: Any) -> None:
        r = d.record
        if not d.ok:
            say(unit_error_line(d))
        elif "skipped" in r:
            say(f"{r['setting']} {r['task']} run {r['run'] + 1}/{runs}: set-up failed "
                f"({r['skipped']})")
        else:
            say(f"{r['setting']} {r['task']} run {r['run'] + 1}/{runs} (subject "
                f"{r['subject']}, {r['object']}): {run_result(r)} [{r['trials']} "
                f"trials, {r['wrong_decisions']} wrong, {r['wall_s']:.1f} s wall]"
                + (" (resumed)" if d.resumed else ""))
    return line


def bench_task(out: Path, runs: int = 10, tasks: tuple[str, ...] = TASKS,
               settings: tuple[Setting, ...] | None = None, subjects: int = 10, seed: int = 0,
               scenario_path: Path | None = None, calibration_trials: int = 60,
               progress: Callable[[str], None] | None = None, *, workers: int = 1,
               scheduler: str | None = None, journal: Path | None = None,
               resume: Path | None = None) -> dict[str, Any]:
    """Run every task ``runs`` times per setting; returns the JSON-ready report.

    Run ``i`` of a task uses virtual subject ``i % subjects`` and placement
    ``i`` of a seeded sequence; both settings see the same subjects and
    placements, so their difference is the decoder's.  Calibrations (the
    paper's 60-trial session, in simulated time) are written to
    ``out/calibration-seedS-sNN.npz`` and reused.  Every (setting, task, run)
    is one unit of :func:`telegrasp.shared.fanout.fan_out` (``workers``,
    ``scheduler``, ``journal``, ``resume``): the report is the same whatever
    runs them, apart from its wall times.

    Raises
    ------
    telegrasp.shared.fanout.FanOutError
        When ``resume`` is another sweep's journal or ``scheduler`` does not answer.
    """
    from telegrasp.shared.fanout import failures, fan_out
    from telegrasp.shared.scenario import SCENARIO_DIR, load_scenario

    say = progress or (lambda s: None)
    out.mkdir(parents=True, exist_ok=True)
    scenario_path = scenario_path or SCENARIO_DIR / "default.toml"
    load_scenario(scenario_path)  # a bad file is refused before any calibration runs
    settings = settings or default_settings()
    rng = np.random.default_rng(seed)
    placements = [draw_placement(rng) for _ in range(runs)]
    wall0 = time.perf_counter()
    header = {"bench": "task", "runs": runs, "tasks": list(tasks), "subjects": subjects,
              "seed": seed, "scenario": str(scenario_path),
              "calibration_trials": calibration_trials,
              "settings": {st.name: setting_json(st) for st in settings}}
    if resume is not None:  # refuse another sweep's journal before calibrating anything
        from telegrasp.shared.fanout import read_journal

        read_journal(resume, header)
    used = sorted({i % subjects for i in range(runs)})
    if any(needs_calibration(st) for st in settings):
        calibrate_subjects(out, seed, used, calibration_trials, workers=workers,
                           scheduler=scheduler, progress=say)
    with built_stoppers(out, [(st, n) for st in settings for n in used], seed,
                        workers=workers, scheduler=scheduler) as built:
        units = task_units([(st, subjects) for st in settings], tasks, placements, out,
                           seed, scenario_path, built)
        done = fan_out(units, workers=workers, scheduler=scheduler, journal=journal,
                       resume=resume, header=header, on_done=say_run(say, runs),
                       desc="runs")
    records = {d.key: d.record for d in done if d.ok}
    report: dict[str, Any] = {"runs_per_task": runs, "subjects": min(subjects, runs),
                              "seed": seed, "objects": list(OBJECTS),
                              "paper_table3": PAPER_TABLE3,
                              "settings": {st.name: setting_json(st) for st in settings}}
    all_runs: list[dict[str, Any]] = []
    for st in settings:
        per_task: dict[str, Any] = {}
        for task_name in tasks:
            mine = [records[k] for i in range(runs)
                    if (k := f"{st.name}/{task_name}/{i}") in records]
            ran = [r for r in mine if "skipped" not in r]
            all_runs += ran
            per_task[task_name] = summarise(ran)
        report[st.name] = per_task
    if "paper" in report and "best" in report and "whole" in tasks:
        p, b = report["paper"]["whole"], report["best"]["whole"]
        third = float(PAPER_TABLE3["whole"]["completion_s"] or 0.0) / 3
        report["goal"] = {
            "whole_under_s": round(third, 2),
            "best_whole_s": b["completion_s"],
            "time_met": b["completion_s"] is not None and b["completion_s"] < third,
            "success_higher": (b["success_rate"] or 0) > (p["success_rate"] or 0),
        }
    report["skipped_runs"] = {k: r["skipped"] for k, r in records.items() if "skipped" in r}
    report["failed_units"] = failures(done)
    report["wall_s"] = round(time.perf_counter() - wall0, 1)
    (out / "runs.json").write_text(__import__("json").dumps(all_runs, indent=1))
    report["files"] = {"runs": str(out / "runs.json")}
    if journal is not None:
        report["files"]["journal"] = str(journal)
    try:
        report["files"]["plot"] = str(plot_report(report, out / "task-bench.png"))
    except Exception as e:  # a plot is a convenience; the numbers are the result
        log.warning("plot not written: %s", e)
    return report


def plot_report(report: dict[str, Any], path: Path) -> Path:
    """Success rate and completion time per task beside the paper's Table 3, the
    simulated settings with their 95 % intervals (Wilson; Student-t over the successful
    runs); the paper's table gives no interval to draw."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for t in TASKS if t in report.get("paper", report.get("best", {}))]
    names = [n for n in ("paper", "best") if n in report]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    width = 0.8 / (len(names) + 1)
    x = np.arange(len(tasks))
    series = [("Kim et al. 2023 Table 3", PAPER_TABLE3)] + [(f"simulated: {n}", report[n])
                                                             for n in names]
    for k, (label, data) in enumerate(series):
        for ax, key, ci_key, scale in ((a1, "success_rate", "success_ci95", 100.0),
                                       (a2, "completion_s", "completion_ci95", 1.0)):
            vals = np.array([scale * (data[t][key] or 0.0) for t in tasks])
            cis: list[Any] = [data[t].get(ci_key) for t in tasks]
            err = None
            if any(cis):
                lo = np.array([scale * c[0] if c else v for c, v in zip(cis, vals, strict=True)])
                hi = np.array([scale * c[1] if c else v for c, v in zip(cis, vals, strict=True)])
                err = np.vstack([vals - lo, hi - vals]).clip(min=0)
            ax.bar(x + k * width, vals, width, yerr=err, capsize=3, label=label)
    for a, ylabel in ((a1, "success rate, % (95 % Wilson CI)"),
                      (a2, "completion time, s (95 % t CI, successful runs)")):
        a.set_xticks(x + width * len(names) / 2, tasks)
        a.set_ylabel(ylabel)
        a.grid(axis="y", alpha=0.3)
    a1.set_ylim(0, 105)
    a2.legend(fontsize=8)
    fig.suptitle(f"telegrasp bench task: {report['runs_per_task']} runs per task, "
                 f"{report['subjects']} virtual subjects")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
