"""A small stand-alone PyBullet scene and physics loop for developing and benchmarking video.

The real robot scene lives in ``telegrasp.executor.robot``; this one only has what the
camera must see (a table, objects, two boxes, a gripper stand-in that moves,
and its laser dot) and the same hook the robot's simulation offers:
``add_periodic(hz, fn)`` with ``fn(client_id, sim_time)`` called on the
physics thread.  The gripper stand-in circles 20 cm above the table so every
frame differs (a still image would make the encoder's job unrealistically easy).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

import pybullet as p
from telegrasp.executor.video.camera import load_egl

log = logging.getLogger(__name__)

TABLE_TOP_Z = 0.0
TABLE_CENTRE = (0.0, 0.0)
GRIPPER_HEIGHT = 0.20
TABLE_SIZE = (1.2, 0.9)
FLOOR_Z = -0.74


@dataclass
class _Periodic:
    period: float
    fn: Callable[[int, float], None]
    due: float


def _box(
    cid: int,
    half: tuple[float, float, float],
    pos: tuple[float, float, float],
    rgba: tuple[float, float, float, float],
    mass: float = 0.0,
) -> int:
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=cid)
    return p.createMultiBody(mass, col, vis, basePosition=pos, physicsClientId=cid)


class DevScene:
    """Connects a DIRECT PyBullet client with EGL and builds the development scene.

    The frame is the robot scene's (``configs/scenarios/default.toml``): origin
    at the table centre on its surface, x away from the arm base, z up, m.
    Construct it on the thread that will render: the EGL context belongs to
    the thread that loaded the plugin, and rendering from another thread crashes.
    """

    def __init__(self, egl: bool = True) -> None:
        self.client_id = p.connect(p.DIRECT)
        try:
            # Before any body is created, or those bodies are missing from EGL images.
            self.egl_plugin = load_egl(self.client_id) if egl else None
            self._build()
        except Exception:
            p.disconnect(self.client_id)
            raise

    def _build(self) -> None:
        cid = self.client_id
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        floor = p.createVisualShape(
            p.GEOM_BOX,
            halfExtents=[3, 3, 0.001],
            rgbaColor=[0.55, 0.57, 0.6, 1],
            physicsClientId=cid,
        )
        p.createMultiBody(0, plane, floor, basePosition=(0, 0, FLOOR_Z), physicsClientId=cid)
        hx, hy = TABLE_SIZE[0] / 2, TABLE_SIZE[1] / 2
        _box(cid, (hx, hy, 0.02), (0, 0, -0.02), (0.62, 0.45, 0.30, 1))
        leg_h = (-0.04 - FLOOR_Z) / 2
        for dx in (-hx + 0.04, hx - 0.04):
            for dy in (-hy + 0.04, hy - 0.04):
                _box(cid, (0.025, 0.025, leg_h), (dx, dy, FLOOR_Z + leg_h), (0.35, 0.25, 0.18, 1))
        # Objects: a cube, a "cup" (cylinder) and a ball, where the demo scenario has them.
        _box(cid, (0.025, 0.025, 0.025), (0.0, 0.0, 0.025), (0.85, 0.2, 0.2, 1))
        cup_c = p.createCollisionShape(
            p.GEOM_CYLINDER, radius=0.038, height=0.095, physicsClientId=cid
        )
        cup_v = p.createVisualShape(
            p.GEOM_CYLINDER,
            radius=0.038,
            length=0.095,
            rgbaColor=[0.95, 0.93, 0.85, 1],
            physicsClientId=cid,
        )
        p.createMultiBody(0, cup_c, cup_v, basePosition=(-0.1, -0.1, 0.0475), physicsClientId=cid)
        ball_c = p.createCollisionShape(p.GEOM_SPHERE, radius=0.037, physicsClientId=cid)
        ball_v = p.createVisualShape(
            p.GEOM_SPHERE, radius=0.037, rgbaColor=[0.8, 0.1, 0.1, 1], physicsClientId=cid
        )
        p.createMultiBody(0, ball_c, ball_v, basePosition=(0.0, 0.1, 0.037), physicsClientId=cid)
        # Three open boxes.
        for bx, by, colour in (
            (0.2, 0.2, (0.85, 0.75, 0.3, 1)),
            (0.2, -0.2, (0.3, 0.6, 0.85, 1)),
            (-0.1, 0.2, (0.4, 0.8, 0.4, 1)),
        ):
            _box(cid, (0.085, 0.085, 0.003), (bx, by, 0.003), colour)
            for sx, sy, ex, ey in (
                (0.082, 0, 0.003, 0.085),
                (-0.082, 0, 0.003, 0.085),
                (0, 0.082, 0.085, 0.003),
                (0, -0.082, 0.085, 0.003),
            ):
                _box(cid, (ex, ey, 0.03), (bx + sx, by + sy, 0.03), colour)
        # Gripper stand-in (kinematic, no collision) and its laser dot.
        g_vis = p.createVisualShape(
            p.GEOM_CYLINDER,
            radius=0.03,
            length=0.08,
            rgbaColor=[0.25, 0.25, 0.28, 1],
            physicsClientId=cid,
        )
        self.gripper = p.createMultiBody(
            0, -1, g_vis, basePosition=(0, 0, GRIPPER_HEIGHT), physicsClientId=cid
        )
        d_vis = p.createVisualShape(
            p.GEOM_SPHERE, radius=0.006, rgbaColor=[1, 0.05, 0.05, 1], physicsClientId=cid
        )
        self.dot = p.createMultiBody(0, -1, d_vis, basePosition=(0, 0, 0.001), physicsClientId=cid)

    def animate(self, sim_time: float) -> None:
        """Move the gripper stand-in on a slow circle and its laser dot beneath it."""
        x = 0.15 * math.cos(0.8 * sim_time)
        y = 0.15 * math.sin(0.8 * sim_time)
        cid = self.client_id
        p.resetBasePositionAndOrientation(
            self.gripper, (x, y, GRIPPER_HEIGHT), (0, 0, 0, 1), physicsClientId=cid
        )
        p.resetBasePositionAndOrientation(
            self.dot, (x, y, 0.001), (0, 0, 0, 1), physicsClientId=cid
        )

    def close(self) -> None:
        """Disconnect the client."""
        if p.isConnected(physicsClientId=self.client_id):
            p.disconnect(self.client_id)


@dataclass(frozen=True)
class PhysicsStats:
    """How well the physics loop kept real time."""

    steps: int
    sim_time: float
    wall_time: float
    max_lag_s: float

    @property
    def realtime_factor(self) -> float:
        """Simulated seconds per wall second (1.0 = real time)."""
        return self.sim_time / self.wall_time if self.wall_time > 0 else float("nan")


class DevSimulation:
    """Steps a :class:`DevScene` in real time on a physics thread, with periodic hooks.

    The scene is built on the physics thread itself (:meth:`start`), because
    the EGL context belongs to the thread that loaded the plugin.  Without
    :meth:`start`, call :meth:`build` and :meth:`step` from one thread (tests).

    Parameters
    ----------
    hz : float
        Physics rate, Hz.
    egl : bool
        Load the EGL renderer.
    """

    def __init__(self, hz: float = 240.0, egl: bool = True) -> None:
        self.egl = egl
        self.dt = 1.0 / hz
        self.scene: DevScene | None = None
        self._hooks: list[_Periodic] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.sim_time = 0.0
        self._steps = 0
        self._wall0 = 0.0
        self._max_lag = 0.0

    @property
    def client_id(self) -> int:
        """The PyBullet client (after :meth:`build`)."""
        if self.scene is None:
            raise RuntimeError("the scene is not built yet")
        return self.scene.client_id

    def build(self) -> None:
        """Connect and build the scene on the calling thread."""
        self.scene = DevScene(egl=self.egl)
        p.setTimeStep(self.dt, physicsClientId=self.scene.client_id)

    def add_periodic(self, hz: float, fn: Callable[[int, float], None]) -> None:
        """Call ``fn(client_id, sim_time)`` on the physics thread every ``1/hz`` s of sim time."""
        self._hooks.append(_Periodic(1.0 / hz, fn, self.sim_time))

    def step(self) -> None:
        """One physics step and the hooks that are due."""
        assert self.scene is not None
        self.scene.animate(self.sim_time)
        p.stepSimulation(physicsClientId=self.scene.client_id)
        self.sim_time += self.dt
        self._steps += 1
        for hook in self._hooks:
            if self.sim_time + 1e-9 >= hook.due:
                hook.due += hook.period
                if hook.due <= self.sim_time:  # fell behind: skip, do not burst
                    hook.due = self.sim_time + hook.period
                try:
                    hook.fn(self.scene.client_id, self.sim_time)
                except Exception:
                    log.exception("periodic hook %r failed", hook.fn)

    def start(self) -> None:
        """Build the scene on a new physics thread and run it in real time."""
        ready = threading.Event()
        failure: list[BaseException] = []
        self._thread = threading.Thread(
            target=self._run, args=(ready, failure), name="dev-physics", daemon=True
        )
        self._thread.start()
        ready.wait()
        if failure:
            self._thread.join()
            self._thread = None
            raise RuntimeError(f"cannot build the development scene: {failure[0]}")

    def _run(self, ready: threading.Event, failure: list[BaseException]) -> None:
        try:
            self.build()
        except Exception as exc:
            failure.append(exc)
            ready.set()
            return
        ready.set()
        try:
            self._wall0 = t0 = time.monotonic()
            sim0 = self.sim_time
            while not self._stop.is_set():
                self.step()
                ahead = (self.sim_time - sim0) - (time.monotonic() - t0)
                if ahead > 0:
                    self._stop.wait(ahead)
                else:
                    self._max_lag = max(self._max_lag, -ahead)
        finally:
            if self.scene is not None:
                self.scene.close()

    def stats(self) -> PhysicsStats:
        """Steps, sim and wall time so far, and the worst lag behind real time."""
        wall = time.monotonic() - self._wall0 if self._wall0 else 0.0
        return PhysicsStats(self._steps, self.sim_time, wall, self._max_lag)

    def close(self) -> None:
        """Stop the thread and disconnect."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        elif self.scene is not None:
            self.scene.close()
