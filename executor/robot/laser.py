"""The laser pointer: a red dot where the gripper axis meets the scene.

The laser sits at the palm centre and points along the gripper axis
(straight down); a ray test that skips the robot's own collision group finds
the spot, and a small visual sphere marks it in the rendered scene.
"""

from __future__ import annotations

import numpy as np
import pybullet as p
from numpy.typing import NDArray
from telegrasp.executor.robot.scene import ROBOT_GROUP
from telegrasp.executor.robot.urdf import GRASP_CENTRE_DEPTH, PALM_SIZE

_LASER_RGBA = (1.0, 0.05, 0.05, 1.0)


class Laser:
    """The laser dot in client ``cid``.

    Attributes
    ----------
    point : (float, float, float) or None
        Where the laser hits the scene, m (world); ``None`` when it hits
        nothing (or before the first :meth:`update`).
    """

    def __init__(self, cid: int) -> None:
        self._cid = cid
        self.point: tuple[float, float, float] | None = None
        self._body = p.createMultiBody(
            baseMass=0,
            baseCollisionShapeIndex=-1,
            baseVisualShapeIndex=p.createVisualShape(
                p.GEOM_SPHERE, radius=0.004, rgbaColor=_LASER_RGBA, physicsClientId=cid
            ),
            basePosition=[0, 0, -1],
            physicsClientId=cid,
        )

    @property
    def body(self) -> int:
        """The dot's body id (a visual sphere without collision)."""
        return self._body

    def update(self, gc: NDArray[np.float64]) -> None:
        """Cast the ray from the palm above the grasp centre ``gc`` (m) and move the dot."""
        palm_bottom = gc[2] + GRASP_CENTRE_DEPTH - PALM_SIZE[2] - 0.001
        hit = p.rayTest([gc[0], gc[1], palm_bottom], [gc[0], gc[1], -0.5],
                        collisionFilterMask=0xFFFF & ~ROBOT_GROUP,
                        physicsClientId=self._cid)[0]
        if hit[0] >= 0:
            self.point = tuple(float(v) for v in hit[3])  # type: ignore[assignment]
            where = [hit[3][0], hit[3][1], hit[3][2] + 0.001]
        else:
            self.point = None
            where = [0, 0, -1]
        p.resetBasePositionAndOrientation(self._body, where, [0, 0, 0, 1],
                                          physicsClientId=self._cid)
