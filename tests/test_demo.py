"""``telegrasp demo`` end to end: executor subprocess, commander, virtual subject, operator.

The whole task runs headless in real time (the robot moves in real time), with
gaze windows of at most 1.5 s and dynamic stopping, so it takes about a minute
on a loaded 2-core machine: marked slow (CI runs slow tests too).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from telegrasp.lab.demo import DemoOptions, free_port_pair, gaze_steps, run_demo

ROOT = Path(__file__).resolve().parent.parent


def test_gaze_steps_end_at_the_window():
    assert gaze_steps(2.0) == (0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0)
    assert gaze_steps(0.6) == (0.5, 0.6)


def test_free_port_pair_gives_a_usable_pair():
    import socket

    port = free_port_pair()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u, \
            socket.socket(socket.AF_INET, socket.SOCK_STREAM) as t:
        u.bind(("127.0.0.1", port))
        t.bind(("127.0.0.1", port + 1))


def test_commander_cli_refuses_a_bad_executor_address():
    r = subprocess.run([sys.executable, "-m", "telegrasp.lab", "commander", "--executor", "nohost",
                        "--no-video", "--max-s", "1"], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    assert r.returncode == 2
    assert "executor" in r.stderr


@pytest.mark.slow
def test_demo_runs_the_whole_task_headless(tmp_path):
    import pyxdf

    # A BCI session is stochastic: even at 0.98 target accuracy a wrong
    # "release" can drop the object outside its box (the paper's whole-task
    # success rate is below 100 % too). One retry keeps the test about the
    # system working, not about a lucky run; both runs' summaries are shown.
    failed = []
    for attempt in range(2):
        out = tmp_path / f"demo{attempt}"
        summary = run_demo(DemoOptions(out=out, gaze_s=1.5, target_accuracy=0.98, max_s=150.0))
        if summary["success"]:
            break
        failed.append(summary)
    assert summary["success"], json.dumps(failed, indent=1)
    # the whole task: the commands of every substep were sent
    cmds = summary["command_list"]
    assert any(c.startswith("[O,T,x") or c.startswith("[O,T,y") for c in cmds)  # translate
    assert "[O,R,e,0]" in cmds  # pre-shape (and release) in the envelope posture
    assert cmds.count("[O,T,z,-50]") >= 3  # descend
    assert "[O,G,e,2]" in cmds  # grip force and grasp (the ascent is automatic)
    assert cmds[-1] == "[O,R,e,0]"  # release over the box
    assert summary["robot"]["holding"] is False and summary["executor_exit"] == 0
    assert summary["trials"] >= 14 and summary["completion_s"] > 0

    # what it wrote
    files = summary["files"]
    assert Path(files["gui_video"]).stat().st_size > 0
    streams, _ = pyxdf.load_xdf(files["session"])
    by_name = {s["info"]["name"][0]: s for s in streams}
    eeg = next(s for s in streams if s["info"]["type"][0] == "EEG")
    assert eeg["time_series"].shape[1] == 9 and eeg["time_series"].shape[0] > 250 * 20
    markers = [m[0] for m in by_name["telegrasp-markers"]["time_series"]]
    onsets = [m for m in markers if m.startswith("onset trial=")]
    decisions = [m for m in markers if m.startswith("decision trial=")]
    assert len(onsets) >= summary["trials"] and len(decisions) == summary["trials"]
    commands = [m[0] for m in by_name["telegrasp-commands"]["time_series"]]
    assert sum(c.startswith("send ") for c in commands) == summary["commands"]
    # every command was answered: completed, refused (a move out of the workspace) or lost
    answered = sum(c.split(" ", 1)[0] in ("done", "refused", "lost") for c in commands)
    assert answered == summary["commands"], commands
    assert by_name["telegrasp-robot"]["time_series"].shape[1] == 7
    # the onsets are on the EEG clock: inside the recorded EEG span
    t_on = by_name["telegrasp-markers"]["time_stamps"][markers.index(onsets[0])]
    assert eeg["time_stamps"][0] < t_on < eeg["time_stamps"][-1]

    # the frame log proves the flicker from the frames alone
    from telegrasp.commander.gui.flicker import check_flicker
    from telegrasp.commander.gui.framelog import read_framelog

    report = check_flicker(read_framelog(Path(files["frame_log"])), max_freq_error_hz=0.05,
                           max_phase_drift_deg=30.0)
    assert report.ok, report
