"""A measuring viewer for ``telegrasp bench video``: a receiver in its own process.

Runs a :class:`~telegrasp.commander.video.receiver.VideoReceiver` and records, per shown
frame, its stamp, capture and decode times and a small grey thumbnail (so the
benchmark can check each shown frame against what the executor encoded).
It answers commands on a multiprocessing connection: ``status``, ``join``
(time a second viewer joining mid-stream) and ``stop``.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import cv2
import numpy as np
from telegrasp.commander.video.config import VideoReceiverConfig
from telegrasp.commander.video.receiver import DecodedFrame, VideoReceiver
from telegrasp.shared.logs import setup_logging

THUMB = (32, 24)


def thumbnail(rgb: np.ndarray) -> bytes:
    """(24, 32) uint8 grey thumbnail bytes of an (H, W, 3) RGB frame (area average)."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    return cv2.resize(grey, THUMB, interpolation=cv2.INTER_AREA).tobytes()


def _join_once(host: str, port: int, timeout: float) -> dict[str, Any]:
    first: list[tuple[float, bool, float]] = []
    done = threading.Event()

    def on_frame(frame: DecodedFrame) -> None:
        if not first:
            first.append((time.monotonic(), frame.key, frame.latency_s))
            done.set()

    rx = VideoReceiver(VideoReceiverConfig(), (host, port))
    rx.add_listener(on_frame)
    t0 = time.monotonic()
    rx.start()
    done.wait(timeout)
    rx.close()
    stats = rx.stats()
    if not first:
        return {"join_ms": None, "key": None, "age_ms": None, "frames_decoded_to_catch_up": None}
    return {
        "join_ms": (first[0][0] - t0) * 1e3,
        "key": first[0][1],
        "age_ms": first[0][2] * 1e3,  # capture-to-shown latency of that first frame
        "frames_decoded_to_catch_up": stats.dropped + 1,
    }


def run(conn: Any, host: str, port: int, log_level: int = logging.WARNING) -> None:
    """Process entry point (multiprocessing, spawn)."""
    setup_logging(log_level, prefix="commander")
    records: list[tuple[Any, ...]] = []
    lock = threading.Lock()

    def on_frame(frame: DecodedFrame) -> None:
        thumb = thumbnail(frame.rgb)
        with lock:
            records.append(
                (
                    frame.stream_id,
                    frame.seq,
                    frame.capture_time,
                    frame.receive_time,
                    frame.decode_s,
                    frame.key,
                    thumb,
                )
            )

    rx = VideoReceiver(VideoReceiverConfig(), (host, port))
    rx.add_listener(on_frame)
    rx.start()
    conn.send(("ready",))
    log = logging.getLogger(__name__)
    try:
        while True:
            msg = conn.recv()
            cmd, *args = msg if isinstance(msg, tuple) else (msg,)
            if cmd == "status":
                with lock:
                    n = len(records)
                    last = records[-1][:2] if records else None
                conn.send(("status", n, last, rx.stats().as_dict()))
            elif cmd == "join":
                log.info("join: starting a second receiver")
                result = _join_once(host, port, float(args[0]))
                log.info("join: %s", result)
                conn.send(("join", result))
            elif cmd == "stop":
                break
    finally:
        rx.close()
    with lock:
        conn.send(("done", records, rx.stats().as_dict()))
