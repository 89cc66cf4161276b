"""The commander's summary and exit status: ``telegrasp commander --json`` against a real executor.

The summary's rules are tested on hand-made results; then the command runs
in a subprocess against ``telegrasp executor`` (PyBullet, no video) on
loopback, with the virtual EEG source and a simulated operator: the whole task
(about a minute, real time) exits 0 with ``success`` true, and a run cut short
by ``--max-s 3`` exits 1 with ``success`` false.
"""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from telegrasp.commander.loop import SessionResult
from telegrasp.commander.session import CommandRecord, TrialRecord
from telegrasp.commander.summary import format_summary, summary, task_done_at
from telegrasp.protocol.state import RobotState

ROOT = Path(__file__).resolve().parents[1]
ENV = {"TELEGRASP_EXECUTOR__VIDEO_ENABLED": "false"}


def _cmd(t: float, command: str, done: str = "ok", answer: str = "acked") -> CommandRecord:
    return CommandRecord(t, command, answer, t + 0.01, done, t + 1.0 if done else None)


def _result(commands: list[CommandRecord], robot: RobotState | None = None) -> SessionResult:
    trials = [TrialRecord(k + 1, 1.0 + 2 * k, "translate", 3, "block", 3, 1.0)
              for k in range(len(commands))]
    return SessionResult(started=0.0, ended=30.0, trials=trials, commands=commands,
                         robot=robot or RobotState(), mode="substep",
                         files={"session": "s.xdf"})


def test_without_an_operator_a_grasp_then_a_release_done_ok_is_the_task_done():
    grasp, release = _cmd(5.0, "[O,G,e,2]"), _cmd(9.0, "[O,R,e,0]")
    assert task_done_at([_cmd(1.0, "[O,R,e,0]"), grasp, release]) == 10.0
    assert task_done_at([_cmd(1.0, "[O,R,e,0]"), _cmd(2.0, "[O,G,e,2]", "failed X")]) is None
    assert task_done_at([_cmd(5.0, "[A,G,3]"), _cmd(9.0, "[A,P,1]")]) == 10.0
    s = summary(_result([_cmd(1.0, "[O,T,x,50]"), grasp, release]))
    assert s["success"] is True and s["completion_s"] == pytest.approx(9.0)
    assert s["outcome"] == "an object was grasped and released"
    assert s["operator"] is False and s["files"] == {"session": "s.xdf"}
    s = summary(_result([_cmd(1.0, "[O,T,x,50]")]))
    assert s["success"] is False and s["completion_s"] is None


def test_the_operator_decides_and_a_failure_overrides():
    class Op:
        success, outcome = False, "gave up after 3 grasps"

    grasp, release = _cmd(5.0, "[O,G,e,2]"), _cmd(9.0, "[O,R,e,0]")
    s = summary(_result([grasp, release]), Op())  # type: ignore[arg-type]
    assert s["success"] is False and s["outcome"] == "gave up after 3 grasps"
    Op.success, Op.outcome = True, "released in the toys box"
    assert summary(_result([grasp, release]), Op())["success"] is True  # type: ignore[arg-type]
    s = summary(_result([grasp, release]), Op(), failure="executor exited (signal 9)")  # type: ignore[arg-type]
    assert s["success"] is False and s["outcome"] == "executor exited (signal 9)"


def test_an_executor_that_never_answered_fails():
    lost = [_cmd(1.0, "[O,T,x,50]", done="", answer="lost LOST")]
    lost[0].t_answer = 2.0
    s = summary(_result(lost))
    assert s["success"] is False and s["outcome"] == "the executor never answered"
    assert s["answered"] == 0
    silent = SessionResult(started=0.0, ended=5.0)  # no reply at all, not even a heartbeat
    assert summary(silent)["outcome"] == "the executor never answered"
    assert "FAILED (the executor never answered)" in format_summary(summary(silent))


def test_a_decoder_pretrained_on_other_people_is_said_so() -> None:
    r = _result([_cmd(1.0, "[O,T,x,50]")])
    assert summary(r)["pretrained_from"] == [] and summary(r)["calibration_note"] is None
    r.pretrained_from = ("a.npz", "b.npz")
    s = summary(r)
    assert s["pretrained_from"] == ["a.npz", "b.npz"]
    assert "pretrained on 2 other people: no calibration of this user" in s["calibration_note"]
    assert s["calibration_note"] in format_summary(s)


def _key_file(folder: Path) -> tuple[Path, bytes]:
    """A fresh pre-shared key and its file (mode 600, as the commander requires)."""
    key = secrets.token_urlsafe(32).encode()
    path = folder / "key"
    path.write_bytes(key)
    path.chmod(0o600)
    return path, key


@contextmanager
def _executor(log: Path, key: bytes) -> Iterator[int]:
    from telegrasp.lab.demo import ExecutorProcess, free_port_pair

    ex = ExecutorProcess(free_port_pair(), key, log, env=ENV)
    try:
        ex.wait_ready(90)
        yield ex.port
    finally:
        ex.stop(20)


def _commander(tmp: Path, port: int, key_file: Path, *extra: str,
               timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "TELEGRASP_COMMANDER__DECODER__DYNAMIC": "true",
           "TELEGRASP_COMMANDER__DECODER__TARGET_ACCURACY": "0.98"}
    return subprocess.run(
        [sys.executable, "-m", "telegrasp.lab", "commander", "--executor", f"127.0.0.1:{port}",
         "--key-file", str(key_file), "--eeg", "virtual", "--operator", "standing_cylinder",
         "--no-video", "--display", "headless", "--width", "640", "--height", "360",
         "--gaze-s", "1.5", "--record", str(tmp / "runs"), "--json", str(tmp / "summary.json"),
         *extra], capture_output=True, text=True, cwd=ROOT, env=env, timeout=timeout_s)


@pytest.fixture()
def calibrated(tmp_path: Path) -> tuple[Path, Path, bytes]:
    """A key file and the virtual subject's calibration (simulated time, a few seconds)."""
    from telegrasp.commander.config import CommanderConfig
    from telegrasp.lab.demo import calibrate_virtual

    key_file, key = _key_file(tmp_path)
    cal = calibrate_virtual(CommanderConfig().eeg.virtual, tmp_path / "cal.npz")
    return key_file, cal, key


@pytest.mark.slow
@pytest.mark.realtime
def test_the_commander_completes_the_task_and_exits_0(tmp_path, calibrated):
    key_file, cal, key = calibrated
    # A BCI session is stochastic (a wrong release drops the object beside its box):
    # one retry, with a fresh executor, keeps the test about the system, not about luck.
    runs = []
    for attempt in range(2):
        out = tmp_path / f"try{attempt}"
        out.mkdir()
        with _executor(out / "executor.log", key) as port:
            r = _commander(out, port, key_file, "--decoder", "tdca", "--calibration", str(cal),
                           "--subject", "01", "--session", "1", "--max-s", "150")
        report = json.loads((out / "summary.json").read_text())
        runs.append((r.returncode, report, r.stderr[-3000:]))
        if report["success"]:
            break
    code, report, stderr = runs[-1]
    assert report["success"] is True and code == 0, runs
    assert report["completion_s"] > 0 and report["commands"] == report["answered"] > 5
    assert report["eeg_source"] == "virtual" and report["decoder"] == "tdca"
    assert report["calibration"] == str(cal) and report["operator"] is True
    assert report["frames"] > 0 and report["trials"] >= 10
    stem = out / "runs" / "sub-01_ses-1_task-grasp_run-1"
    assert report["files"] == {
        "session": f"{stem}_eeg.xdf", "gui_video": f"{stem}_gui.mkv",
        "frame_log": f"{stem}_framelog.csv", "summary": f"{stem}_summary.json"}
    for path in report["files"].values():
        assert Path(path).stat().st_size > 0, path
    assert json.loads(Path(report["files"]["summary"]).read_text()) == report


@pytest.mark.slow
@pytest.mark.realtime
def test_a_session_cut_short_by_max_s_exits_1(tmp_path):
    key_file, key = _key_file(tmp_path)
    with _executor(tmp_path / "executor.log", key) as port:
        r = _commander(tmp_path, port, key_file, "--decoder", "cca", "--max-s", "3")
    report = json.loads((tmp_path / "summary.json").read_text())
    assert r.returncode == 1, r.stderr[-3000:]
    assert report["success"] is False and report["completion_s"] is None
    assert report["outcome"] == "time limit of 3.0 s reached"
    assert "error: task not completed: time limit of 3.0 s reached" in r.stderr
    assert Path(report["files"]["session"]).name == "session.xdf"


def test_the_summary_goes_to_stdout_with_json_dash_and_a_silent_executor_exits_1(tmp_path):
    from telegrasp.lab.demo import free_port_pair

    key_file, _ = _key_file(tmp_path)
    port = free_port_pair()  # nobody listens there
    r = subprocess.run(
        [sys.executable, "-m", "telegrasp.lab", "commander", "--executor", f"127.0.0.1:{port}",
         "--key-file", str(key_file), "--eeg", "virtual", "--decoder", "cca", "--no-video",
         "--display", "headless", "--max-s", "1.5", "--json", "-"],
        capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 1, r.stderr[-3000:]
    report = json.loads(r.stdout)
    assert report["success"] is False and report["outcome"] == "the executor never answered"
    assert "error: task not completed: the executor never answered" in r.stderr


def test_paper_decodes_as_kim_et_al_and_refuses_a_decoder_beside_it(tmp_path):
    """``--paper``: standard CCA, a fixed 4 s gaze, no dynamic stopping, no stricter margin
    for the release, whatever the config file says; with --decoder it is a usage error."""
    from telegrasp.lab.demo import free_port_pair

    key_file, _ = _key_file(tmp_path)
    cfg = tmp_path / "commander.toml"
    cfg.write_text("[commander.decoder]\nmethod = \"tdca\"\ndynamic = true\n"
                   "costly_accuracy = 0.995\n", encoding="utf-8")
    port = free_port_pair()  # nobody listens there
    base = [sys.executable, "-m", "telegrasp.lab", "commander", "--executor",
            f"127.0.0.1:{port}", "--key-file", str(key_file), "--eeg", "virtual",
            "--no-video", "--display", "headless", "--max-s", "1.0", "-c", str(cfg)]
    r = subprocess.run(base + ["--paper", "--json", "-"], capture_output=True, text=True,
                       cwd=ROOT, timeout=120)
    report = json.loads(r.stdout)
    assert (report["decoder"], report["gaze_s"], report["dynamic_stopping"],
            report["costly_accuracy"], report["calibration"]) == ("cca", 4.0, False, None, None)
    r = subprocess.run(base + ["--paper", "--decoder", "tdca"], capture_output=True,
                       text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2 and "--paper sets the decoder" in r.stderr
    assert "Traceback" not in r.stderr
