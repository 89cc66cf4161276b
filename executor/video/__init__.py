"""The executor's camera and HEVC video stream (DESIGN.md §2).

Camera render (PyBullet EGL) → libx265 (PyAV, low-latency settings) →
MPEG-TS → TCP server for any number of viewers, optionally pushed to an RTSP
media server.  Every frame carries its capture time and sequence number in an
SEI stamp (:mod:`telegrasp.protocol.video_stamp`).
"""

from telegrasp.executor.video.config import CameraConfig, VideoConfig

__all__ = ["CameraConfig", "VideoConfig"]
