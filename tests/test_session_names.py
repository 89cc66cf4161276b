"""Run names a lab can file: BIDS-like, numbered, race-safe, never overwritten."""

from __future__ import annotations

import asyncio
import os
from pathlib import Path

import pytest
from telegrasp.shared.naming import RunLabels, claim_run, highest_run, run_files

KEY = b"0123456789abcdef0123"


def _exclusive(path: Path) -> Path:
    """Create ``path`` as the recorder does (``O_EXCL``)."""
    os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
    return path


def test_bids_names_share_one_stem_per_run(tmp_path):
    f = run_files(tmp_path, 3, RunLabels("01", "2"))
    stem = "sub-01_ses-2_task-grasp_run-3"
    assert [p.name for p in f.all] == [f"{stem}_eeg.xdf", f"{stem}_gui.mkv",
                                      f"{stem}_framelog.csv", f"{stem}_summary.json"]
    cal = run_files(tmp_path, 1, RunLabels("01", "2", task="calibration"))
    assert cal.xdf.name == "sub-01_ses-2_task-calibration_run-1_eeg.xdf"
    plain = [p.name for p in run_files(tmp_path, 1).all]
    assert plain == ["session.xdf", "gui.mkv", "gui.framelog.csv", "summary.json"]
    assert run_files(tmp_path, 2).xdf.name == "session-2.xdf"
    assert run_files(tmp_path, 2).frame_log.name == "gui-2.framelog.csv"


@pytest.mark.parametrize("labels", [None, RunLabels("pilot3", "1")])
def test_runs_are_numbered_from_one_after_the_highest_in_the_folder(tmp_path, labels):
    first, _ = claim_run(tmp_path, _exclusive, labels)
    second, _ = claim_run(tmp_path, _exclusive, labels)
    assert (first.run, second.run) == (1, 2) and first.xdf.exists() and second.xdf.exists()
    run_files(tmp_path, 5, labels).gui_video.touch()  # a run 5 left only its video
    assert highest_run(tmp_path, labels) == 5
    assert claim_run(tmp_path, _exclusive, labels)[0].run == 6
    # another subject's runs do not count
    assert claim_run(tmp_path, _exclusive, RunLabels("02", "1"))[0].run == 1


def test_a_run_taken_between_the_look_and_the_create_is_skipped(tmp_path):
    def racing(path: Path) -> Path:
        if path.name == "session.xdf":  # another session created it just now
            _exclusive(path)
        return _exclusive(path)

    files, made = claim_run(tmp_path, racing)
    assert files.run == 2 and made.name == "session-2.xdf"


@pytest.mark.parametrize("bad", ["", "a_b", "01-2", "sub 1", "ü"])
def test_labels_must_be_letters_and_digits(bad):
    with pytest.raises(ValueError, match="letters and digits only"):
        RunLabels(bad, "1")
    with pytest.raises(ValueError, match="session label"):
        RunLabels("01", bad)


def test_the_commander_cli_refuses_bad_labels_in_one_line(tmp_path):
    from telegrasp.lab.cli import app
    from typer.testing import CliRunner

    runner = CliRunner()
    r = runner.invoke(app, ["commander", "--record", str(tmp_path), "--subject", "a_b",
                            "--session", "1", "--no-video", "--max-s", "1"])
    assert r.exit_code == 2
    assert "subject label 'a_b' must be letters and digits only" in r.output
    assert "Traceback" not in r.output
    r = runner.invoke(app, ["commander", "--record", str(tmp_path), "--subject", "01",
                            "--no-video", "--max-s", "1"])
    assert r.exit_code == 2 and "--subject and --session go together" in r.output
    assert list(tmp_path.iterdir()) == []


async def _two_runs(folder: Path, labels: RunLabels | None) -> list:
    from robot_double import RecordingRobot
    from telegrasp.commander.config import CommanderConfig
    from telegrasp.commander.loop import LoopConfig, run_commander
    from telegrasp.protocol.aio import start_server
    from telegrasp.protocol.config import NetworkConfig

    robot = RecordingRobot()
    server = await start_server(robot, "127.0.0.1", 0, NetworkConfig(), KEY)
    cfg = CommanderConfig.model_validate({
        "executor": f"127.0.0.1:{server.address[1]}",
        "decoder": {"method": "cca", "steps_s": [1.0]},
        "gui": {"width": 320, "height": 180},
        "markers": {"enabled": False},
    })
    try:
        return [await run_commander(cfg, KEY, loop_config=LoopConfig(gaze_s=1.0),
                                    use_video=False, record_dir=folder, max_s=0.8,
                                    labels=labels) for _ in range(2)]
    finally:
        server.close()
        robot.close()


@pytest.mark.parametrize("labels", [None, RunLabels("01", "1")], ids=["plain", "bids"])
def test_two_commander_runs_into_one_folder_make_two_recordings(tmp_path, labels):
    """A second run into the same folder used to fail: [Errno 17] File exists: session.xdf."""
    pyxdf = pytest.importorskip("pyxdf")
    first, second = asyncio.run(_two_runs(tmp_path, labels))
    assert first.files["session"] != second.files["session"]
    for res in (first, second):
        assert res.error == "time limit of 0.8 s reached"
        streams, _ = pyxdf.load_xdf(res.files["session"])
        markers = next(s for s in streams if s["info"]["name"] == ["telegrasp-markers"])
        texts = [m[0] for m in markers["time_series"]]
        assert texts[0].startswith("session mode=substep") and texts[-1].startswith("end by=")
    names = sorted(p.name for p in tmp_path.iterdir())
    if labels is None:
        assert names == ["gui-2.framelog.csv", "gui-2.mkv", "gui.framelog.csv", "gui.mkv",
                         "session-2.xdf", "session.xdf"]
    else:
        stem = "sub-01_ses-1_task-grasp_run-"
        assert names == [f"{stem}{k}_{kind}" for k in (1, 2)
                         for kind in ("eeg.xdf", "framelog.csv", "gui.mkv")]
