"""``telegrasp bench soak``: its pieces in memory, and one short soak end to end.

The end-to-end test runs the real thing (executor process, commander, UDP,
video, the GUI recorder) for one run beside a CPU hog, about 75 s on the
2-core machine: marked slow, and ``realtime`` so that no other test shares the
CPU with its hog.  It checks the report's keys and that its values make sense,
and that the hog and the executor are gone afterwards; no timing thresholds.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import SimpleNamespace

import psutil
import pytest
from telegrasp.executor.robot.pybullet_robot import CLOCK_FORMAT, PhysicsClockLog
from telegrasp.lab.demo import DemoOptions
from telegrasp.lab.soak import (
    Hogs,
    SoakOptions,
    decision_latencies_s,
    physics_samples,
    realtime_factor,
    usage,
)


def _log(lines: list[tuple[float, float]]) -> str:
    noise = "13:30:00 INFO    telegrasp.executor.runner: executor ready: commands on ...\n"
    return noise + "".join(f"13:30:0{i % 10} INFO    telegrasp.executor.robot.pybullet_robot: "
                           + CLOCK_FORMAT % (sim, wall, 1.0) + "\n"
                           for i, (sim, wall) in enumerate(lines))


def test_physics_clock_lines_give_the_real_time_factor():
    # 1 s of wall per line; the physics loses half a second in the third interval
    samples = physics_samples(_log([(0.0, 100.0), (1.0, 101.0), (2.0, 102.0), (2.5, 103.0),
                                    (3.5, 104.0)]))
    assert samples == [(0.0, 100.0), (1.0, 101.0), (2.0, 102.0), (2.5, 103.0), (3.5, 104.0)]
    rtf = realtime_factor(samples)
    assert rtf["mean"] == pytest.approx(3.5 / 4.0)
    assert rtf["min"] == pytest.approx(0.5)
    assert rtf["sim_s"] == pytest.approx(3.5) and rtf["wall_s"] == pytest.approx(4.0)
    # only the samples inside the session count
    assert realtime_factor(samples, 101.0, 102.5)["mean"] == pytest.approx(1.0)
    assert realtime_factor(samples, 105.0)["mean"] is None
    assert realtime_factor([])["min"] is None


def test_decision_latency_is_send_minus_the_decoded_windows_end():
    # trials with their decision time and window end: the first two sent a command at
    # their decision's time, the third decided nothing that was sent, the fourth nothing
    trials = [SimpleNamespace(decided_at=11.0, window_end=10.89),
              SimpleNamespace(decided_at=20.7, window_end=20.64),
              SimpleNamespace(decided_at=31.0, window_end=30.14),
              SimpleNamespace(decided_at=None, window_end=None)]
    result = SimpleNamespace(trials=trials, commands=[
        SimpleNamespace(t=11.0), SimpleNamespace(t=15.0), SimpleNamespace(t=20.7)])
    assert decision_latencies_s(result) == pytest.approx([11.0 - 10.89, 20.7 - 20.64])


def test_the_executors_physics_clock_log_is_what_the_soak_reads(caplog):
    """PhysicsClockLog writes a line every period of wall time; physics_samples reads it."""
    import logging

    caplog.set_level(logging.INFO, logger="telegrasp.executor.robot.pybullet_robot")
    clock = PhysicsClockLog(1.0, 0.0, 100.0)
    for k in range(1, 41):  # 4 s of wall time in 0.1 s ticks, the physics at half speed
        clock.tick(0.05 * k, 100.0 + 0.1 * k)
    samples = physics_samples(caplog.text)
    assert len(samples) == 4
    assert realtime_factor([(0.0, 100.0), *samples])["mean"] == pytest.approx(0.5, abs=0.02)
    quiet = PhysicsClockLog(0.0, 0.0, 0.0)  # 0: never
    caplog.clear()
    quiet.tick(100.0, 100.0)
    assert caplog.text == ""


def test_hogs_run_until_stopped_and_leave_nothing():
    me = psutil.Process()
    with Hogs(2) as hogs:
        pids = hogs.pids
        assert len(pids) == 2
        assert {p.pid for p in me.children()} >= set(pids)
        assert all(p.poll() is None for p in hogs.procs)
    assert all(p.poll() is not None for p in hogs.procs)
    assert not {p.pid for p in me.children()} & set(pids)
    with Hogs(0) as none:
        assert none.pids == [] and none.cpu_share() is None


def test_usage_counts_a_process_and_its_children():
    me = usage()
    assert me["rss_mb"] > 0 and me["fds"] > 0 and me["processes"] == 1
    with Hogs(1):
        assert usage(os.getpid(), children=True)["processes"] >= 2


@pytest.mark.parametrize("bad", [dict(minutes=-1.0), dict(hogs=-1), dict(max_runs=0),
                                 dict(physics_every_s=0.0)])
def test_options_are_checked(bad, tmp_path):
    args = dict(minutes=1.0, hogs=0, demo=DemoOptions(out=tmp_path)) | bad
    with pytest.raises(ValueError, match=next(iter(bad))):
        SoakOptions(**args)


def _ordered(stats: dict, keys: tuple[str, ...]) -> bool:
    values = [stats[k] for k in keys]
    return values == sorted(values)


@pytest.mark.slow
@pytest.mark.realtime
def test_a_short_soak_reports_every_figure_and_leaves_no_process(tmp_path: Path):
    from telegrasp.lab.cli import app
    from typer.testing import CliRunner

    me = psutil.Process()
    before = {p.pid for p in me.children(recursive=True)}
    path = tmp_path / "soak.json"
    out = CliRunner().invoke(app, ["bench", "soak", "--minutes", "0.5", "--hog", "1",
                                   "--max-s", "30", "--out", str(tmp_path / "soak"),
                                   "--json", str(path)])
    assert out.exit_code == 0, out.output
    r = json.loads(path.read_text())
    assert json.loads(out.stdout.strip().splitlines()[-1]) == r  # the last line is the JSON

    for key in ("tasks", "heartbeat_gap_ms", "gui_missed_share", "decision_latency_ms",
                "decision_latency_def", "video_latency_ms", "realtime_factor",
                "rss_growth_mb", "fd_growth", "runs", "machine"):
        assert key in r, key
    assert r["tasks"]["run"] >= 1 and 0 <= r["tasks"]["succeeded"] <= r["tasks"]["run"]
    assert len(r["runs"]) == r["tasks"]["run"]
    assert r["hogs"] == 1

    hb = r["heartbeat_gap_ms"]
    assert hb["n"] > 0 and hb["p50"] > 0 and _ordered(hb, ("p50", "p99", "max"))
    assert 0.0 <= r["gui_missed_share"] <= 1.0 and r["gui_frames"]["presented"] > 0
    dec = r["decision_latency_ms"]
    assert dec["n"] > 0 and dec["p50"] >= 0 and _ordered(dec, ("p50", "p99", "max"))
    vid = r["video_latency_ms"]
    assert vid["n"] > 0 and vid["p50"] > 0 and _ordered(vid, ("p50", "p95", "p99", "max"))
    assert r["realtime_factor"] > 0 and 0 < r["realtime_factor_min"] <= r["realtime_factor"]
    for side in ("commander", "executor"):
        assert isinstance(r["rss_growth_mb"][side], float)
        assert isinstance(r["fd_growth"][side], int)
    assert r["machine"]["cpus"] == os.cpu_count()
    assert len(r["machine"]["load_average_start"]) == 3

    run = r["runs"][0]
    for key in ("success", "completion_s", "heartbeat_gap_ms", "gui_missed_share",
                "decision_latency_ms", "video_latency_ms", "realtime_factor", "commander",
                "executor"):
        assert key in run, key
    assert run["executor_exit"] == 0 and run["executor"]["processes"] >= 2

    # the hog and the executor are gone, none of this process's children is left
    left = [p for p in me.children(recursive=True) if p.pid not in before]
    left = [p for p in left if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
    assert not left, [" ".join(p.cmdline()) for p in left]
