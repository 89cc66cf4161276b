"""The commander's video receiver: MPEG-TS over TCP → HEVC decoder → newest good frame."""

from commander.video.config import VideoReceiverConfig

__all__ = ["VideoReceiverConfig"]
