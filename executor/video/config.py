"""Settings of the executor's camera and video stream (DESIGN.md §2).

Two frozen pydantic models: :class:`CameraConfig` (where the camera looks and
at what resolution PyBullet renders) and :class:`VideoConfig` (the HEVC
encoder, the MPEG-TS/TCP server and the optional RTSP push).  The process
configuration embeds them; constructors take them, never globals.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from telegrasp.shared.config import parse_host_port

#: The x265 options that keep the encoder at one frame in, one frame out
#: (DESIGN.md §2): no B-frames, no look-ahead, closed GOPs with headers repeated
#: on every keyframe so a viewer can start at any of them.
X265_LOW_LATENCY = (
    "keyint={keyint}:min-keyint={keyint}:scenecut=0:bframes=0:rc-lookahead=0:"
    "frame-threads=1:open-gop=0:repeat-headers=1"
)


class CameraConfig(BaseModel):
    """A fixed PyBullet camera looking at the work table.

    The frame is the robot scene's (origin at the table centre on its surface,
    x away from the arm base, z up).  The default pose looks from in front of
    and to the right of the arm, above the table, down at the workspace
    centre, so the table, the objects, the boxes, the gripper (20 cm above the
    table at the start, 42 cm at the top of the workspace) and its laser dot
    are all in view.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    eye: tuple[float, float, float] = Field(
        (0.68, -0.42, 0.60), description="Camera position in the world frame, m."
    )
    target: tuple[float, float, float] = Field(
        (-0.03, 0.0, 0.13), description="Point the camera looks at, world frame, m."
    )
    up: tuple[float, float, float] = Field(
        (0.0, 0.0, 1.0), description="Up direction of the image, world frame (unitless)."
    )
    fov_deg: float = Field(55.0, gt=5, lt=150, description="Vertical field of view, degrees.")
    near_m: float = Field(0.05, gt=0, description="Near clipping plane distance, m.")
    far_m: float = Field(6.0, gt=0, description="Far clipping plane distance, m.")
    render_width: int = Field(
        320,
        ge=16,
        le=3840,
        description="Width PyBullet renders at, pixels; the image is scaled to the stream size. "
        "320 x 240 was chosen by measurement (telegrasp bench video: about 21 ms against "
        "35-60 ms for 640 x 480 on 2 cores with the robot scene).",
    )
    render_height: int = Field(
        240, ge=16, le=2160, description="Height PyBullet renders at, pixels."
    )
    shadows: bool = Field(False, description="Render shadows (costs render time), on/off.")
    egl: bool = Field(
        True,
        description="Use the EGL hardware renderer plugin (Mesa llvmpipe without a GPU); "
        "off selects PyBullet's TinyRenderer, which is slower but needs no EGL.",
    )

    @model_validator(mode="after")
    def _check(self) -> CameraConfig:
        if self.far_m <= self.near_m:
            raise ValueError(f"far_m ({self.far_m}) must exceed near_m ({self.near_m})")
        if self.eye == self.target:
            raise ValueError("eye and target must differ")
        return self


class VideoConfig(BaseModel):
    """The executor's HEVC stream: encoder, MPEG-TS/TCP server, optional RTSP push."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    bind: str | None = Field(
        None,
        description="TCP HOST:PORT the MPEG-TS server listens on; None means the command "
        "port + 1 on the command server's host; an empty string disables the TCP server "
        "(RTSP push only).",
    )
    width: int = Field(640, ge=16, le=3840, description="Stream width, pixels (even).")
    height: int = Field(480, ge=16, le=2160, description="Stream height, pixels (even).")
    fps: float = Field(30.0, gt=0, le=120, description="Frame rate the camera renders at, Hz.")
    keyint: int = Field(
        30, ge=1, le=600, description="Frames between regular keyframes (IDR), count."
    )
    crf: float = Field(
        28.0,
        ge=0,
        le=51,
        description="x265 constant rate factor (quality; lower is better), unitless.",
    )
    keyframe_min_interval_s: float = Field(
        0.25,
        ge=0,
        le=10,
        description="Fewest seconds between two keyframes forced by joining viewers, s.",
    )
    encoder_process: bool = Field(
        True,
        description="Encode and serve in a child process (on/off); PyBullet holds the GIL "
        "through every render and physics step, which starves an encoder thread.",
    )
    render_process: bool = Field(
        True,
        description="Render the camera in the encoder process from the world's visual "
        "state (needs encoder_process); off: render on the physics thread.",
    )
    raise_priority: bool = Field(
        True,
        description="The encoder process (render, encode, serve) runs at nice -10, ahead "
        "of ordinary work and behind real-time threads (needs CAP_SYS_NICE or a nice "
        "limit; else it runs as before and the log says so), on/off.",
    )
    encode_when_idle: bool = Field(
        False,
        description="Encode even when no viewer and no RTSP push is connected (otherwise "
        "frames are skipped to spare the CPU for physics), on/off.",
    )
    gop_cache: bool = Field(
        True,
        description="Send a joining viewer the current GOP (last keyframe and the frames "
        "since) at once, so it shows the newest frame without waiting for a new keyframe "
        "(on/off).",
    )
    max_viewers: int = Field(
        32,
        ge=1,
        le=1024,
        description="Most simultaneous TCP viewers; with a key only authenticated ones count, "
        "and the commander's own receiver always gets a place (an ordinary viewer is dropped "
        "for it); more are refused, count.",
    )
    hello_timeout_s: float = Field(
        2.0,
        gt=0,
        le=60,
        description="With a key: a connection that has not authenticated (PROTOCOL.md §10) "
        "within this long is closed, s.",
    )
    max_pending: int = Field(
        64,
        ge=1,
        le=4096,
        description="With a key: most connections still in the hello; when they are all "
        "taken, a new one from another source takes the place of the newest connection of "
        "the source holding the most, so silent connections cannot lock viewers out, count.",
    )
    max_pending_per_source: int = Field(
        4,
        ge=1,
        le=4096,
        description="With a key: most connections still in the hello from one source address "
        "(IPv6: one /64); a new one beyond this is closed at once, so a flood from one "
        "address cannot push other clients' hellos (the commander's) out, count.",
    )
    viewer_queue_bytes: int = Field(
        1 << 20,
        ge=4096,
        description="A viewer whose unsent bytes exceed this is dropped, bytes.",
    )
    viewer_max_lag_s: float = Field(
        1.0,
        gt=0,
        le=60,
        description="A viewer whose oldest unsent frame is older than this is dropped, s.",
    )
    viewer_sndbuf_bytes: int = Field(
        256 * 1024,
        ge=4096,
        description="Kernel send buffer asked for each viewer socket (SO_SNDBUF); small, so a "
        "viewer that stops reading shows up in the queue limits quickly, bytes.",
    )
    rtsp_url: str | None = Field(
        None,
        description="Also publish the stream to this RTSP server (e.g. "
        "rtsp://mediamtx:8554/telegrasp), pushed over TCP; None disables it.",
    )
    rtsp_ffmpeg: str = Field(
        "ffmpeg",
        description="The ffmpeg executable that performs the RTSP push (name on PATH or path).",
    )
    rtsp_retry_s: float = Field(
        2.0, gt=0, le=300, description="Wait before reconnecting a failed RTSP push, s."
    )
    rtsp_timeout_s: float = Field(
        5.0,
        gt=0,
        le=300,
        description="ffmpeg gives up an RTSP connection whose server does not answer for this "
        "long (its -timeout option; bounds the connect and the RTSP handshake), s.",
    )
    rtsp_queue_frames: int = Field(
        30,
        ge=1,
        le=1000,
        description="Encoded frames the RTSP push may fall behind before it skips to the next "
        "keyframe, count.",
    )

    @field_validator("bind")
    @classmethod
    def _check_bind(cls, value: str | None) -> str | None:
        if value:
            parse_host_port(value)
        return value

    @field_validator("width", "height")
    @classmethod
    def _even(cls, value: int) -> int:
        if value % 2:
            raise ValueError(f"{value} is odd; 4:2:0 video needs even width and height")
        return value

    @field_validator("rtsp_url")
    @classmethod
    def _check_rtsp(cls, value: str | None) -> str | None:
        if value is not None and not value.startswith(("rtsp://", "rtsps://")):
            raise ValueError(f"{value!r} is not an rtsp:// or rtsps:// URL")
        return value

    def x265_params(self) -> str:
        """The ``x265-params`` string of DESIGN.md §2 with this config's keyint."""
        return X265_LOW_LATENCY.format(keyint=self.keyint)

    def resolve_bind(self, command_bind: str) -> tuple[str, int] | None:
        """Where the TCP server listens, given the command server's ``HOST:PORT``.

        Returns ``None`` when the TCP server is disabled (``bind == ""``).
        """
        if self.bind == "":
            return None
        if self.bind is not None:
            return parse_host_port(self.bind)
        host, port = parse_host_port(command_bind)
        if port == 0:  # an ephemeral command port has no "next" port
            return host, 0
        if port == 65535:
            raise ValueError("command port 65535 has no next port for video; set video.bind")
        return host, port + 1
