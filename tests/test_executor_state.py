"""The executor's state file (``telegrasp executor --state``), in simulated time.

- the world round trip: a held cylinder saved to the file and loaded into a
  fresh simulation comes back within 1 mm and 1e-3 rad, still held, and moves
  with the hand; one caught mid-carry is braked to rest and still held; the
  crushed cup comes back crushed; the autonomous mode's candidate ids are kept;
- the file: written atomically (a failed rename leaves the old file, every
  write is fsynced with its folder), and a damaged, truncated, foreign or
  other-world file refused with one line naming it;
- the protocol's bookkeeping: a new epoch none of the earlier runs had, and
  the sessions' high-water marks, so a command of before the restart does not
  run again after it;
- the command line: refusals with exit status 2 and no traceback,
  ``--state-reset``.

A real executor killed with SIGKILL mid-carry and restarted is in
``test_executor_state_restart.py``.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from telegrasp.executor.checkpoint import (
    PAST_EPOCHS,
    Checkpointer,
    MadeFor,
    ProtocolState,
    Snapshot,
    StateFileError,
    StateStore,
    _checksum,
    new_epoch,
)
from telegrasp.executor.config import ExecutorConfig
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.sim import Simulation
from telegrasp.executor.robot.trials import _run
from telegrasp.executor.robot.world import WorldState
from telegrasp.protocol.commands import Axis, Grasp, Posture, Release, Translate
from telegrasp.protocol.envelope import Kind, Request, encode
from telegrasp.protocol.server_core import Drop, Execute, Send, ServerCore
from telegrasp.protocol.state import RobotState
from telegrasp.shared.scenario import SCENARIO_DIR, load_scenario

CYLINDER = "standing_cylinder"
SIM = RobotConfig.model_validate({"realtime": False, "autonomous": {"enabled": False}})
SID = "0123456789abcdef"
KEY = b"state-test-key-0123456789abcdef"


def _grasp_the_cylinder(sim: Simulation) -> None:
    """Over the standing cylinder (100, 0), down to its grasp height (70 mm), envelope grip 2."""
    for cmd in (Translate(Axis.X, 100), Translate(Axis.Z, -100), Translate(Axis.Z, -30)):
        assert _run(sim, cmd).ok, cmd
    outcome = _run(sim, Grasp(Posture.ENVELOPE, 2))
    assert outcome.ok and sim.state().holding, outcome


def _in_hand(sim: Simulation) -> np.ndarray:
    """The cylinder's position relative to the grasp centre, mm."""
    return (sim.object_pose(CYLINDER)[0] - sim.grasp_centre()) * 1000


@pytest.fixture(scope="module")
def held() -> dict:
    """The default scene with the cylinder held at rest ("idle"), and the same grasp
    0.3 s into a 100 mm carry along y ("carrying"), with what the hand looked like."""
    with Simulation(SIM) as sim:
        _grasp_the_cylinder(sim)
        idle, idle_rel = sim.capture_world(), _in_hand(sim)
        assert sim.start(Translate(Axis.Y, 100)) is None
        sim.run_for(0.3)
        carrying, gc = sim.capture_world(), sim.grasp_centre() * 1000
    return {"idle": idle, "idle_rel": idle_rel, "carrying": carrying, "carry_gc": gc}


def _made_for(config: ExecutorConfig | None = None) -> MadeFor:
    config = config or ExecutorConfig(robot=SIM)
    return MadeFor.of(config, load_scenario(config.robot.scenario))


def _protocol(epoch: str = "a1b2c3d4", sessions: dict | None = None) -> ProtocolState:
    return ProtocolState(epoch=epoch, past_epochs=["0badcafe"], sessions=sessions or {})


def _store(tmp_path: Path, config: ExecutorConfig | None = None) -> StateStore:
    return StateStore(tmp_path / "state.json", _made_for(config))


# ---------------------------------------------------------------- the world


def test_a_held_cylinder_comes_back_held_and_moves_with_the_hand(
        held: dict, tmp_path: Path) -> None:
    store = _store(tmp_path)
    store.write(Snapshot(held["idle"], _protocol()))
    doc = store.load()
    assert doc is not None and doc.world == held["idle"]  # the file loses nothing
    saved: WorldState = doc.world
    assert saved.held_object == CYLINDER and saved.facts.holding and saved.facts.grip == 2
    with Simulation(SIM) as sim:
        sim.restore_world(saved)
        back = sim.capture_world()
        for name, js in saved.joints.items():
            assert back.joints[name].position == pytest.approx(js.position, abs=1e-3), name
        for name, ob in saved.objects.items():
            assert np.linalg.norm(np.subtract(back.objects[name].position, ob.position)) < 1e-3
            assert np.abs(np.subtract(back.objects[name].orientation, ob.orientation)).max() < 1e-3
        assert back.facts == saved.facts and back.hand == saved.hand and back.arm == saved.arm
        assert back.time_s == saved.time_s and back.steps == saved.steps
        # the first state report after the restart: held, at the same grip
        state = sim.state()
        assert state.holding and state.grip == 2 and state.posture is Posture.ENVELOPE
        assert (state.x_mm, state.y_mm, state.z_mm) == pytest.approx((100.0, 0.0, 200.0), abs=1.0)
        sim.run_for(1.0)
        assert sim.state().holding
        assert np.linalg.norm(_in_hand(sim) - held["idle_rel"]) < 2.0, _in_hand(sim)
        start = sim.object_pose(CYLINDER)[0] * 1000
        assert _run(sim, Translate(Axis.Y, -50)).ok
        moved = sim.object_pose(CYLINDER)[0] * 1000 - start
        assert moved == pytest.approx([0.0, -50.0, 0.0], abs=3.0), moved
        assert sim.state().holding


def test_a_world_caught_mid_carry_is_braked_to_rest_and_the_grip_kept(held: dict) -> None:
    saved: WorldState = held["carrying"]
    assert saved.running == "[O,T,y,100]" and saved.facts.holding
    with Simulation(SIM) as sim:
        sim.restore_world(saved)
        assert not sim.busy and sim.state().holding  # the carry does not resume
        sim.run_for(0.5)
        here = sim.grasp_centre() * 1000
        assert np.linalg.norm(sim.grasp_centre_velocity()) * 1000 < 1.0  # at rest
        # it coasted a little (braked over 0.1 s), nowhere near the carry's end at y = 100
        assert held["carry_gc"][1] - 1.0 <= here[1] < held["carry_gc"][1] + 20.0, here
        assert sim.state().holding and sim.state().grip == 2
        # the next translate measures from where it came to rest
        assert _run(sim, Translate(Axis.X, -50)).ok
        assert sim.grasp_centre()[0] * 1000 == pytest.approx(here[0] - 50, abs=2.0)
        assert sim.state().holding


def test_the_crushed_cup_comes_back_crushed() -> None:
    scene = load_scenario(SCENARIO_DIR / "default.toml").only("paper_cup", (0.0, 0.0))
    cup = scene.object("paper_cup")
    with Simulation(SIM, scene) as sim:
        sim.run_for(0.3)
        sim.teleport((0.0, 0.0, cup.grasp_height_mm))
        assert _run(sim, Release(Posture.THREE_FINGER)).ok
        outcome = _run(sim, Grasp(Posture.THREE_FINGER, 3))
        assert outcome.reason == "CRUSHED" and sim.object_crushed("paper_cup"), outcome
        saved = sim.capture_world()
    assert saved.objects["paper_cup"].crushed and saved.objects["paper_cup"].squash is not None
    assert saved.hand.crush_log and saved.facts.crushed
    with Simulation(SIM, scene) as sim:
        assert not sim.object_crushed("paper_cup")
        sim.restore_world(saved)
        assert sim.object_crushed("paper_cup") and sim.state().crushed
        back, was = sim.capture_world().objects["paper_cup"], saved.objects["paper_cup"]
        assert back.squash == was.squash
        assert np.linalg.norm(np.subtract(back.position, was.position)) < 1e-3
        assert sim.crush_log == [(c.time_s, c.object, c.force_n) for c in saved.hand.crush_log]


def test_the_candidates_keep_their_ids_across_a_restart() -> None:
    config = RobotConfig.model_validate({"realtime": False})
    with Simulation(config) as sim:
        saved = sim.capture_world()
    assert saved.candidates
    # ids an earlier run gave (a restart must not renumber what the commander saw)
    renumbered = saved.model_copy(update={"candidates": [
        c.model_copy(update={"id": c.id + 20}) for c in saved.candidates]})
    with Simulation(config) as sim:
        sim.restore_world(renumbered)
        assert sim.scanner is not None
        ids = {c.id for c in sim.scanner.candidates}
        markers = {m.id for m in sim.state().objects or ()}
    assert ids == {c.id + 20 for c in saved.candidates}
    assert markers and markers <= ids


def test_a_world_of_another_scene_does_not_fit(held: dict) -> None:
    scene = load_scenario(SCENARIO_DIR / "default.toml").only("cube")
    with Simulation(SIM, scene) as sim, pytest.raises(ValueError, match="does not fit"):
        sim.restore_world(held["idle"])


# ----------------------------------------------------------------- the file


def test_a_failed_rename_leaves_the_old_file_and_no_temporary(
        held: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = _store(tmp_path)
    store.write(Snapshot(held["idle"], _protocol()))
    before = store.path.read_bytes()

    def crash(src: str, dst: str) -> None:  # the machine dies between write and rename
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError):
        store.write(Snapshot(held["carrying"], _protocol()))
    assert store.path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]
    monkeypatch.undo()
    assert store.load() is not None and store.load().world == held["idle"]  # type: ignore[union-attr]


def test_every_write_fsyncs_the_file_and_then_its_folder(
        held: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    synced: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        synced.append("folder" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file")
        real_fsync(fd)

    def replace(src: str, dst: str) -> None:
        synced.append("rename")
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    store = _store(tmp_path)
    store.write(Snapshot(held["idle"], _protocol()))
    assert synced == ["file", "rename", "folder"]
    assert stat.S_IMODE(store.path.stat().st_mode) == 0o600


def test_what_an_interrupted_write_left_is_ignored_and_removed(
        held: dict, tmp_path: Path) -> None:
    store = _store(tmp_path)
    store.write(Snapshot(held["idle"], _protocol()))
    left = tmp_path / ".state.json.k3x9.tmp"
    left.write_bytes(store.path.read_bytes()[:100])  # killed half-way through a write
    assert store.load() is not None
    assert store.remove_leftovers() == [left] and not left.exists()


def test_a_state_file_one_executor_uses_is_refused_to_another(tmp_path: Path) -> None:
    first, second = _store(tmp_path), _store(tmp_path)
    first.lock()
    try:
        with pytest.raises(StateFileError, match="is in use by another executor"):
            second.lock()
    finally:
        first.unlock()
    second.lock()  # free again once the first lets go (or dies: the kernel drops the lock)
    second.unlock()


def _damaged_entry(text: str) -> str:
    # valid JSON with a good checksum, but a joint angle that is not a number
    d = json.loads(text)
    d["world"]["joints"]["base"]["position"] = "up"
    d["checksum"] = _checksum(d)
    return json.dumps(d)


@pytest.mark.parametrize(("spoil", "what"), [
    (lambda t: "", "is empty"),
    (lambda t: t[: len(t) // 2], "is truncated"),
    (lambda t: t.replace(":", ";", 1), "is not valid JSON (line 2 column 11: Expecting ':'"),
    (lambda t: "\x00\xff" * 40, "is not text (not UTF-8)"),
    (lambda t: json.dumps({"anything": 1}), "is not a telegrasp executor state file"),
    (lambda t: t.replace('"version": 1', '"version": 2'), "has format version 2; this "
     "executor reads version 1"),
    (lambda t: t.replace('"grip": 2', '"grip": 3'), "is damaged: its checksum does not match"),
    (_damaged_entry, "is damaged: world.joints.base.position: "),
], ids=["empty", "truncated", "garbled", "binary", "foreign", "version", "checksum", "entry"])
def test_a_bad_state_file_is_refused_in_one_line(
        held: dict, tmp_path: Path, spoil, what: str) -> None:  # noqa: ANN001
    store = _store(tmp_path)
    store.write(Snapshot(held["idle"], _protocol()))
    store.path.write_bytes(spoil(store.path.read_text()).encode("latin-1"))
    with pytest.raises(StateFileError) as err:
        store.load()
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"state file {store.path} {what}"), msg
    assert msg.endswith("start with --state-reset to discard it and begin a new world")


@pytest.mark.parametrize(("config", "what"), [
    (ExecutorConfig(robot=SIM.model_copy(update={"solver_iterations": 100})),
     "robot.solver_iterations is 150 in the file, 100 here"),
    (ExecutorConfig(robot=SIM.model_copy(update={"base_mm": (-450.0, 0.0, 0.0)})),
     "robot.base_mm[0] is -400.0 in the file, -450.0 here"),
], ids=["solver", "base"])
def test_a_state_file_of_another_robot_is_refused(
        held: dict, tmp_path: Path, config: ExecutorConfig, what: str) -> None:
    _store(tmp_path).write(Snapshot(held["idle"], _protocol()))
    with pytest.raises(StateFileError, match="was written for another world: "
                       + what.replace("[", r"\[").replace("]", r"\]")):
        _store(tmp_path, config).load()


def test_a_state_file_of_another_scenario_is_refused(held: dict, tmp_path: Path) -> None:
    _store(tmp_path).write(Snapshot(held["idle"], _protocol()))
    text = (SCENARIO_DIR / "default.toml").read_text()
    other = tmp_path / "other.toml"
    other.write_text(text.replace("size_mm = [28, 100]", "size_mm = [30, 100]"))
    config = ExecutorConfig(robot=SIM.model_copy(update={"scenario": other}))
    with pytest.raises(StateFileError) as err:
        _store(tmp_path, config).load()
    assert "was written for another world: scenario.objects[1].size_mm[0] is 28.0 in the " \
           "file, 30.0 here" in str(err.value)


def test_pacing_and_rendering_are_not_the_world(held: dict, tmp_path: Path) -> None:
    _store(tmp_path).write(Snapshot(held["idle"], _protocol()))
    copy = tmp_path / "copy.toml"  # the same scenario at another path
    copy.write_text((SCENARIO_DIR / "default.toml").read_text())
    config = ExecutorConfig(robot=SIM.model_copy(update={
        "realtime": True, "render": True, "state_hz": 30.0, "scenario": copy}))
    assert _store(tmp_path, config).load() is not None


def test_the_checkpointer_writes_the_newest_snapshot_and_the_last_at_close(
        held: dict, tmp_path: Path) -> None:
    store = _store(tmp_path)
    writer = Checkpointer(store)
    for k in range(20):
        writer.offer(Snapshot(held["idle"], _protocol(sessions={SID: (k, k)})))
    writer.close(Snapshot(held["carrying"], _protocol(sessions={SID: (99, 99)})))
    writer.offer(Snapshot(held["idle"], _protocol()))  # after close: ignored
    doc = store.load()
    assert doc is not None and doc.world == held["carrying"]
    assert doc.protocol.sessions == {SID: (99, 99)}
    assert 1 <= writer.writes <= 21 and writer.failures == 0


# ------------------------------------------------------------ the protocol


def test_a_new_epoch_is_none_of_the_earlier_runs() -> None:
    past = [f"{k:08x}" for k in range(1000)]
    assert all(new_epoch(past) not in past for _ in range(200))
    state = ProtocolState(epoch="00000001", past_epochs=[f"{k:08x}" for k in range(400)])
    assert len(state.epochs()) == PAST_EPOCHS + 1 and state.epochs()[-1] == "00000001"


def _cmd(seq: int, epoch: str, key: bytes | None, body: str = "[O,T,x,30]") -> bytes:
    return encode(Request(Kind.CMD, SID, seq, epoch, body), key)


@pytest.mark.parametrize("key", [KEY, None], ids=["key", "no-key"])
def test_a_command_of_before_the_restart_does_not_run_again(key: bytes | None) -> None:
    state = RobotState()
    before = ServerCore(key=key, epoch="11111111")
    for seq in (1, 2, 3):
        assert isinstance(before.receive(_cmd(seq, "11111111", key), 0.0, state, "a"), Execute)
        before.executed(SID, seq, None, state)
    marks = before.high_water_marks()
    assert marks == {SID: (3, 0)}
    # the restarted executor: a new epoch, the marks of the world it goes on with
    after = ServerCore(key=key, epoch="22222222")
    after.remember(marks)
    if key is not None:  # a datagram of the earlier run names its epoch: refused
        refused = after.receive(_cmd(3, "11111111", key), 1.0, state, "a")
        assert isinstance(refused, Send) and refused.reason == "EPOCH"
    # the commander sends its last command again with the new epoch: not run twice
    again = after.receive(_cmd(3, "22222222", key), 1.0, state, "a")
    assert isinstance(again, Drop) and again.reason == "DUPLICATE"
    older = after.receive(_cmd(2, "22222222", key), 1.0, state, "a")
    assert not isinstance(older, Execute)
    # its next command runs
    assert isinstance(after.receive(_cmd(4, "22222222", key), 1.0, state, "a"), Execute)
    assert after.high_water_marks() == {SID: (4, 0)}


def test_the_marks_kept_are_bounded_with_a_key() -> None:
    core = ServerCore(key=KEY, max_sessions=2, max_marks=3)
    core.remember({f"{k:016x}": (k, k) for k in range(10)})
    assert list(core.high_water_marks()) == [f"{k:016x}" for k in (7, 8, 9)]


# --------------------------------------------------------- the command line


def _executor(*args: str) -> list[str]:
    return [sys.executable, "-m", "telegrasp.lab", "executor", "--no-video",
            "--bind", "127.0.0.1:0", *args]


def _refused(args: list[str], timeout: float = 120.0) -> str:
    out = subprocess.run(args, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 2, out
    assert "Traceback" not in out.stderr, out.stderr
    lines = [line for line in out.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, out.stderr
    return lines[0]


def test_the_command_line_refuses_a_truncated_file_and_one_of_another_scenario(
        held: dict, tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    store = StateStore(path, _made_for(ExecutorConfig()))
    store.write(Snapshot(held["idle"], _protocol()))
    good = path.read_bytes()
    path.write_bytes(good[:3000])
    line = _refused(_executor("--state", str(path)))
    assert line.startswith(f"error: state file {path} is truncated"), line
    path.write_bytes(good)
    other = tmp_path / "other.toml"
    other.write_text((SCENARIO_DIR / "default.toml").read_text().replace(
        "position_mm = [100, 0]", "position_mm = [110, 0]"))
    line = _refused(_executor("--state", str(path), "--scenario", str(other)))
    assert "was written for another world: scenario.objects[1].position_mm[0]" in line, line
    assert path.read_bytes() == good  # a refused file is left as it was
    line = _refused(_executor("--state-reset"))
    assert "--state-reset needs --state" in line


def test_state_reset_discards_a_bad_file_and_begins_a_new_world(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    path.write_text('{"format": "telegrasp-executor-state", "vers')
    log = tmp_path / "executor.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(_executor("--state", str(path), "--state-reset"),
                                stdout=out, stderr=subprocess.STDOUT)
        try:
            t0 = time.monotonic()
            while "executor ready" not in log.read_text():
                assert proc.poll() is None, log.read_text()
                assert time.monotonic() - t0 < 120, log.read_text()
                time.sleep(0.1)
            proc.send_signal(signal.SIGINT)
            assert proc.wait(30) == 0, log.read_text()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    text = log.read_text()
    assert "discarded (--state-reset)" in text and "Traceback" not in text
    doc = StateStore(path, _made_for(ExecutorConfig())).load()
    assert doc is not None and not doc.world.facts.holding and doc.world.running is None
    gc = doc.world.facts.rest_target_mm
    assert gc is None or np.allclose(gc, (0.0, 0.0, 200.0), atol=1.0)
    assert doc.world.objects[CYLINDER].position[2] == pytest.approx(0.05, abs=0.002)
