"""The commander's video receiver: MPEG-TS over TCP → HEVC decoder → newest good frame.

``VideoReceiver(config, address)`` with ``start()``, ``latest()``, ``stale``,
``await next_frame(after)``, ``stats()`` and ``close()``; frames are
:class:`DecodedFrame` values ((H, W, 3) uint8 RGB plus capture time, receive
time and sequence number).
"""

from telegrasp.commander.video.config import VideoReceiverConfig
from telegrasp.commander.video.receiver import DecodedFrame, ReceiverStats, VideoReceiver

__all__ = ["DecodedFrame", "ReceiverStats", "VideoReceiver", "VideoReceiverConfig"]
