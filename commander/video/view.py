"""Watching an executor's stream without the GUI (``telegrasp video-view``).

A :class:`~telegrasp.commander.video.receiver.VideoReceiver` (a viewer, with
the key when there is one) decodes the stream; its statistics are handed out
as one dict every few seconds, and a :class:`~telegrasp.commander.video.relay.TsRelay`
may re-serve the received bytes to standard tools.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from typing import Any, Callable

from telegrasp.commander.video.config import VideoReceiverConfig
from telegrasp.commander.video.receiver import VideoReceiver
from telegrasp.commander.video.relay import TsRelay
from telegrasp.protocol.video_auth import Role

log = logging.getLogger(__name__)


def accept_ctrl_c() -> None:
    """Make Ctrl-C (SIGINT) stop this process even when it was started with SIGINT ignored
    or blocked, both of which a child inherits (a background job of a script ignores it):
    ``watch`` runs until Ctrl-C, so it must hear it.  Main thread only; logged when
    something had to change."""
    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        log.debug("SIGINT was ignored when this process started: Ctrl-C stops it now")
    if signal.SIGINT in signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT}):
        log.debug("SIGINT was blocked when this process started: Ctrl-C stops it now")


def watch(cfg: VideoReceiverConfig, key: bytes | None, relay: TsRelay | None, seconds: float,
          every: float, emit: Callable[[dict[str, Any]], None]) -> None:
    """Receive for ``seconds`` (0: until Ctrl-C), calling ``emit(stats)`` every ``every`` s
    and once more, with the last figures, when Ctrl-C ends it.

    ``relay`` (not started yet) gets every byte received and is started here;
    the receiver and the relay are closed on the way out.
    """
    accept_ctrl_c()
    rx = VideoReceiver(cfg, key=key, role=Role.VIEWER)
    if relay is not None:
        rx.add_stream_listener(relay.feeder())
        relay.start()
    rx.start()
    end = time.monotonic() + seconds if seconds else float("inf")
    try:
        while time.monotonic() < end:
            time.sleep(min(every, max(0.0, end - time.monotonic())))
            emit(rx.stats().as_dict())
    except KeyboardInterrupt:
        emit(rx.stats().as_dict())  # what was received, however soon it was stopped
    finally:
        rx.close()
        if relay is not None:
            relay.close()
