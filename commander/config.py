"""The commander process's configuration: one model, one section per part."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator
from telegrasp.commander.decoding.config import DecoderConfig
from telegrasp.commander.eeg.config import EEGConfig
from telegrasp.commander.gui.config import GuiConfig, RecorderConfig
from telegrasp.commander.video.config import VideoReceiverConfig
from telegrasp.protocol.config import DEFAULT_PORT, NetworkConfig
from telegrasp.shared.config import parse_host_port


class LoopSettings(BaseModel):
    """How the live session runs (``[commander.loop]``): its mode and when a link is lost.

    The session sleeps until its next input (EEG samples, a reply, an onset
    frame) or its next deadline; it has no polling period.  ``watch_s`` only
    bounds that sleep for what announces nothing (the display window being
    closed, the video receiver's frames).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["substep", "select"] = Field(
        "substep", description="substep: the substeps of Kim et al. 2023; select: object "
        "selection (Reichert et al. 2015), the executor grasps and places on its own.")
    eeg_stale_s: float = Field(
        1.0, gt=0, description="No EEG samples for this long is a lost EEG link, s.")
    video_lost_s: float = Field(
        1.0, gt=0, description="No fresh video frame for this long is a lost video link, s.")
    watch_s: float = Field(
        0.1, gt=0, description="Longest sleep without an input or a deadline, s: the display "
        "and the video receiver are looked at on every wake.")


class MarkerSettings(BaseModel):
    """The LSL marker stream (``[commander.markers]``, :mod:`telegrasp.commander.markers`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(
        True, description="Publish the session's markers (the same texts and times as the "
        "recording's markers and commands streams) as the LSL stream telegrasp-markers, "
        "with the screen layout in its description, for LabRecorder, eye trackers and "
        "rehearsal rigs; false: no LSL stream (the recording is unchanged).")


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
    loop: LoopSettings = Field(default_factory=LoopSettings, description="The live session.")
    markers: MarkerSettings = Field(default_factory=MarkerSettings,
                                    description="The LSL marker stream.")

    @field_validator("executor")
    @classmethod
    def _check_executor(cls, value: str) -> str:
        parse_host_port(value)
        return value


#: The first lines of the generated ``configs/commander.toml``
#: (:mod:`telegrasp.shared.config_example`).
EXAMPLE_TITLE = (
    "telegrasp commander settings: every key there is, commented out with its default, so "
    "this file changes nothing until a line is uncommented. Precedence: defaults < this "
    "file (or --config FILE) < TELEGRASP_COMMANDER__SECTION__KEY environment variables < "
    "command-line flags. Generated from telegrasp.commander.config.CommanderConfig: python "
    "-m telegrasp.shared.config_example telegrasp.commander.config:CommanderConfig "
    "commander > configs/commander.toml")
#: Settings the example leaves to another file.
EXAMPLE_SKIP = {"gui.blocks": "the block layout (place, size, frequency and phase of each "
                "block) is in configs/blocks.toml."}
