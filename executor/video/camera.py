"""The executor's fixed camera: PyBullet renders, the stream gets (H, W, 3) uint8 RGB.

Rendering uses PyBullet's EGL plugin (``ER_BULLET_HARDWARE_OPENGL``; Mesa's
llvmpipe software rasteriser where there is no GPU).  Two rules, both learnt
the hard way:

- load the plugin right after connecting and before any body is created, or
  the bodies created earlier are missing from the images (:func:`load_egl`);
- render on the thread that loaded the plugin: its EGL context belongs to that
  thread, and ``getCameraImage`` from any other thread crashes the process
  (segmentation fault).  So the simulation must connect, load EGL and step on
  its physics thread, and the camera renders there (``add_periodic``).

The render's cost comes out of the physics thread's budget, and PyBullet keeps
the GIL through it.  Measured on 2 cores with the robot scene
(``telegrasp bench video``, ``render_compare_ms``): 640 x 480 takes 30-60 ms,
320 x 240 about 20 ms (160 x 120 no less: that is PyBullet's fixed cost per
image), so the default renders 320 x 240 and scales to the 640 x 480 stream
with ``cv2.resize`` (bilinear, well under 1 ms).  At 640 x 480 the physics
fell to 0.89 of real time and the latency p50 rose from 28 to 46 ms.
"""

from __future__ import annotations

import importlib.util
import logging

import cv2
import numpy as np
import pybullet as p
from telegrasp.executor.video.config import CameraConfig

log = logging.getLogger(__name__)


def load_egl(client_id: int) -> int | None:
    """Load the EGL renderer plugin into a PyBullet client; returns its id or None.

    Call right after ``pybullet.connect`` and before creating any body.  When
    the plugin cannot be loaded (no EGL), a warning says so and rendering falls
    back to PyBullet's TinyRenderer.
    """
    spec = importlib.util.find_spec("eglRenderer")
    plugin = -1
    if spec is not None and spec.origin is not None:
        plugin = p.loadPlugin(spec.origin, "_eglRendererPlugin", physicsClientId=client_id)
    else:
        plugin = p.loadPlugin("eglRendererPlugin", physicsClientId=client_id)
    if plugin < 0:
        log.warning("PyBullet EGL renderer plugin unavailable; the camera uses TinyRenderer")
        return None
    return plugin


class Camera:
    """A fixed camera on a PyBullet client.

    Parameters
    ----------
    client_id : int
        The PyBullet physics client to render (EGL plugin already loaded, see
        :func:`load_egl`).
    config : CameraConfig
        Pose, field of view and render resolution.
    out_size : (int, int)
        (width, height) of the images :meth:`render` returns, pixels.
    """

    def __init__(
        self, client_id: int, config: CameraConfig, out_size: tuple[int, int] = (640, 480)
    ) -> None:
        if not p.isConnected(physicsClientId=client_id):
            raise ValueError(f"PyBullet client {client_id} is not connected")
        self.client_id = client_id
        self.config = config
        self.out_size = out_size
        w, h = config.render_width, config.render_height
        # Fixed pose: the matrices are computed once, not per frame.
        self._view = p.computeViewMatrix(
            list(config.eye), list(config.target), list(config.up), physicsClientId=client_id
        )
        self._proj = p.computeProjectionMatrixFOV(
            config.fov_deg, w / h, config.near_m, config.far_m, physicsClientId=client_id
        )
        self._renderer = p.ER_BULLET_HARDWARE_OPENGL if config.egl else p.ER_TINY_RENDERER

    def render(self) -> np.ndarray:
        """Render one image.

        Returns
        -------
        np.ndarray
            (out_height, out_width, 3) uint8 RGB.
        """
        w, h = self.config.render_width, self.config.render_height
        _, _, rgba, _, _ = p.getCameraImage(
            w,
            h,
            self._view,
            self._proj,
            shadow=int(self.config.shadows),
            renderer=self._renderer,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client_id,
        )
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)
        rgb = cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB)
        if (w, h) != self.out_size:
            rgb = cv2.resize(rgb, self.out_size, interpolation=cv2.INTER_LINEAR)
        return rgb
