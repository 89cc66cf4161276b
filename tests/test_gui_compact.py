"""The compact GUI recording shows the flicker the screen showed, at a fraction of the size."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from telegrasp.commander.gui.config import recorder_settings
from telegrasp.commander.gui.flicker import check_flicker
from telegrasp.commander.gui.framelog import FrameLogError, read_framelog
from telegrasp.commander.gui.videolog import framelog_from_video
from telegrasp.lab.cli import app
from typer.testing import CliRunner


def _record(tmp_path: Path, codec: str) -> tuple[Path, Path]:
    out = tmp_path / codec / "gui.mkv"
    r = CliRunner().invoke(app, ["gui-record", "--seconds", "4", "--refresh", "64", "--out",
                                 str(out), "--width", "320", "--height", "180", "--trial-s", "1",
                                 "--no-live", "--codec", codec])
    assert r.exit_code == 0, r.output
    return out, out.with_name("gui.framelog.csv")


def test_the_compact_recording_keeps_every_blocks_frequency_and_phase(tmp_path: Path) -> None:
    compact, log_path = _record(tmp_path, "libx264")
    lossless, lossless_log = _record(tmp_path, "libx264rgb")
    log = read_framelog(log_path)
    screen = check_flicker(log)
    pixels = check_flicker(framelog_from_video(compact, log))
    assert pixels.n_frames == screen.n_frames == 256
    for a, b in zip(screen.blocks, pixels.blocks, strict=True):
        assert abs(a.fitted_hz - b.fitted_hz) < 0.01, (a, b)  # the issue's bounds
        assert abs((a.phase_deg - b.phase_deg + 180) % 360 - 180) < 5.0, (a, b)
    assert compact.stat().st_size * 5 < lossless.stat().st_size
    # the lossless file's pixels are the frame log's exactly
    exact = framelog_from_video(lossless, read_framelog(lossless_log))
    assert (exact.luminance == read_framelog(lossless_log).luminance).all()


def test_check_flicker_fits_from_the_video_and_refuses_a_foreign_one(tmp_path: Path) -> None:
    video, log = _record(tmp_path, "libx264")
    r = CliRunner().invoke(app, ["check-flicker", str(log), "--video", str(video), "--json",
                                 "-"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["ok"] is True
    with pytest.raises(FrameLogError, match="cannot read the recording"):
        framelog_from_video(log, read_framelog(log))  # a CSV is not a video


def test_record_gui_words_map_to_the_recorder_settings() -> None:
    assert recorder_settings(None) == {}
    assert recorder_settings("compact") == {"enabled": True, "codec": "libx264"}
    assert recorder_settings("lossless") == {"enabled": True, "codec": "libx264rgb"}
    assert recorder_settings("off") == {"enabled": False}
    with pytest.raises(ValueError, match="not one of compact, lossless, off"):
        recorder_settings("tape")


def test_a_session_recorded_without_the_gui_video_keeps_its_frame_log(tmp_path: Path) -> None:
    import asyncio

    from robot_double import RecordingRobot
    from telegrasp.commander.config import CommanderConfig
    from telegrasp.commander.loop import LoopConfig, run_commander
    from telegrasp.protocol.aio import start_server
    from telegrasp.protocol.config import NetworkConfig

    key = b"0123456789abcdef0123"

    async def main():  # type: ignore[no-untyped-def]
        robot = RecordingRobot()
        server = await start_server(robot, "127.0.0.1", 0, NetworkConfig(), key)
        cfg = CommanderConfig.model_validate({
            "executor": f"127.0.0.1:{server.address[1]}",
            "decoder": {"method": "cca", "steps_s": [1.0]},
            "gui": {"width": 320, "height": 180}, "markers": {"enabled": False},
            "recorder": recorder_settings("off")})
        try:
            return await run_commander(cfg, key, loop_config=LoopConfig(gaze_s=1.0),
                                       use_video=False, record_dir=tmp_path, max_s=2.0)
        finally:
            server.close()
            robot.close()

    res = asyncio.run(main())
    assert "gui_video" not in res.files and Path(res.files["frame_log"]).exists()
    assert not list(tmp_path.glob("*.mkv")) and Path(res.files["session"]).exists()
