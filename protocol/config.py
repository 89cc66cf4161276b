"""Network settings shared by both ends of the command link."""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, model_validator

KEY_ENV = "TELEGRASP_KEY"

#: The executor's default UDP command port; video is served on the next port.
DEFAULT_PORT = 47800


class NetworkConfig(BaseModel):
    """Timing and security of the UDP command link (PROTOCOL.md §5-§7).

    The pre-shared key is never a command-line flag (it would show in ``ps``):
    it comes from ``key_file`` or the ``TELEGRASP_KEY`` environment variable.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    key_file: Path | None = Field(
        None,
        description="File holding the pre-shared HMAC-SHA256 key (at least 16 bytes; "
        "surrounding whitespace ignored). Overrides TELEGRASP_KEY.",
    )
    heartbeat_s: float = Field(0.2, gt=0, le=5, description="Commander heartbeat interval, s.")
    watchdog_s: float = Field(
        1.0,
        gt=0,
        le=60,
        description="Executor holds the robot when no valid datagram arrived for this long, s.",
    )
    retransmit_initial_s: float = Field(
        0.05,
        gt=0,
        le=5,
        description="First retransmission timeout of an unacknowledged command, s.",
    )
    retransmit_max_s: float = Field(
        0.2,
        gt=0,
        le=10,
        description="Largest retransmission timeout after back-off (x1.5 per try), s.",
    )
    command_deadline_s: float = Field(
        1.0, gt=0, le=60, description="Give up on a command not acknowledged within this time, s."
    )
    lost_after_s: float = Field(
        1.0, gt=0, le=60, description="Report the executor lost after no reply for this long, s."
    )
    max_sessions: int = Field(
        1024, ge=1, le=1_000_000, description="Sender sessions the executor remembers (LRU), count."
    )

    @model_validator(mode="after")
    def _check_order(self) -> NetworkConfig:
        if self.retransmit_max_s < self.retransmit_initial_s:
            raise ValueError("retransmit_max_s must be >= retransmit_initial_s")
        if self.watchdog_s <= self.heartbeat_s:
            raise ValueError("watchdog_s must exceed heartbeat_s, or live links trip the watchdog")
        return self

    def load_key(self) -> bytes | None:
        """The pre-shared key, or ``None`` when none is configured.

        Raises
        ------
        ValueError
            When the key file cannot be read or the key is shorter than 16 bytes.
        """
        if self.key_file is not None:
            try:
                key = self.key_file.read_bytes().strip()
            except OSError as exc:
                raise ValueError(f"network.key_file {self.key_file}: {exc.strerror}") from None
            source = f"network.key_file {self.key_file}"
        elif os.environ.get(KEY_ENV):
            key = os.environ[KEY_ENV].strip().encode()
            source = KEY_ENV
        else:
            return None
        if len(key) < 16:
            raise ValueError(f"{source}: key is {len(key)} bytes; at least 16 are required")
        return key
