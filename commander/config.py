"""The commander process's configuration (one model, sections per part)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator

from protocol.config import DEFAULT_PORT, NetworkConfig
from shared.config import parse_host_port


class CommanderConfig(BaseModel):
    """Settings of ``telegrasp commander``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    executor: str = Field(
        f"127.0.0.1:{DEFAULT_PORT}", description="UDP HOST:PORT of the executor's command server."
    )
    network: NetworkConfig = Field(default_factory=NetworkConfig, description="Command link.")

    @field_validator("executor")
    @classmethod
    def _check_executor(cls, value: str) -> str:
        parse_host_port(value)
        return value
