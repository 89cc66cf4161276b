"""What this robot means by each reason code it sends (PROTOCOL.md §8 lists them)."""

from __future__ import annotations

from telegrasp.protocol.reasons import Reason

#: Reason codes this robot puts in refusals and outcomes (PROTOCOL.md's table).
REASONS: dict[Reason, str] = {
    Reason.WORKSPACE: "translate target, [A,G] candidate or [A,P] box outside the configured "
    "workspace box; arm not moved",
    Reason.IK_MISS: "inverse kinematics cannot reach the target within tolerance; arm not moved "
    "(an autonomous motion: braked to rest and held when a point was out of reach)",
    Reason.BUSY: "a motion is already running; send [S] first or wait for its completion",
    Reason.STOPPED: "the motion was halted by a stop command",
    Reason.WATCHDOG: "the motion was halted by the command-link watchdog (hold)",
    Reason.BLOCKED: "a translate ended more than the tolerance away from its target "
    "(something stopped the arm)",
    Reason.GRASP_EMPTY: "the grasp ended (after the ascent) with nothing held",
    Reason.CRUSHED: "a fragile object was crushed by the grasp's force",
    Reason.CLOSED: "the robot has been shut down",
    Reason.STALLED: "the physics thread did not answer in time; the command was cancelled and "
    "never runs",
    Reason.UNSUPPORTED: "the autonomous mode is switched off on this robot ([A,G]/[A,P] refused)",
    Reason.NO_OBJECT: "[A,G,id]: id is not in the current candidate list",
    Reason.NO_BOX: "[A,P,box]: the robot knows no box with that number",
    Reason.NOT_HOLDING: "[A,P,box]: nothing is held",
    Reason.HOLDING: "[A,G,id]: the hand holds an object: place it first ([A,P,box]) or release it",
    Reason.INTERNAL: "the robot failed inside the running command (logged with its traceback); "
    "the arm and the grip were held where they were",
    Reason.PLAN_FAILED: "[A,G,id]: no force-closure grasp was found within the planning budget, "
    "or the planned grasp would take the grasp centre outside the workspace; the robot "
    "did not move",
}
