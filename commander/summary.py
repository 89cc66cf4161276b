"""The summary of a live session: what ``telegrasp commander --json`` and the demo write.

:func:`summary` turns a :class:`~telegrasp.commander.loop.SessionResult`, the
operator (if one was simulated) and the settings into a JSON-ready dict;
:func:`format_summary` is that dict for people.

Whether the task was done: a simulated operator knows (it checks that the
object went down inside its box); for a person the commander decides from the
commands the executor completed, since neither machine has a terminal state
(the substep machine returns to *translate* after a release, for the next
object; the selection machine to its objects).  The task counts as done when
a grasp (``[O,G,…]`` or ``[A,G,…]``) completed ok and a release or place
(``[O,R,…]`` or ``[A,P,…]``) completed ok after it: an object was taken and
let go again.  Where it was let go the commander cannot tell; a person who
dropped it beside the box says so.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from telegrasp.commander.session import CommandRecord, Operator

if TYPE_CHECKING:
    from telegrasp.commander.config import CommanderConfig
    from telegrasp.commander.loop import SessionResult

#: Command prefixes that take an object, and that let it go.
_GRASPS = ("[O,G,", "[A,G,")
_RELEASES = ("[O,R,", "[A,P,")


def answered(commands: list[CommandRecord]) -> int:
    """Commands the executor answered (acknowledged, refused or completed)."""
    return sum(1 for c in commands if c.t_done is not None or
               (c.t_answer is not None and not c.answer.startswith("lost")))


def task_done_at(commands: list[CommandRecord]) -> float | None:
    """When the task was done by the commands alone (see the module), or None."""
    grasped = False
    for c in commands:
        if c.done != "ok":
            continue
        if c.command.startswith(_GRASPS):
            grasped = True
        elif c.command.startswith(_RELEASES) and grasped:
            return c.t_done
    return None


def summary(result: SessionResult, operator: Operator[Any] | None = None,
            config: CommanderConfig | None = None, *,
            failure: str | None = None) -> dict[str, Any]:
    """The session's summary as a JSON-ready dict.

    Parameters
    ----------
    result : SessionResult
    operator : Operator, optional
        The simulated operator (:mod:`telegrasp.commander.operator`); its
        ``success`` and ``outcome`` decide. Without one, the commands do (see
        the module).
    config : CommanderConfig, optional
        For the EEG source, decoder, calibration and gaze window.
    failure : str, optional
        Why the session failed whatever happened in it (the executor died): it
        is the outcome, and ``success`` is false.

    Returns
    -------
    dict
        ``success``, ``outcome``, ``completion_s`` (first onset to the
        completing command's end; None unless done), ``session_s``, ``trials``,
        ``commands``, ``answered``, ``command_list``, ``wrong_decisions``,
        ``no_decision_trials``, ``mean_gaze_s``, ``mode``, ``eeg_source``,
        ``decoder``, ``gaze_s``, ``calibration`` (path or None), ``pretrained_from`` (the
        people a pretrained decoder learned from) and ``calibration_note``, ``operator``
        (whether one was simulated), ``object`` and ``box`` (its task),
        ``waited_s``, ``status_seen``, ``frames``, ``dropped_frames``,
        ``recorder_dropped_frames`` (left out of the GUI video, never from the screen),
        ``executor_clock`` (its offset from this host's clock, estimated from the
        heartbeats: offset_ms, uncertainty_ms, samples), ``robot`` (the last reported
        state) and ``files`` (the recordings).
    """
    trials, commands = result.trials, result.commands
    n_answered = answered(commands)
    done_at = task_done_at(commands)
    if failure is not None:
        success, outcome = False, failure
    elif not n_answered and (commands or result.robot is None):
        success, outcome = False, "the executor never answered"
    elif operator is not None:
        success = bool(getattr(operator, "success", False))
        outcome = getattr(operator, "outcome", "") or result.error or "not finished"
    else:
        success = done_at is not None
        outcome = "an object was grasped and released" if success else \
            (result.error or "not finished")
    if success and done_at is None:
        done_at = max((c.t_done or c.t for c in commands), default=result.ended)
    first = min((t.onset for t in trials), default=result.started)
    decided = [t for t in trials if t.outcome == "block"]
    task = getattr(operator, "task", None)
    decoder = getattr(config, "decoder", None)
    calibration = getattr(decoder, "calibration", None)
    robot = result.robot
    return {
        "success": success,
        "outcome": outcome,
        "completion_s": round(done_at - first, 2) if success and done_at is not None else None,
        "session_s": round(result.ended - result.started, 2),
        "trials": len(trials),
        "commands": len(commands),
        "answered": n_answered,
        "command_list": [c.command for c in commands],
        "wrong_decisions": result.wrong_decisions,
        "no_decision_trials": len(trials) - len(decided),
        "mean_gaze_s": round(sum(t.gaze_s for t in trials) / len(trials), 3) if trials else None,
        "mode": result.mode or (config.loop.mode if config is not None else None),
        "eeg_source": config.eeg.source if config is not None else None,
        "decoder": getattr(decoder, "method", None),
        "gaze_s": decoder.steps_s[-1] if decoder is not None else None,
        "dynamic_stopping": getattr(decoder, "dynamic", None),
        "costly_accuracy": getattr(decoder, "costly_accuracy", None),
        "calibration": str(calibration) if calibration is not None else None,
        "pretrained_from": list(result.pretrained_from),
        "calibration_note": (
            f"pretrained on {len(result.pretrained_from)} other people: no calibration of "
            "this user, whose EEG was recentred as it came" if result.pretrained_from else None),
        "operator": operator is not None,
        "object": getattr(task, "object_name", None),
        "box": getattr(task, "box_name", None),
        "waited_s": round(result.waited_s, 2),
        "status_seen": list(result.status_seen),
        "frames": result.frames,
        "dropped_frames": result.dropped_frames,
        "recorder_dropped_frames": result.recorder_dropped_frames,
        "executor_clock": result.clock_offset,
        "robot": None if robot is None else {
            "x_mm": robot.x_mm, "y_mm": robot.y_mm, "z_mm": robot.z_mm,
            "holding": robot.holding, "crushed": robot.crushed},
        "files": dict(result.files),
    }


def format_summary(s: dict[str, Any]) -> str:
    """The summary for people (the keys of :func:`summary`; the demo adds its own lines)."""
    task = f"{s['object']} to the {s['box']} box" if s.get("object") else "the task"
    lines = [
        f"{task} ({s.get('mode') or 'substep'} mode) -> "
        f"{'SUCCESS' if s['success'] else 'FAILED'} ({s['outcome']})",
        f"completion time: {s['completion_s']} s" if s["success"] else
        f"session time: {s['session_s']} s",
        f"trials: {s['trials']}, commands: {s['commands']} ({s['answered']} answered), "
        f"wrong decisions: {s['wrong_decisions']}, trials with no decision: "
        f"{s['no_decision_trials']}",
        f"EEG {s['eeg_source']}, decoder {s['decoder']}, gaze up to {s['gaze_s']} s"
        + (f" (mean {s['mean_gaze_s']} s)" if s["mean_gaze_s"] is not None else "")
        + f", calibration {s['calibration'] or 'none'}"
        + (f" ({s['calibration_note']})" if s.get("calibration_note") else ""),
        f"GUI frames: {s['frames']} presented, {s['dropped_frames']} dropped"
        + (f", {s['recorder_dropped_frames']} left out of the recording"
           if s.get("recorder_dropped_frames") else ""),
    ]
    if s["command_list"]:
        lines.append("commands: " + " ".join(s["command_list"]))
    lines += [f"wrote {k}: {v}" for k, v in s["files"].items()]
    return "\n".join(lines)
