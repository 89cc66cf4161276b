"""The executor process's configuration: one model, one section per part."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.video.config import CameraConfig, VideoConfig
from telegrasp.protocol.config import DEFAULT_PORT, NetworkConfig
from telegrasp.shared.config import parse_host_port


class ExecutorConfig(BaseModel):
    """Settings of ``telegrasp executor`` (section ``[executor]`` of ``configs/executor.toml``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    bind: str = Field(
        f"127.0.0.1:{DEFAULT_PORT}",
        description="UDP HOST:PORT of the command server. Loopback by default; another "
        "address (this one or the video server's) needs a key (network.key_file or "
        "TELEGRASP_KEY), or `telegrasp executor --insecure-no-key`.",
    )
    backend: str = Field(
        "pybullet", description="Robot backend (registry telegrasp.executor.robots)."
    )
    video_enabled: bool = Field(
        True, description="Serve the camera as HEVC over MPEG-TS/TCP (on/off)."
    )
    network: NetworkConfig = Field(default_factory=NetworkConfig, description="Command link.")
    robot: RobotConfig = Field(
        default_factory=RobotConfig, description="Simulated robot and scene."
    )
    video: VideoConfig = Field(default_factory=VideoConfig, description="Video encoder and server.")
    camera: CameraConfig = Field(default_factory=CameraConfig, description="Scene camera.")

    @field_validator("bind")
    @classmethod
    def _check_bind(cls, value: str) -> str:
        parse_host_port(value)
        return value
