"""The commander process's configuration: one model, one section per part."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator
from telegrasp.commander.decoding.config import DecoderConfig
from telegrasp.commander.eeg.config import EEGConfig
from telegrasp.commander.gui.config import GuiConfig, RecorderConfig
from telegrasp.commander.video.config import VideoReceiverConfig
from telegrasp.protocol.config import DEFAULT_PORT, NetworkConfig
from telegrasp.shared.config import parse_host_port


class CommanderConfig(BaseModel):
    """Settings of ``telegrasp commander`` (``[commander]`` in ``configs/commander.toml``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    executor: str = Field(
        f"127.0.0.1:{DEFAULT_PORT}", description="UDP HOST:PORT of the executor's command server."
    )
    network: NetworkConfig = Field(default_factory=NetworkConfig, description="Command link.")
    video: VideoReceiverConfig = Field(
        default_factory=VideoReceiverConfig,
        description="Video receiver (default: the executor host, port + 1).",
    )
    eeg: EEGConfig = Field(
        default_factory=EEGConfig, description="EEG source, filters, signal quality."
    )
    decoder: DecoderConfig = Field(default_factory=DecoderConfig, description="SSVEP decoder.")
    gui: GuiConfig = Field(default_factory=GuiConfig, description="Augmented GUI and stimulus.")
    recorder: RecorderConfig = Field(default_factory=RecorderConfig, description="GUI recording.")

    @field_validator("executor")
    @classmethod
    def _check_executor(cls, value: str) -> str:
        parse_host_port(value)
        return value
