"""The executor process's configuration (one model, sections per part)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator

from protocol.config import DEFAULT_PORT, NetworkConfig
from shared.config import parse_host_port


def _host_port(value: str) -> str:
    parse_host_port(value)
    return value


class ExecutorConfig(BaseModel):
    """Settings of ``telegrasp executor``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    bind: str = Field(
        f"127.0.0.1:{DEFAULT_PORT}",
        description="UDP HOST:PORT the command server listens on (loopback unless a key is set).",
    )
    robot: str = Field(
        "pybullet", description="Robot backend name (registry in executor.robots)."
    )
    network: NetworkConfig = Field(default_factory=NetworkConfig, description="Command link.")

    _check_bind = field_validator("bind")(_host_port)
