"""Settings of the commander's video receiver (DESIGN.md §2)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from telegrasp.shared.config import parse_host_port


def _strip_tcp(url: str) -> str:
    return url[len("tcp://") :] if url.startswith("tcp://") else url


class VideoReceiverConfig(BaseModel):
    """Where the executor's MPEG-TS stream is and how to treat its absence."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    url: str | None = Field(
        None,
        description="The executor's stream as tcp://HOST:PORT or HOST:PORT; None means the "
        "executor's command HOST with the command port + 1.",
    )
    stale_after_s: float = Field(
        0.2,
        gt=0,
        le=60,
        description="Mark the video stale when no new frame came for this long, s.",
    )
    reconnect_s: float = Field(0.1, gt=0, le=60, description="Wait between connection attempts, s.")
    reconnect_max_s: float = Field(
        2.0,
        gt=0,
        le=600,
        description="Longest wait before reconnecting after connections that ended without "
        "a frame (the wait doubles from reconnect_s after each; a server that accepts and "
        "hangs up at once, e.g. one with all its viewer places taken), s.",
    )
    connect_timeout_s: float = Field(
        1.0, gt=0, le=60, description="Give up one connection attempt after this long, s."
    )
    hello_timeout_s: float = Field(
        2.0,
        gt=0,
        le=60,
        description="With a key: give up a connection whose video hello (PROTOCOL.md §10) "
        "has not completed within this long, s.",
    )
    silence_reconnect_s: float = Field(
        2.0,
        gt=0,
        le=600,
        description="Reconnect when a connection delivered no bytes for this long (catches "
        "half-open connections to a vanished host), s.",
    )
    retry_log_every_s: float = Field(
        5.0,
        gt=0,
        le=3600,
        description="While reconnecting, log that it keeps trying this often, s.",
    )
    latency_window: int = Field(
        1000, ge=10, le=1_000_000, description="Frames kept for the latency percentiles, count."
    )
    recv_bytes: int = Field(
        65536, ge=188, le=16 << 20, description="Largest read from the socket at once, bytes."
    )

    @field_validator("url")
    @classmethod
    def _check_url(cls, value: str | None) -> str | None:
        if value is not None:
            if "://" in value and not value.startswith("tcp://"):
                raise ValueError(f"{value!r}: only tcp://HOST:PORT streams are read")
            parse_host_port(_strip_tcp(value))
        return value

    @model_validator(mode="after")
    def _check(self) -> VideoReceiverConfig:
        if self.silence_reconnect_s <= self.stale_after_s:
            raise ValueError("silence_reconnect_s must exceed stale_after_s")
        return self

    def resolve(self, executor: str) -> tuple[str, int]:
        """(host, port) of the stream, given the executor's command ``HOST:PORT``."""
        if self.url is not None:
            return parse_host_port(_strip_tcp(self.url))
        host, port = parse_host_port(executor)
        if port >= 65535:
            raise ValueError(f"command port {port} has no next port for video; set video url")
        return host, port + 1
