"""The autonomous mode's hand-offs: depth perception, the planner and its twin, markers.

:class:`Sensing` builds the :class:`~telegrasp.executor.perception.scanner.Scanner`
(rendering from the video camera's pose, so that marker pixels match the
stream), the :class:`~telegrasp.executor.planner.twin.PlanningTwin` and the
:class:`~telegrasp.executor.planner.planner.GraspPlanner`; it rescans the
table when told, turns candidates and boxes into the markers of the state
report, and hands a candidate to the planner.  Without the autonomous mode it
builds nothing and reports no markers.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Callable, Generator, Sequence

import numpy as np
from numpy.typing import NDArray
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.motion import outside_workspace
from telegrasp.executor.video.config import CameraConfig
from telegrasp.protocol.state import Marker
from telegrasp.shared.scenario import Scenario

if TYPE_CHECKING:
    from telegrasp.executor.perception.scanner import Candidate, Scanner
    from telegrasp.executor.planner.planner import GraspPlanner, Plan
    from telegrasp.executor.planner.twin import PlanningTwin

log = logging.getLogger(__name__)


class Sensing:
    """Perception and planning hand-offs of the autonomous mode (see the module doc).

    Parameters
    ----------
    config : RobotConfig
        The robot's settings (the workspace, ``autonomous``).
    scenario : Scenario
        The scene (the table and the boxes).
    camera : CameraConfig
        The video camera's pose.
    stream_size : (int, int)
        (width, height) of the video stream the marker pixels refer to.
    grasp_centre : callable
        The grasp centre now, (3,) m (candidates nearest it are listed first).

    Attributes
    ----------
    scanner : Scanner or None
    planner : GraspPlanner or None
        ``None`` until :meth:`build` (and without the autonomous mode).
    scan_due : float or None
        Simulated time of the next rescan, s.
    scan_failures : int
        Scans that raised (the previous candidates were kept).
    box_markers : tuple of Marker or None
    """

    def __init__(self, config: RobotConfig, scenario: Scenario, camera: CameraConfig,
                 stream_size: tuple[int, int],
                 grasp_centre: Callable[[], NDArray[np.float64]]) -> None:
        self.config = config
        self.scenario = scenario
        self._camera = camera
        self._stream_size = stream_size
        self._grasp_centre = grasp_centre
        self.scanner: Scanner | None = None
        self.planner: GraspPlanner | None = None
        self._twin: PlanningTwin | None = None
        self.scan_due: float | None = None
        self.scan_failures = 0
        self.box_markers: tuple[Marker, ...] | None = None

    def build(self, cid: int, robot: int, hardware: bool,
              laser_point: tuple[float, float, float] | None) -> None:
        """Perception, the planning twin and the box markers; a first scan.

        Parameters
        ----------
        cid, robot : int
            The live client and the robot body (the scanner's self-filter).
        hardware : bool
            The live client renders with the EGL plugin.
        laser_point : (float, float, float) or None
            Where the laser dot is now, m.
        """
        from telegrasp.executor.perception.scanner import Scanner
        from telegrasp.executor.planner.planner import GraspPlanner
        from telegrasp.executor.planner.twin import PlanningTwin

        auto = self.config.autonomous
        self.scanner = Scanner(cid, robot, self._camera, self.scenario.table,
                               self.scenario.boxes, auto.perception,
                               stream_size=self._stream_size, hardware=hardware)
        self._twin = PlanningTwin(self.config.base_mm, self.scenario.table,
                                  self.scenario.boxes)
        self.planner = GraspPlanner(self._twin, auto.planner)
        # A box outside the workspace cannot be named ([A,P] is refused
        # WORKSPACE) and one off the frame cannot be seen: left out; the
        # others keep their fixed numbers.
        boxes = []
        for i, b in enumerate(self.scenario.boxes):
            u, v = self.scanner.project_table_point(
                (b.position_mm[0] / 1000, b.position_mm[1] / 1000, b.size_mm[2] / 2000))
            marker = self.marker(i + 1, u, v, b.position_mm[0], b.position_mm[1])
            if marker is not None:
                boxes.append(marker)
        self.box_markers = tuple(boxes)
        self.rescan(laser_point)
        # Once more when the objects have come to rest on the table.
        self.scan_due = auto.perception.settle_s

    def rescan(self, laser_point: tuple[float, float, float] | None) -> None:
        """Perceive the table now (one depth render); the candidate list is replaced.

        The laser dot at ``laser_point`` (m) is drawn into the depth image as a
        tiny sphere.  A scan that fails is logged with its traceback and
        counted (``scan_failures``); the previous candidates stay.
        """
        self.scan_due = None
        if self.scanner is None:
            return
        extra = []
        if laser_point is not None:
            from telegrasp.executor.perception.segment import Shape

            pose = np.eye(4)
            pose[:3, 3] = laser_point
            pose[2, 3] += 0.001
            extra.append(Shape("sphere", (0.004,), pose))
        try:
            self.scanner.scan(extra)
        except Exception:
            self.scan_failures += 1
            log.exception("scan failed (%d times); keeping the previous %d candidates",
                          self.scan_failures, len(self.scanner.candidates))

    # ----------------------------------------------------------------- markers

    def outside_xy(self, x_mm: float, y_mm: float) -> str | None:
        """``None`` when (x, y) mm lies inside the workspace's footprint, else where not."""
        lo, hi = self.config.workspace_min_mm, self.config.workspace_max_mm
        return outside_workspace((x_mm, y_mm, lo[2]), lo, hi)

    def object_markers(self) -> tuple[Marker, ...] | None:
        """Candidates nearest the gripper first: a reply too long for a datagram
        loses markers from the end of the list (PROTOCOL.md §4.1).

        Candidates whose centre lies outside the workspace are not reported
        (an ``[A,G]`` of one is refused ``WORKSPACE``); they stay obstacles
        for the planner.
        """
        if self.scanner is None:
            return None
        gc = self._grasp_centre() * 1000
        near = sorted(self.scanner.candidates,
                      key=lambda c: (c.x_mm - gc[0]) ** 2 + (c.y_mm - gc[1]) ** 2)
        markers = (self.marker(c.id, c.u, c.v, c.x_mm, c.y_mm) for c in near)
        return tuple(m for m in markers if m is not None)

    def marker(self, mid: int, u: int, v: int, x_mm: float, y_mm: float) -> Marker | None:
        """The marker of something at (x, y) mm seen at pixel (u, v); ``None`` when it
        lies outside the workspace's x/y or its pixel outside the stream frame.

        Positions are clamped to the protocol's +-9999 mm (PROTOCOL.md §4.1).
        """
        width, height = self._stream_size
        if self.outside_xy(x_mm, y_mm) is not None:
            return None
        if not (0 <= u < width and 0 <= v < height):
            return None
        return Marker(mid, u, v, max(-9999, min(9999, round(x_mm))),
                      max(-9999, min(9999, round(y_mm))))

    # ---------------------------------------------------------------- planning

    def plan_grasp(self, cand: Candidate, q0: NDArray[np.float64]
                   ) -> Generator[None, None, Plan]:
        """The planner's generator for a grasp of ``cand`` from joint vector ``q0``; every
        other candidate is an obstacle."""
        assert self.planner is not None and self.scanner is not None
        others = [c.model for c in self.scanner.candidates if c.id != cand.id]
        return self.planner.plan(cand.model, others, q0)

    def path_grasp_points(self, path: Sequence[NDArray[np.float64]]
                          ) -> list[NDArray[np.float64]]:
        """The grasp centre at each joint vector of ``path`` (the planning twin's FK), m."""
        t = self._twin
        assert t is not None
        points = []
        for q in path:
            t.set_q(q)
            points.append(t.grasp_pose()[0])
        return points

    def tallest_candidate(self) -> float:
        """Top of the tallest perceived object, m (0 without perception)."""
        if self.scanner is None:
            return 0.0
        return max((c.model.top for c in self.scanner.candidates), default=0.0)

    def close(self) -> None:
        """Close the planning twin (idempotent)."""
        if self._twin is not None:
            self._twin.close()
            self._twin = None
