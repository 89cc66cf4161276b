"""Settings of the augmented GUI: canvas, refresh rate, blocks, recorder.

The block layout lives in ``configs/blocks.toml`` (table ``[blocks]``), read by
:func:`load_block_layout`; the defaults below are the same layout, so a missing
file changes nothing.  Positions are given on a 1920 x 1080 reference canvas
and scaled to the configured canvas (x by width, y by height, radii by the
smaller of the two factors).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from telegrasp.commander.fsm import N_BLOCKS, ScreenAxes

Side = Literal["up", "down", "left", "right"]


class BlockSpec(BaseModel):
    """One circular flickering block."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    x: float = Field(description="Centre x on the reference canvas, px (0 = left edge).")
    y: float = Field(description="Centre y on the reference canvas, px (0 = top edge).")
    radius: float = Field(75.0, gt=0, description="Disc radius on the reference canvas, px.")
    freq_hz: float = Field(gt=0, le=60, description="Flicker frequency, Hz.")
    phase_deg: float = Field(
        0.0, ge=-360, le=360, description="Flicker phase at trial onset, degrees."
    )
    symbol_side: Side = Field(
        "up", description="Side of the disc on which its command symbol is drawn."
    )


def _default_blocks() -> list[BlockSpec]:
    # The diamond of four (1 top, 2 left, 3 right, 4 bottom) around the
    # clockwise force arrow, plus the upper-right (descend / next / release)
    # and upper-left (previous) blocks: see commander/fsm.py.
    return [
        BlockSpec(x=960, y=250, freq_hz=5.0, symbol_side="up"),
        BlockSpec(x=670, y=540, freq_hz=6.0, symbol_side="left"),
        BlockSpec(x=1250, y=540, freq_hz=7.0, symbol_side="right"),
        BlockSpec(x=960, y=830, freq_hz=8.0, symbol_side="down"),
        BlockSpec(x=1660, y=200, freq_hz=9.0, symbol_side="down"),
        BlockSpec(x=260, y=200, freq_hz=11.0, symbol_side="down"),
    ]


class BlockLayout(BaseModel):
    """Place, size and frequency of the six blocks; the same in every substep."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    reference_width: int = Field(1920, gt=0, description="Width of the reference canvas, px.")
    reference_height: int = Field(1080, gt=0, description="Height of the reference canvas, px.")
    symbol_size: float = Field(
        130.0, gt=0, description="Size of a command symbol beside a block, reference px."
    )
    indicator: tuple[float, float, float, float] = Field(
        (1560.0, 870.0, 330.0, 180.0),
        description="Lower-right substep indicator as (x, y, width, height), reference px.",
    )
    block: list[BlockSpec] = Field(
        default_factory=_default_blocks,
        description="The blocks in screen-number order (block 1 first).",
    )

    @field_validator("block")
    @classmethod
    def _check_blocks(cls, blocks: list[BlockSpec]) -> list[BlockSpec]:
        if len(blocks) != N_BLOCKS:
            raise ValueError(
                f"the substep table needs exactly {N_BLOCKS} blocks, got {len(blocks)}"
            )
        freqs = [b.freq_hz for b in blocks]
        if len(set(freqs)) != len(freqs):
            raise ValueError(f"block frequencies must differ, got {freqs}")
        for i, a in enumerate(blocks):
            for j in range(i + 1, len(blocks)):
                b = blocks[j]
                if ((a.x - b.x) ** 2 + (a.y - b.y) ** 2) ** 0.5 < a.radius + b.radius:
                    raise ValueError(f"blocks {i + 1} and {j + 1} overlap")
        return blocks

    @model_validator(mode="after")
    def _inside(self) -> BlockLayout:
        for i, b in enumerate(self.block, 1):
            if not (b.radius <= b.x <= self.reference_width - b.radius
                    and b.radius <= b.y <= self.reference_height - b.radius):
                raise ValueError(
                    f"block {i} at ({b.x}, {b.y}) r={b.radius} leaves the "
                    f"{self.reference_width}x{self.reference_height} canvas"
                )
        return self


class GuiConfig(BaseModel):
    """The compositor and presentation settings (``[commander.gui]``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    width: int = Field(1920, ge=160, le=7680, description="Canvas width, px.")
    height: int = Field(1080, ge=90, le=4320, description="Canvas height, px.")
    refresh_hz: float = Field(
        64.0, ge=30, le=360, description="Display refresh rate, Hz (the paper used 64 Hz)."
    )
    video_alpha: float = Field(
        0.8,
        ge=0,
        le=1,
        description="Opacity of the video under the stimulus layer (0 hides it, 1 is opaque). "
        "Blocks are always opaque.",
    )
    video_fit: Literal["letterbox", "stretch"] = Field(
        "letterbox", description="Scale the video keeping its aspect ratio, or fill the canvas."
    )
    display_gamma: float = Field(
        1.0,
        ge=1.0,
        le=3.0,
        description="Monitor gamma used to turn block luminance into pixel values "
        "(value = 255 * L^(1/gamma)); 1.0 writes luminance linearly.",
    )
    measure_fraction: float = Field(
        0.5,
        gt=0,
        le=1.0,
        description="Half-side of the square at each block's centre whose mean pixel value "
        "is logged as its luminance, as a fraction of the radius.",
    )
    screen_right: str = Field(
        "+y",
        description="Table axis and sign of a move the executor's camera shows going right "
        "(+x, -x, +y or -y); the default matches the executor's default camera.",
    )
    screen_up: str = Field(
        "-x",
        description="Table axis and sign of a move the camera shows going up the screen, "
        "i.e. away from the camera (+x, -x, +y or -y).",
    )
    raise_priority: bool = Field(
        True,
        description="Run the display thread at real-time priority (SCHED_FIFO, else a "
        "negative nice value) where the system allows it (CAP_SYS_NICE or an rtprio limit), "
        "so a loaded machine misses fewer flips; the log says what it got.",
    )
    blocks: BlockLayout = Field(default_factory=BlockLayout, description="The block layout.")

    def screen_axes(self) -> ScreenAxes:
        """The screen-to-table mapping the block table is built for."""
        return ScreenAxes.parse(self.screen_right, self.screen_up)

    @model_validator(mode="after")
    def _nyquist(self) -> GuiConfig:
        self.screen_axes()  # raises ValueError naming a bad or repeated direction
        for i, b in enumerate(self.blocks.block, 1):
            if b.freq_hz >= self.refresh_hz / 2:
                raise ValueError(
                    f"block {i} flickers at {b.freq_hz} Hz, not below half the "
                    f"{self.refresh_hz} Hz refresh rate"
                )
        return self


class RecorderConfig(BaseModel):
    """How ``gui-record`` and the recorder presenter encode presented frames."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    codec: Literal["libx264", "libx264rgb", "ffv1"] = Field(
        "libx264",
        description="libx264: compact (x264, YUV 4:2:0 at crf, about 14 MB a minute at "
        "640x360, the blocks' flicker as on screen within 0.0001 Hz and 0.1 degrees); "
        "libx264rgb: lossless x264 in RGB with qp 0 (about 140 MB a minute at 640x360, 6 ms a "
        "960x540 frame on one core); ffv1: lossless FFV1 (archival, about 32 ms a 960x540 "
        "frame: too slow for a live 64 Hz display on one thread).",
    )
    crf: int = Field(23, ge=0, le=51, description="libx264: the constant rate factor (lower "
                     "is better and bigger; 23 is x264's default).")
    enabled: bool = Field(True, description="With --record: write the GUI video (false: "
                          "only its frame log, which has every frame's flip time and "
                          "luminance).")
    threads: int = Field(1, ge=1, le=16, description="Encoder threads.")
    queue_frames: int = Field(
        32, ge=1, le=4096,
        description="Frames buffered between presentation and encoder (6 MB each at 1080p)."
    )


#: What ``--record-gui`` takes: the GUI video's kind.
RECORD_GUI = ("compact", "lossless", "off")


def recorder_settings(record_gui: str | None) -> dict[str, Any]:
    """``[commander.recorder]`` overrides for ``--record-gui compact|lossless|off`` (none for
    None: the configured recorder)."""
    if record_gui is None:
        return {}
    if record_gui not in RECORD_GUI:
        raise ValueError(f"record_gui {record_gui!r} is not one of {', '.join(RECORD_GUI)}")
    if record_gui == "off":
        return {"enabled": False}
    return {"enabled": True,
            "codec": {"compact": "libx264", "lossless": "libx264rgb"}[record_gui]}


def default_blocks_path() -> Path:
    """``configs/blocks.toml`` of the checkout (or ``$TELEGRASP_CONFIG_DIR``)."""
    from telegrasp.shared.config import default_config_dir

    return default_config_dir() / "blocks.toml"


def load_block_layout(path: Path | None = None) -> BlockLayout:
    """Read the ``[blocks]`` table of ``configs/blocks.toml`` (or ``path``).

    Raises
    ------
    telegrasp.shared.config.ConfigError
        When the file is not valid TOML or a value is not allowed.
    """
    from telegrasp.shared.config import load_config

    return load_config(BlockLayout, "blocks", path=path or default_blocks_path(), environ={})
