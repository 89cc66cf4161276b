"""``telegrasp bench soak``: the live demo back to back, under CPU load, measured.

Each run is one :func:`telegrasp.lab.demo.run_session` with the demo's
settings (a real executor process on loopback UDP and TCP, the commander in
this process: virtual subject, TDCA with dynamic stopping, the software-vsync
GUI with its recorder, the video receiver, a simulated operator who takes the
object to its box).  Runs follow each other until ``minutes`` have passed (a
run that has begun is finished), while ``hogs`` CPU-bound processes (Python
spinning on integer arithmetic, started and killed here) compete for the
cores.  The first run calibrates the virtual subject in simulated time, the
others reuse its file; every run writes into the same folder, so the disk
holds one run's recordings whatever the soak's length.

What each run reports, and over all runs:

``heartbeat_gap_ms``
    Time between consecutive heartbeats the commander's command client sent,
    on its core's clock (:class:`telegrasp.protocol.client_core.HeartbeatGaps`);
    the nominal gap is ``[network] heartbeat_s``.
``gui_missed_share``
    Missed flips / (presented + missed) of the software-vsync GUI
    (``SessionResult.frames`` and ``dropped_frames``).
``decision_latency_ms``
    :data:`DECISION_LATENCY_DEF`.
``video_latency_ms``
    Capture at the executor to decoded at the commander, every frame the
    commander's receiver decoded (its frame listener).
``realtime_factor``
    The executor's paced physics: simulated seconds per wall second, from
    its physics clock logged every ``physics_every_s``, while the task ran
    (first onset to the session's end; 1.0: keeping real time; below: the
    physics fell behind).  ``realtime_factor_min`` is the lowest over one
    logging interval.
``rss_growth_mb``, ``fd_growth``
    Commander: this process after the first run vs after the last.  The
    executor is a new process each run (the scene starts afresh), so its
    figure compares the last run's executor with the first's, each measured
    at the end of its session, before it is stopped, with its child processes
    (the video encoder) counted in.

The figures come from the session's own result (the command client's
heartbeat gaps, the video latencies, each trial's decision time and window
end: :class:`~telegrasp.commander.loop.SessionResult`) and the executor's log,
in which it writes its physics clock every ``physics_every_s``
(``[executor.robot] clock_log_s``, set through the environment).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import psutil
from telegrasp.shared.stats import percentiles

if TYPE_CHECKING:  # imported where used: the executor started through this module needs none
    from telegrasp.lab.demo import DemoOptions, DemoRun, ExecutorProcess

log = logging.getLogger("telegrasp.lab.soak")

#: The environment variable that sets the executor's physics-clock log period.
CLOCK_LOG_ENV = "TELEGRASP_EXECUTOR__ROBOT__CLOCK_LOG_S"
#: What a CPU hog runs: integer arithmetic for ever, no memory, no I/O.
HOG_CODE = "x = 1\nwhile True:\n    x = (x * 1103515245 + 12345) % 2147483648\n"
#: Runs in a row that may fail to start before the soak gives up.
MAX_FAILED_STARTS = 2

DECISION_LATENCY_DEF = (
    "for every trial whose decision sent a command: the time the session handed the "
    "command to the command client (CommandRecord.t) minus the end of the EEG window the "
    "decoder decided on (TrialRecord.onset, the onset frame's flip, + the decoder's "
    "latency_s + that window's length); both on the commander's clock. It covers the EEG "
    "chunking and pump, the event loop's wake-up and the decoding; the datagram leaves on "
    "the client task's next turn (bench protocol measures the link)."
)
REALTIME_FACTOR_DEF = (
    "the executor's paced physics thread: simulated s / wall s between its first and last "
    "physics-clock line (logged every physics_every_s) from the run's first trial onset to "
    "the session's end, summed over the runs (1.0 keeps real time); realtime_factor_min: "
    "the lowest over one logging interval"
)


@dataclass
class SoakOptions:
    """What ``telegrasp bench soak`` runs (the CLI's options).

    ``demo`` holds the per-run settings (the demo's defaults); its ``out`` is
    the soak's folder and its ``calibration`` the file every run uses (None:
    the first run calibrates).
    """

    minutes: float
    hogs: int
    demo: DemoOptions
    #: At most this many runs (None: as many as ``minutes`` allow).
    max_runs: int | None = None
    #: How often the executor logs its physics clock, s.
    physics_every_s: float = 1.0

    def __post_init__(self) -> None:
        if not self.minutes >= 0:
            raise ValueError(f"minutes must be >= 0, got {self.minutes}")
        if self.hogs < 0:
            raise ValueError(f"hogs must be >= 0, got {self.hogs}")
        if self.max_runs is not None and self.max_runs < 1:
            raise ValueError(f"max_runs must be >= 1, got {self.max_runs}")
        if not self.physics_every_s > 0:
            raise ValueError(f"physics_every_s must be > 0, got {self.physics_every_s}")


# -- the load ------------------------------------------------------------------------------


class Hogs:
    """``n`` CPU-bound Python processes, killed by :meth:`stop` (and by the kernel if this
    process dies: :func:`~telegrasp.lab.demo.die_with_parent`)."""

    def __init__(self, n: int) -> None:
        from telegrasp.lab.demo import die_with_parent

        self.procs: list[subprocess.Popen[bytes]] = []
        try:
            for _ in range(n):
                self.procs.append(subprocess.Popen(
                    [sys.executable, "-c", HOG_CODE], stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                    preexec_fn=die_with_parent()))
        except BaseException:
            self.stop()
            raise
        self._t0 = time.monotonic()

    @property
    def pids(self) -> list[int]:
        """The hogs' process ids."""
        return [p.pid for p in self.procs]

    def cpu_s(self) -> float:
        """CPU seconds the hogs have used so far (those still running)."""
        total = 0.0
        for p in self.procs:
            with contextlib.suppress(psutil.Error):
                t = psutil.Process(p.pid).cpu_times()
                total += t.user + t.system
        return total

    def cpu_share(self) -> float | None:
        """CPU the hogs used per wall second since they started, in cores (None: none)."""
        wall = time.monotonic() - self._t0
        return round(self.cpu_s() / wall, 3) if self.procs and wall > 0 else None

    def stop(self) -> None:
        """Kill and reap every hog."""
        for p in self.procs:
            if p.poll() is None:
                p.kill()
        for p in self.procs:
            p.wait()

    def __enter__(self) -> Hogs:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def decision_latencies_s(result: Any) -> list[float]:
    """Window end -> command handed to the client, s, per decision that sent a command.

    Parameters
    ----------
    result : SessionResult
        Its trials' decision times and window ends (``TrialRecord.decided_at``,
        ``window_end``) and its commands' send times (``CommandRecord.t``): a
        decision's command is handed over at the decision's own time.
    """
    sent = {c.t for c in result.commands}
    return [t.decided_at - t.window_end for t in result.trials
            if t.decided_at is not None and t.window_end is not None and t.decided_at in sent]


# -- the executor's physics clock ------------------------------------------------------------


def physics_samples(text: str) -> list[tuple[float, float]]:
    """(simulated s, wall s) of every physics-clock line in an executor's log."""
    from telegrasp.executor.robot.pybullet_robot import CLOCK_LINE

    return [(float(m["sim"]), float(m["wall"])) for m in CLOCK_LINE.finditer(text)]


def realtime_factor(samples: list[tuple[float, float]], start: float = -math.inf,
                    end: float = math.inf) -> dict[str, float | None]:
    """Simulated / wall seconds over ``samples`` (``sim_s``, ``wall_s``, ``mean``) and the
    lowest ratio between consecutive samples (``min``); None where fewer than two.

    Only the samples whose wall time lies in [``start``, ``end``] count.
    """
    samples = [(sim, wall) for sim, wall in samples if start <= wall <= end]
    if len(samples) < 2:
        return {"sim_s": None, "wall_s": None, "mean": None, "min": None}
    sim = samples[-1][0] - samples[0][0]
    wall = samples[-1][1] - samples[0][1]
    steps = [(s1 - s0) / (w1 - w0) for (s0, w0), (s1, w1) in zip(samples, samples[1:], strict=False)
             if w1 > w0]
    return {"sim_s": sim, "wall_s": wall, "mean": sim / wall if wall > 0 else None,
            "min": min(steps) if steps else None}


# -- processes, figures ----------------------------------------------------------------------


def usage(pid: int | None = None, children: bool = False) -> dict[str, float | int]:
    """``rss_mb``, ``fds`` (and ``threads``, ``processes``) of a process (default: this
    one), with its descendants' added when ``children``."""
    proc = psutil.Process(pid)
    procs = [proc, *(proc.children(recursive=True) if children else [])]
    rss = fds = threads = n = 0
    for p in procs:
        with contextlib.suppress(psutil.Error):
            rss += p.memory_info().rss
            fds += p.num_fds()
            threads += p.num_threads()
            n += 1
    return {"rss_mb": round(rss / 2**20, 2), "fds": fds, "threads": threads, "processes": n}


def _stats_ms(values_s: list[float] | np.ndarray, qs: tuple[int, ...],
              max_s: float | None = None) -> dict[str, float | int] | None:
    arr = np.asarray(values_s, float) * 1e3
    if arr.size == 0:
        return None
    out: dict[str, float | int] = dict(percentiles(arr, qs, digits=2))
    out["max"] = round(float(arr.max() if max_s is None else max_s * 1e3), 2)
    out["n"] = int(arr.size)
    return out


def _round(x: float | None, digits: int = 4) -> float | None:
    return None if x is None or not math.isfinite(x) else round(x, digits)


@dataclass
class RunFigures:
    """One run's raw figures (kept for the totals) and its record for the report."""

    record: dict[str, Any]
    heartbeat_gaps_s: np.ndarray
    heartbeat_max_s: float
    decision_s: np.ndarray
    video_ms: np.ndarray
    frames: int = 0
    missed: int = 0
    physics: dict[str, float | None] = field(default_factory=dict)
    commander: dict[str, float | int] = field(default_factory=dict)
    executor: dict[str, float | int] | None = None


def run_figures(index: int, run: DemoRun,
                executor_use: dict[str, float | int] | None) -> RunFigures:
    """The figures of one ended run."""
    s = run.summary()
    res = run.result
    # the session's clock is perf_counter; the command client's and the executor's
    # physics clock are monotonic (the same clock on Linux; the offset covers the others)
    offset = time.monotonic() - time.perf_counter()
    hb = res.heartbeats
    gaps = np.asarray(hb.gaps() if hb is not None else [], float)
    hb_max = hb.max_s if hb is not None else 0.0
    hb_max_at = None if hb is None or hb.max_at is None else \
        round(hb.max_at - (res.started + offset), 2)
    decisions = np.asarray(decision_latencies_s(res), float)
    video = np.asarray(res.video_latency_s, float) * 1e3
    task_start = min((t.onset for t in res.trials), default=res.started)
    physics = realtime_factor(physics_samples(run.executor_log.read_text(errors="replace")),
                              task_start + offset, res.ended + offset)
    commander = usage()
    shown = res.frames + res.dropped_frames
    record = {
        "run": index,
        "success": s["success"],
        "outcome": s["outcome"],
        "completion_s": s["completion_s"],
        "session_s": s["session_s"],
        "trials": s["trials"],
        "commands": s["commands"],
        "wrong_decisions": s["wrong_decisions"],
        "calibration_s": s["calibration_s"],
        "executor_start_s": s["executor_start_s"],
        "executor_exit": s["executor_exit"],
        "heartbeat_gap_ms": _stats_ms(gaps, (50, 99), hb_max),
        "heartbeat_gap_max_at_s": hb_max_at,
        # status lines that said so (each change of the status line is one)
        "executor_lost": sum("executor lost" in st for st in res.status_seen),
        "waited_s": s["waited_s"],
        "gui_frames": {"presented": res.frames, "missed": res.dropped_frames,
                       "recorder_dropped": res.recorder_dropped_frames},
        "gui_missed_share": round(res.dropped_frames / shown, 5) if shown else None,
        "decision_latency_ms": _stats_ms(decisions, (50, 99)),
        "video_latency_ms": _stats_ms(video / 1e3, (50, 95, 99)),
        "realtime_factor": _round(physics["mean"]),
        "realtime_factor_min": _round(physics["min"]),
        "commander": commander,
        "executor": executor_use,
    }
    return RunFigures(record, gaps, hb_max, decisions, video, res.frames, res.dropped_frames,
                      physics, commander, executor_use)


def machine_facts() -> dict[str, Any]:
    """CPU count and model, memory, load average now, platform and Python."""
    model = None
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return {
        "cpus": os.cpu_count(),
        "physical_cores": psutil.cpu_count(logical=False),
        "cpu_model": model,
        "memory_gib": round(psutil.virtual_memory().total / 2**30, 1),
        "load_average_start": [round(v, 2) for v in os.getloadavg()],
        "platform": platform.platform(),
        "python": platform.python_version(),
    }


def _growth(first: dict[str, Any] | None, last: dict[str, Any] | None, key: str,
            digits: int = 2) -> float | int | None:
    if first is None or last is None:
        return None
    return round(last[key] - first[key], digits)


def totals(figures: list[RunFigures]) -> dict[str, Any]:
    """The report's figures over all runs."""
    def cat(name: str) -> np.ndarray:
        parts = [getattr(f, name) for f in figures]
        return np.concatenate(parts) if parts else np.zeros(0)

    frames = sum(f.frames for f in figures)
    missed = sum(f.missed for f in figures)
    sim = sum(f.physics.get("sim_s") or 0.0 for f in figures)
    wall = sum(f.physics.get("wall_s") or 0.0 for f in figures)
    mins = [m for f in figures if (m := f.physics.get("min")) is not None]
    executors = [f.executor for f in figures if f.executor is not None]
    ex_first, ex_last = (executors[0], executors[-1]) if executors else (None, None)
    cm_first, cm_last = (figures[0].commander, figures[-1].commander) if figures else \
        (None, None)
    hb_max = max((f.heartbeat_max_s for f in figures), default=None)
    return {
        "tasks": {"run": len(figures), "succeeded": sum(bool(f.record["success"])
                                                         for f in figures)},
        "heartbeat_gap_ms": _stats_ms(cat("heartbeat_gaps_s"), (50, 99), hb_max),
        "executor_lost": sum(f.record["executor_lost"] for f in figures),
        "gui_missed_share": round(missed / (frames + missed), 5) if frames + missed else None,
        "gui_frames": {"presented": frames, "missed": missed},
        "decision_latency_ms": _stats_ms(cat("decision_s"), (50, 99)),
        "decision_latency_def": DECISION_LATENCY_DEF,
        "video_latency_ms": _stats_ms(cat("video_ms") / 1e3, (50, 95, 99)),
        "realtime_factor": _round(sim / wall) if wall > 0 else None,
        "realtime_factor_min": _round(min(mins)) if mins else None,
        "realtime_factor_def": REALTIME_FACTOR_DEF,
        "rss_growth_mb": {"commander": _growth(cm_first, cm_last, "rss_mb"),
                          "executor": _growth(ex_first, ex_last, "rss_mb")},
        "fd_growth": {"commander": _growth(cm_first, cm_last, "fds", 0),
                      "executor": _growth(ex_first, ex_last, "fds", 0)},
        "resources": {
            "commander": {"after_first_run": cm_first, "end": cm_last},
            "executor": {"first_run_end": ex_first, "last_run_end": ex_last}},
    }


# -- the soak ------------------------------------------------------------------------------


def run_soak(opts: SoakOptions, progress: Callable[[str], None] | None = None
             ) -> dict[str, Any]:
    """Run the soak; returns its report (what ``--json`` writes)."""
    from telegrasp.lab.demo import run_session

    say = progress or (lambda s: None)
    machine = machine_facts()
    demo = opts.demo
    demo.out.mkdir(parents=True, exist_ok=True)
    figures: list[RunFigures] = []
    failed_starts: list[dict[str, Any]] = []
    in_a_row = 0
    heartbeat_s = None
    executor_end: list[dict[str, float | int]] = []

    def measure(ex: ExecutorProcess) -> None:
        with contextlib.suppress(psutil.Error):
            executor_end.append(usage(ex.proc.pid, children=True))
    env_key = CLOCK_LOG_ENV
    before = os.environ.get(env_key)
    os.environ[env_key] = f"{opts.physics_every_s:g}"  # the executor inherits it
    t0 = time.monotonic()
    say(f"soak: {opts.minutes:g} min with {opts.hogs} CPU hog(s) on {machine['cpus']} CPUs "
        f"(load average {machine['load_average_start'][0]})")
    hog_share = None
    try:
        with Hogs(opts.hogs) as hogs:
            while not figures or (time.monotonic() - t0 < opts.minutes * 60 and
                                  (opts.max_runs is None or len(figures) < opts.max_runs)):
                index = len(figures) + 1
                executor_end.clear()
                try:
                    run = run_session(demo, lambda s, i=index: say(f"run {i}: {s}"),
                                      before_stop=measure)
                except RuntimeError as exc:  # the executor did not start
                    failed_starts.append({"after_run": index - 1, "error": str(exc)[-500:]})
                    say(f"run {index}: did not start: {exc}")
                    in_a_row += 1
                    if in_a_row >= MAX_FAILED_STARTS:
                        break
                    continue
                in_a_row = 0
                f = run_figures(index, run, executor_end[0] if executor_end else None)
                figures.append(f)
                say(_line(f.record))
                heartbeat_s = run.config.network.heartbeat_s
                if demo.calibration is None and run.config.decoder.calibration:
                    demo = replace(demo, calibration=Path(run.config.decoder.calibration))
            hog_share = hogs.cpu_share()
    finally:
        if before is None:
            os.environ.pop(env_key, None)
        else:
            os.environ[env_key] = before
    machine["load_average_end"] = [round(v, 2) for v in os.getloadavg()]
    report: dict[str, Any] = {
        "minutes": opts.minutes,
        "hogs": opts.hogs,
        "hog_cpu_cores": hog_share,
        "wall_s": round(time.monotonic() - t0, 1),
        "settings": {
            "mode": demo.mode, "decoder": demo.decoder, "dynamic_stopping": True,
            "gaze_s": demo.gaze_s, "target_accuracy": demo.target_accuracy,
            "eeg": "virtual", "subject": demo.subject, "object": demo.object_name,
            "canvas": f"{demo.width}x{demo.height}", "recorder": True,
            "video_fps": demo.video_fps, "max_s": demo.max_s, "heartbeat_s": heartbeat_s,
            "physics_every_s": opts.physics_every_s},
        **totals(figures),
        "failed_starts": failed_starts,
        "machine": machine,
        "runs": [f.record for f in figures],
        "out": str(demo.out),
    }
    return report


def _line(r: dict[str, Any]) -> str:
    """One run's record for people."""
    def get(d: dict[str, Any] | None, k: str) -> Any:
        return None if d is None else d.get(k)

    done = f"done in {r['completion_s']} s" if r["success"] else f"FAILED ({r['outcome']})"
    return (f"run {r['run']}: {done}; heartbeat gap p99 {get(r['heartbeat_gap_ms'], 'p99')} "
            f"ms (max {get(r['heartbeat_gap_ms'], 'max')}), GUI missed "
            f"{r['gui_missed_share']}, decision latency p99 "
            f"{get(r['decision_latency_ms'], 'p99')} ms, video p95 "
            f"{get(r['video_latency_ms'], 'p95')} ms, real-time factor "
            f"{r['realtime_factor']} (min {r['realtime_factor_min']})")


def format_report(r: dict[str, Any]) -> str:
    """The report's headline figures for people."""
    def get(k: str, q: str) -> Any:
        return None if r[k] is None else r[k].get(q)

    return "\n".join([
        f"soak: {r['tasks']['succeeded']}/{r['tasks']['run']} tasks done in "
        f"{r['wall_s']} s with {r['hogs']} hog(s)",
        f"heartbeat gap p50/p99/max {get('heartbeat_gap_ms', 'p50')}/"
        f"{get('heartbeat_gap_ms', 'p99')}/{get('heartbeat_gap_ms', 'max')} ms; GUI missed "
        f"share {r['gui_missed_share']}",
        f"decision latency p50/p99 {get('decision_latency_ms', 'p50')}/"
        f"{get('decision_latency_ms', 'p99')} ms; video latency p50/p95/p99 "
        f"{get('video_latency_ms', 'p50')}/{get('video_latency_ms', 'p95')}/"
        f"{get('video_latency_ms', 'p99')} ms",
        f"real-time factor {r['realtime_factor']} (min {r['realtime_factor_min']}); RSS "
        f"growth {r['rss_growth_mb']} MB, fd growth {r['fd_growth']}",
    ])

