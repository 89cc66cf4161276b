"""The robot state every executor reply carries (PROTOCOL.md §4)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from telegrasp.protocol.commands import Posture


@dataclass(frozen=True, slots=True)
class Marker:
    """Something the operator can select in the autonomous mode (PROTOCOL.md §4.1).

    Attributes
    ----------
    id : int
        The number an ``[A,G,id]`` (object) or ``[A,P,id]`` (box) names.
    u, v : int
        Where it appears in the executor's video frame, pixels from the
        top-left corner of the stream's full frame (640x480 by default).
    x_mm, y_mm : int
        Where the executor's perception puts it on the table, mm in the table
        frame (what an operator recognises in the video as "that object").
    """

    id: int
    u: int
    v: int
    x_mm: int = 0
    y_mm: int = 0


@dataclass(frozen=True, slots=True)
class RobotState:
    """What the executor reports about its robot in every reply.

    Attributes
    ----------
    x_mm, y_mm, z_mm : float
        Grasp-centre position in the table frame, mm (origin: table centre on
        its surface, z up).
    posture : Posture
        The hand's current posture (its open shape when not grasping).
    grip : int
        Grip level of the current grasp, 1..3, or 0 when not grasping.
    holding : bool
        An object is held (contacts on opposing fingers carry load).
    crushed : bool
        A fragile object was crushed by the last grasp.
    busy : bool
        A motion is in progress.
    objects : tuple of Marker or None
        Autonomous-mode extension: the object candidates the executor's own
        perception found on the table (``obj=`` token), ``None`` when the
        executor does not report them.
    boxes : tuple of Marker or None
        Autonomous-mode extension: the boxes an ``[A,P,n]`` can name
        (``box=`` token), ``None`` when not reported.
    """

    x_mm: float = 0.0
    y_mm: float = 0.0
    z_mm: float = 200.0
    posture: Posture = Posture.THREE_FINGER
    grip: int = 0
    holding: bool = False
    crushed: bool = False
    busy: bool = False
    objects: Optional[tuple[Marker, ...]] = None
    boxes: Optional[tuple[Marker, ...]] = None
