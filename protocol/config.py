"""Network settings shared by both ends of the command link."""

from __future__ import annotations

import os
import secrets
import stat
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, model_validator

KEY_ENV = "TELEGRASP_KEY"

#: The executor's default UDP command port; video is served on the next port.
DEFAULT_PORT = 47800

#: A key must hold at least this many different byte values (and as many bytes).
MIN_DISTINCT_KEY_BYTES = 16

#: How to set a key, for error messages.
KEY_HOWTO = (
    "create one with `umask 077; openssl rand -base64 32 > FILE` (or chmod 600 FILE) and "
    f"pass --key-file FILE, set network.key_file, or set {KEY_ENV}, on both hosts"
)


def generate_key() -> bytes:
    """A fresh random key that passes :meth:`NetworkConfig.load_key`'s rules.

    256 bits of URL-safe base64 (printable ASCII, so it also travels in an
    environment variable); drawn again in the (astronomically rare) case of
    fewer than :data:`MIN_DISTINCT_KEY_BYTES` distinct characters.
    """
    while True:
        key = secrets.token_urlsafe(32).encode("ascii")
        if len(set(key)) >= MIN_DISTINCT_KEY_BYTES:
            return key


def _distinct_bytes(key: bytes) -> tuple[int, int, str]:
    """Different byte values in ``key``, how many it needs, and what was counted.

    A key of 32 or more hex digits is judged by the bytes it encodes: its text
    has at most 16 different digits however random it is.  Random bytes repeat
    by chance (16 random bytes hold about 15.5 different values), so a hex key
    needs half its bytes different, and at most 16: ``openssl rand -hex 16``
    always passes and ``0101...`` never does.  The text stays the HMAC key.
    """
    if len(key) >= 2 * MIN_DISTINCT_KEY_BYTES and len(key) % 2 == 0:
        try:
            raw = bytes.fromhex(key.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
        else:
            need = min(MIN_DISTINCT_KEY_BYTES, len(raw) // 2)
            return len(set(raw)), need, "hex key decodes to what"
    return len(set(key)), MIN_DISTINCT_KEY_BYTES, "key"


class NetworkConfig(BaseModel):
    """Timing and security of the UDP command link (PROTOCOL.md §5-§7).

    The pre-shared key is never a command-line flag (it would show in ``ps``):
    it comes from ``key_file`` or the ``TELEGRASP_KEY`` environment variable.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    key_file: Path | None = Field(
        None,
        description="File holding the pre-shared HMAC-SHA256 key (at least 16 distinct "
        "bytes; surrounding whitespace ignored); readable by its owner only (mode 0600 or "
        "0400), like an ssh private key. Overrides TELEGRASP_KEY.",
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
        description="First retransmission timeout of an unacknowledged command, at least; "
        "longer when the round trip measured on the heartbeats asks for it (srtt + 4 rttvar, "
        "RFC 6298), s.",
    )
    retransmit_max_s: float = Field(
        0.2,
        gt=0,
        le=10,
        description="Largest retransmission timeout after back-off (x1.5 per try), or the "
        "first one when that is longer, s.",
    )
    command_deadline_s: float = Field(
        1.0, gt=0, le=60, description="Give up on a command not acknowledged within this time, s."
    )
    command_copies: int = Field(
        1,
        ge=1,
        le=4,
        description="Datagrams per transmission of a command, copy_gap_s apart: 2 across a "
        "lossy wide-area link, so one lost datagram or answer costs no retransmission "
        "timeout (the executor runs a command once however many copies arrive), count.",
    )
    copy_gap_s: float = Field(
        0.01, gt=0, le=0.5, description="Time between the copies of a command, s."
    )
    lost_after_s: float = Field(
        1.0, gt=0, le=60, description="Report the executor lost after no reply for this long, s."
    )
    max_sessions: int = Field(
        1024,
        ge=1,
        le=1_000_000,
        description="Sender sessions the executor keeps in full (LRU); with a key, 16 times as "
        "many more keep their sequence high-water marks, and beyond that new sessions are "
        "refused (TOO_MANY_SESSIONS) so no old command can be replayed, count.",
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
            When the key file cannot be read or group/other may access it, or
            the key has fewer than 16 distinct bytes; the message is one line
            that says what to do.
        """
        if self.key_file is not None:
            path = self.key_file
            source = f"network.key_file {path}"
            try:
                mode = stat.S_IMODE(path.stat().st_mode)
                key = path.read_bytes().strip()
            except OSError as exc:
                raise ValueError(f"{source}: {exc.strerror}") from None
            if os.name == "posix" and mode & 0o077:
                # as ssh does with a private key: whoever can read it can move the robot
                raise ValueError(
                    f"{source}: permissions {mode:04o} let group/other access the key; "
                    f"run chmod 600 {path}"
                )
        elif os.environ.get(KEY_ENV):
            key = os.environ[KEY_ENV].strip().encode()
            source = KEY_ENV
        else:
            return None
        if len(key) < MIN_DISTINCT_KEY_BYTES:
            raise ValueError(
                f"{source}: key is {len(key)} bytes; at least {MIN_DISTINCT_KEY_BYTES} are "
                f"required ({KEY_HOWTO})"
            )
        distinct, need, what = _distinct_bytes(key)
        if distinct < need:
            # a placeholder or a pattern ("aaaa...", "0101..."), not a secret
            raise ValueError(
                f"{source}: {what} has only {distinct} distinct bytes; at least "
                f"{need} are required ({KEY_HOWTO})"
            )
        return key
