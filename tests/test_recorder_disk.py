"""The XDF recorder on a failing disk: the file stays readable, nothing is appended to garbage.

A write that fails half way (a full disk, a file size limit, a filesystem
remounted read-only) must not leave a half chunk that a later, successful
write appends to: pyxdf would read garbage from there on and lose streams.
Covered with a real file size limit (RLIMIT_FSIZE, in a subprocess), a real
full tmpfs (root only) and a simulated read-only remount (a real one is
refused with EBUSY while the recording is open for writing, so the os calls
fail instead); plus the commander's GUI status line, which must say that the
recording fails.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from telegrasp.shared.recorder import SessionRecorder, StreamInfo

pyxdf = pytest.importorskip("pyxdf", reason="pyxdf (extra: xdf) reads the recordings back")
ROOT = Path(__file__).resolve().parents[1]
RATE = 250
N_CH = 8


def _load(path: Path, caplog: pytest.LogCaptureFixture) -> dict:
    """pyxdf's streams by name; fails when pyxdf had to skip corrupt bytes."""
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="pyxdf"):
        streams, _ = pyxdf.load_xdf(str(path), synchronize_clocks=False,
                                    dejitter_timestamps=False)
    complaints = [r.getMessage() for r in caplog.records
                  if r.name.startswith("pyxdf") and r.levelno >= logging.WARNING]
    assert not complaints, f"pyxdf found a damaged file: {complaints}"
    return {s["info"]["name"][0]: s for s in streams}


def _second(k: int) -> np.ndarray:
    """Timestamps of second ``k`` of EEG: k + i / RATE."""
    return k + np.arange(RATE) / RATE


def _check_prefix(s: dict, seconds: int) -> None:
    """The first ``seconds`` seconds are there, exactly, and nothing else."""
    t = s["EEG"]["time_stamps"]
    np.testing.assert_array_equal(t, np.concatenate([_second(k) for k in range(seconds)]))
    values = s["EEG"]["time_series"]
    np.testing.assert_array_equal(values[:, 0], np.repeat(np.arange(seconds), RATE))
    assert [row[0] for row in s["Markers"]["time_series"]] == [f"tick {k}" for k in range(seconds)]


WRITER = textwrap.dedent(
    """
    import json, logging, resource, signal, sys
    import numpy as np
    from telegrasp.shared.recorder import SessionRecorder, StreamInfo
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    # a write past the limit then fails with EFBIG (as a full disk fails with ENOSPC)
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    path, (limit, seconds, free_at) = sys.argv[1], map(int, sys.argv[2:5])
    rec = SessionRecorder(path, flush_s=600.0)  # flushed below, once per second of data
    e = rec.add_stream(StreamInfo("EEG", "EEG", 8, 250.0, "float32"))
    m = rec.add_stream(StreamInfo("Markers", "Markers", 1, 0.0, "string"))
    _, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    failures, raised = [], 0
    for k in range(seconds):
        if k == free_at:  # the disk has room again
            resource.setrlimit(resource.RLIMIT_FSIZE, (hard, hard))
        rec.push(e, np.full((250, 8), k, np.float32), k + np.arange(250) / 250.0)
        rec.marker(m, f"tick {k}", k + 0.5)
        try:
            rec.flush()
        except OSError:
            raised += 1
        failures.append(getattr(rec, "failure", None))
    try:
        rec.close()
    except OSError:
        raised += 1
    print(json.dumps({"failures": failures, "raised": raised}), flush=True)
    """
)


def _run_writer(path: Path, limit: int, seconds: int, free_at: int) -> tuple[dict, str]:
    r = subprocess.run([sys.executable, "-c", WRITER, str(path), str(limit), str(seconds),
                        str(free_at)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1]), r.stderr


def test_a_file_size_limit_loses_nothing_once_the_disk_has_room_again(tmp_path, caplog):
    # One second of data is ~10.3 kB: seconds 0-4 fit below 60 kB, 5-11 fail
    # (the first of them half way), then the limit is lifted.
    path = tmp_path / "limit.xdf"
    out, stderr = _run_writer(path, 60_000, 16, 12)
    s = _load(path, caplog)
    _check_prefix(s, 16)  # every second, in order, with sane timestamps; markers intact
    assert s["EEG"]["footer"]["info"]["sample_count"][0] == str(16 * RATE)
    failing = out["failures"][5:12]
    assert all(f and "too large" in f.lower() for f in failing), out["failures"]
    assert out["failures"][:5] == [None] * 5 and out["failures"][12:] == [None] * 4
    assert out["raised"] == 0  # reported, not raised into the caller's loop
    errors = [ln for ln in stderr.splitlines() if ln.startswith("ERROR")]
    assert len(errors) == 1, stderr  # logged once, not once per retry
    assert "File too large" in errors[0]


def test_a_disk_that_stays_full_keeps_the_file_readable_to_its_last_whole_chunk(tmp_path,
                                                                                   caplog):
    path = tmp_path / "full.xdf"
    out, stderr = _run_writer(path, 60_000, 10, 10**6)
    assert path.stat().st_size <= 60_000
    s = _load(path, caplog)
    _check_prefix(s, 5)  # the seconds written before the limit, nothing half written after
    assert out["failures"][-1] and "too large" in out["failures"][-1].lower()
    assert out["raised"] == 0
    assert "lost" in stderr  # close says what it could not write


class FailingDisk:
    """Fault injection for one file's descriptor: ``os`` calls fail while ``read_only``.

    Going read-only in the middle of a write lets that write put half its bytes
    on disk first, as a remount (or a full disk) in the middle of a large write does.
    """

    def __init__(self, monkeypatch: pytest.MonkeyPatch, path: Path) -> None:
        self.path = str(path)
        self.read_only = False
        self._half_written = False
        self.calls = 0
        self._real = {name: getattr(os, name) for name in ("write", "pwrite", "ftruncate",
                                                             "fsync")}
        for name in self._real:
            monkeypatch.setattr(os, name, self._wrap(name))

    def go_read_only(self) -> None:
        self.read_only, self._half_written = True, False

    def _ours(self, fd: int) -> bool:
        try:
            return os.readlink(f"/proc/self/fd/{fd}") == self.path
        except OSError:
            return False

    def _wrap(self, name: str):
        real = self._real[name]

        def call(fd, *args):
            if self.read_only and self._ours(fd):
                self.calls += 1
                if name in ("write", "pwrite") and not self._half_written:
                    self._half_written = True
                    data = bytes(args[0])
                    return real(fd, data[: max(1, len(data) // 2)], *args[1:])
                raise OSError(errno.EROFS, os.strerror(errno.EROFS))
            return real(fd, *args)

        return call


def test_a_read_only_remount_in_mid_write_is_undone_and_retried(tmp_path, monkeypatch, caplog):
    path = tmp_path / "ro.xdf"
    disk = FailingDisk(monkeypatch, path)
    rec = SessionRecorder(path, flush_s=600.0)
    e = rec.add_stream(StreamInfo("EEG", "EEG", N_CH, float(RATE), "float32"))
    m = rec.add_stream(StreamInfo("Markers", "Markers", 1, 0.0, "string"))
    failures = []
    with caplog.at_level(logging.INFO, logger="telegrasp.shared.recorder"):
        for k in range(12):
            if k == 3:
                disk.go_read_only()
            if k == 8:
                disk.read_only = False  # remounted read-write
            rec.push(e, np.full((RATE, N_CH), k, np.float32), _second(k))
            rec.marker(m, f"tick {k}", k + 0.5)
            try:
                rec.flush()
            except OSError:
                pass
            failures.append(getattr(rec, "failure", None))
        rec.close()
    errors = [r.getMessage() for r in caplog.records if r.name == "telegrasp.shared.recorder"
              and r.levelno >= logging.ERROR]
    assert disk.calls > 5  # the disk really refused a few times
    _check_prefix(_load(path, caplog), 12)
    assert all(f and "read-only" in f.lower() for f in failures[3:8]), failures
    assert failures[:3] == [None] * 3 and failures[8:] == [None] * 4
    assert len(errors) == 1, errors


def test_a_full_tmpfs_then_freed_space_loses_nothing(tmp_path, caplog):
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs (a real full disk) needs root")
    disk = tmp_path / "disk"
    disk.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(disk)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        path = disk / "s.xdf"
        filler = disk / "filler"
        fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o644)
        try:
            while os.write(fd, b"\0" * 4096):
                pass
        except OSError:  # full
            pass
        finally:
            os.close(fd)
        os.truncate(filler, filler.stat().st_size - 40 * 1024)  # ~40 kB left: 3 seconds
        rec = SessionRecorder(path, flush_s=600.0)
        e = rec.add_stream(StreamInfo("EEG", "EEG", N_CH, float(RATE), "float32"))
        m = rec.add_stream(StreamInfo("Markers", "Markers", 1, 0.0, "string"))
        failures = []
        for k in range(10):
            if k == 7:
                filler.unlink()
            rec.push(e, np.full((RATE, N_CH), k, np.float32), _second(k))
            rec.marker(m, f"tick {k}", k + 0.5)
            try:
                rec.flush()
            except OSError:
                pass
            failures.append(getattr(rec, "failure", None))
        rec.close()
        _check_prefix(_load(path, caplog), 10)
        assert any(f and "no space" in f.lower() for f in failures), failures
        assert failures[-1] is None
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)  # -l: even if busy


def test_memory_is_bounded_while_the_disk_refuses_and_markers_are_kept(tmp_path, monkeypatch,
                                                                      caplog):
    path = tmp_path / "bounded.xdf"
    disk = FailingDisk(monkeypatch, path)
    # about 4 s of 8-channel EEG fit in 48 kB of pending samples
    rec = SessionRecorder(path, flush_s=600.0, max_pending_bytes=48_000)
    e = rec.add_stream(StreamInfo("EEG", "EEG", N_CH, float(RATE), "float32"))
    m = rec.add_stream(StreamInfo("Markers", "Markers", 1, 0.0, "string"))
    disk.go_read_only()
    for k in range(20):
        rec.push(e, np.full((RATE, N_CH), k, np.float32), _second(k))
        rec.marker(m, f"tick {k}", k + 0.5)
        rec.flush()
    assert rec.failure and "dropped" in rec.failure
    disk.read_only = False
    rec.close()
    assert rec.failure and "dropped" in rec.failure  # the loss stays reported
    s = _load(path, caplog)
    kept = s["EEG"]["time_stamps"]
    assert 2 * RATE <= len(kept) <= 5 * RATE
    newest = np.concatenate([_second(k) for k in range(20)])[-len(kept):]
    np.testing.assert_array_equal(kept, newest)  # the oldest went, what is kept is whole
    assert [row[0] for row in s["Markers"]["time_series"]] == [f"tick {k}" for k in range(20)]


def test_the_commander_gui_says_that_the_recording_fails(tmp_path, monkeypatch):
    import asyncio

    from robot_double import RecordingRobot
    from telegrasp.commander.config import CommanderConfig
    from telegrasp.commander.gui.runner import Scene
    from telegrasp.commander.gui.thread import GuiThread
    from telegrasp.commander.loop import LoopConfig, run_commander
    from telegrasp.protocol.aio import start_server
    from telegrasp.protocol.config import NetworkConfig

    key = b"0123456789abcdef0123"
    record = tmp_path / "rec"
    disk = FailingDisk(monkeypatch, record / "session.xdf")
    shown: list[str] = []
    set_scene = GuiThread.set_scene

    def spy(self, scene):
        if isinstance(scene, Scene) and scene.status:
            shown.append(scene.status)
        return set_scene(self, scene)

    monkeypatch.setattr(GuiThread, "set_scene", spy)

    async def main():
        robot = RecordingRobot()
        server = await start_server(robot, "127.0.0.1", 0, NetworkConfig(), key)
        cfg = CommanderConfig.model_validate({
            "executor": f"127.0.0.1:{server.address[1]}",
            "decoder": {"method": "cca", "steps_s": [1.0]},
            "gui": {"width": 320, "height": 180},
        })
        stop = asyncio.Event()

        async def fail_then_stop():
            await asyncio.sleep(1.0)
            disk.go_read_only()
            t0 = time.monotonic()
            while time.monotonic() - t0 < 20 and not any("recording failed" in s for s in shown):
                await asyncio.sleep(0.1)
            await asyncio.sleep(0.3)
            disk.read_only = False
            stop.set()

        try:
            watcher = asyncio.ensure_future(fail_then_stop())
            await run_commander(cfg, key, loop_config=LoopConfig(gaze_s=1.0), use_video=False,
                                record_dir=record, stop=stop, max_s=30.0)
            await watcher
        finally:
            server.close()
            robot.close()

    asyncio.run(main())
    failed = [s for s in shown if "recording failed" in s]
    assert failed, shown
    assert "recording failed: Read-only file system" in failed[0].splitlines()
