"""``telegrasp demo``: the whole system on one machine, no hardware, no display.

Two processes, as on two hosts: the executor (``telegrasp executor``, a
subprocess on free loopback ports, HMAC key shared through the environment)
and, in this process, the commander with a virtual subject whose gaze a
:class:`~telegrasp.commander.operator.SimulatedOperator` directs.  The run records the
GUI (lossless video and frame log) and the session (XDF: EEG, markers,
commands and replies, robot state) and ends when the operator has put the
object in its box (or given up, or the time limit passed, or the executor
died: then at once, with its exit status as the reason).

The executor and the processes it starts never outlive the demo: on Linux
the kernel kills the executor when the demo dies, however it dies (even
SIGKILL), and its encoder process ends when its pipe from the executor
closes; all of them run in a process group of their own, which the demo
clears when it stops the executor.

``mode="select"`` runs the object-selection mode instead
(:mod:`telegrasp.commander.select`, a :class:`~telegrasp.commander.operator.SelectOperator`): it
needs an executor that reports object candidates; one without the autonomous
mode reports none, nothing is sent and the operator reports the task failed.

Without a calibration file the virtual subject is first calibrated in
simulated time (the paper's session, a few seconds of computing), so the
phase-locked decoders and dynamic stopping can be used; ``--decoder cca``
needs no calibration.

:func:`run_demo` is :func:`run_session` (one session, its parts kept in a
:class:`DemoRun`) and its :meth:`DemoRun.summary`; ``telegrasp bench soak``
(:mod:`telegrasp.lab.soak`) runs sessions back to back through
:func:`run_session` and measures them.
"""

from __future__ import annotations

import asyncio
import ctypes
import logging
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

from telegrasp.commander.decoding.config import PAPER_DECODER
from telegrasp.commander.decoding.stopping import gaze_steps
from telegrasp.commander.gui.config import recorder_settings
from telegrasp.commander.loop import LoopConfig, SessionResult, run_commander
from telegrasp.commander.modes import MODES
from telegrasp.commander.operator import SelectOperator, SimulatedOperator, task_from_scenario
from telegrasp.commander.summary import format_summary as format_session_summary
from telegrasp.commander.summary import summary as session_summary

log = logging.getLogger(__name__)

#: Decoders that need no calibration file.
UNCALIBRATED = ("cca", "fbcca")
#: How often the demo checks that its executor still runs, s.
WATCH_S = 0.2
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def exit_description(code: int) -> str:
    """A child's exit status for people: ``signal 9`` or ``exit code 3`` (Popen's returncode)."""
    return f"signal {-code}" if code < 0 else f"exit code {code}"


def die_with_parent() -> Callable[[], None] | None:
    """A ``preexec_fn`` that has the kernel SIGKILL the child when this process dies (Linux).

    PR_SET_PDEATHSIG fires when the *thread* that forked the child ends, so the
    child must be started from a thread that outlives it (run_demo waits for it;
    the soak bench starts and kills its CPU hogs on one thread).
    Returns None where prctl is not available.
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl  # resolved here, not after the fork
    except (OSError, AttributeError):
        return None
    parent = os.getpid()

    def preexec() -> None:
        prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        if os.getppid() != parent:  # the parent died before prctl took effect
            os.kill(os.getpid(), signal.SIGKILL)

    return preexec


def free_port_pair(host: str = "127.0.0.1", tries: int = 50) -> int:
    """A port P with UDP P and TCP P + 1 both free on ``host`` (commands and video)."""
    for _ in range(tries):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
            u.bind((host, 0))
            port = int(u.getsockname()[1])
            if port >= 65535:
                continue
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as t:
                try:
                    t.bind((host, port + 1))
                except OSError:
                    continue
        return port
    raise OSError(f"no free UDP/TCP port pair on {host} after {tries} tries")


class ExecutorProcess:
    """``telegrasp executor`` in a child process, its log in a file.

    It is killed by the kernel if this process dies, and runs in a process
    group of its own (a Ctrl-C in the terminal reaches the demo only, which
    stops it in order; :meth:`stop` clears the group).

    Parameters
    ----------
    port : int
        UDP command port (video on ``port + 1``).
    key : bytes
        The pre-shared HMAC key (handed over in ``TELEGRASP_KEY``).
    log_path : Path
        Where its stderr goes.
    scenario : Path, optional
    env : mapping, optional
        Extra environment (``TELEGRASP_EXECUTOR__…`` settings).
    """

    def __init__(self, port: int, key: bytes, log_path: Path, scenario: Path | None = None,
                 env: dict[str, str] | None = None) -> None:
        self.port = port
        self.log_path = log_path
        cmd = [sys.executable, "-m", "telegrasp.lab", "executor", "--bind", f"127.0.0.1:{port}",
               "--log-level", "info"]
        if scenario is not None:
            cmd += ["--scenario", str(scenario)]
        child_env = {**os.environ, **(env or {}), "TELEGRASP_KEY": key.decode()}
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT,
                                     env=child_env, process_group=0,
                                     preexec_fn=die_with_parent())

    def wait_ready(self, timeout_s: float = 90.0) -> float:
        """Block until the executor logs that it listens; returns the seconds it took.

        Raises
        ------
        RuntimeError
            When it exits first or does not get ready in time (with its log's tail).
        """
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            text = self.log_path.read_text(errors="replace")
            if "executor ready" in text:
                return time.monotonic() - t0
            if self.proc.poll() is not None:
                raise RuntimeError(f"executor exited with {self.proc.returncode}:\n"
                                   + text[-2000:])
            time.sleep(0.1)
        raise RuntimeError(f"executor not ready after {timeout_s} s:\n"
                           + self.log_path.read_text(errors="replace")[-2000:])

    def stop(self, timeout_s: float = 20.0, group_grace_s: float = 2.0) -> int | None:
        """Ask it to stop (SIGINT, as Ctrl-C), kill it if it does not; returns its exit code.

        Whatever of its process group is still there ``group_grace_s`` later (the
        encoder process of an executor that was killed, say) is killed, so no
        port stays taken.
        """
        try:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGINT)
                try:
                    self.proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    log.warning("executor did not stop in %s s: killing it", timeout_s)
                    self.proc.kill()
                    self.proc.wait()
            self._clear_group(group_grace_s)
            return self.proc.returncode
        finally:
            self._log.close()

    def _clear_group(self, grace_s: float) -> None:
        # The grace lets the executor's children end on their own first (the
        # resource tracker then still frees the shared memory of a killed executor).
        deadline = time.monotonic() + grace_s
        try:
            while True:
                os.killpg(self.proc.pid, 0)  # raises once the group is empty
                if time.monotonic() > deadline:
                    log.warning("executor's processes left after it stopped: killing them")
                    os.killpg(self.proc.pid, signal.SIGKILL)
                    return
                time.sleep(0.05)
        except (ProcessLookupError, PermissionError):
            pass

    async def watch(self, stop: asyncio.Event) -> str:
        """Wait until the executor exits, then set ``stop``; returns why ("executor exited ...")."""
        while self.proc.poll() is None:
            await asyncio.sleep(WATCH_S)
        stop.set()
        return f"executor exited ({exit_description(self.proc.returncode)})"


@dataclass
class DemoOptions:
    """What ``telegrasp demo`` runs (the CLI's options)."""

    out: Path
    gaze_s: float = 2.0
    decoder: str = "tdca"
    calibration: Path | None = None
    object_name: str = "standing_cylinder"
    scenario: Path | None = None
    subject: int = 0
    seed: int = 0
    width: int = 640
    height: int = 360
    max_s: float = 300.0
    calibration_trials: int = 60
    video_fps: float = 15.0
    target_accuracy: float = 0.95
    mode: str = "substep"  # or "select": object selection, the executor grasps on its own
    record_gui: str = "compact"  # the GUI video: compact, lossless or off (commander's flag)
    #: Decode as Kim et al. 2023 did (PAPER_DECODER: CCA, a fixed 4 s gaze, no dynamic
    #: stopping, no stricter margin for the release), instead of decoder and gaze_s.
    paper: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r} is not one of {', '.join(MODES)}")


def calibrate_virtual(virtual: Any, path: Path, trials: int = 60) -> Path:
    """The paper's calibration session with the configured virtual subject, in simulated time.

    Parameters
    ----------
    virtual : VirtualSubjectConfig
        The subject the demo's EEG comes from (same preset, seed and index).
    path : Path
        The per-user file to write.
    """
    from telegrasp.commander import calibration as cal

    cfg = cal.CalibrationConfig(n_trials=trials, seed=virtual.seed)
    res, _ = cal.run_virtual_session(virtual.preset, virtual.population, virtual.seed,
                                     virtual.subject, cfg)
    cal.save(res, path)
    return path


@dataclass
class DemoRun:
    """One demo session, ended: what its summary is made of, for the demo and the benches."""

    opts: DemoOptions
    result: SessionResult
    operator: SimulatedOperator | SelectOperator
    #: The commander's settings (CommanderConfig).
    config: Any
    calibration_s: float
    executor_start_s: float
    #: The executor's exit code (Popen's returncode).
    executor_exit: int | None
    executor_log: Path
    #: Why the session failed whatever happened in it (the executor died), or None.
    failure: str | None = None

    def summary(self) -> dict[str, Any]:
        """The demo's summary (:func:`summary`): what ``telegrasp demo --json`` writes."""
        return summary(self.result, self.operator, self.opts, self.calibration_s,
                       self.executor_start_s, self.executor_exit, self.executor_log,
                       failure=self.failure, config=self.config)


def run_demo(opts: DemoOptions, progress: Any = None) -> dict[str, Any]:
    """Run the demo; returns the summary (what ``--json`` writes).

    Raises
    ------
    RuntimeError
        When the executor cannot be started.
    """
    return run_session(opts, progress).summary()


def run_session(opts: DemoOptions, progress: Any = None, *,
                before_stop: Callable[[ExecutorProcess], None] | None = None) -> DemoRun:
    """One demo session: calibrate if needed, start the executor, run the commander, stop.

    Parameters
    ----------
    opts : DemoOptions
    progress : callable, optional
        Called with a line for people at each stage.
    before_stop : callable, optional
        Called with the executor once the session has ended, before it is
        stopped (the soak bench measures its memory there).

    Raises
    ------
    RuntimeError
        When the executor cannot be started.
    """
    from telegrasp.commander.config import CommanderConfig
    from telegrasp.commander.gui.compositor import Compositor
    from telegrasp.shared.config import load_config

    say = progress or (lambda s: None)
    opts.out.mkdir(parents=True, exist_ok=True)
    from telegrasp.shared.scenario import SCENARIO_DIR

    scenario = opts.scenario or SCENARIO_DIR / "default.toml"
    task = task_from_scenario(scenario, opts.object_name)
    if opts.paper:
        opts = replace(opts, decoder=str(PAPER_DECODER["method"]),
                       gaze_s=float(PAPER_DECODER["steps_s"][-1]), calibration=None)
    calibration = opts.calibration
    t_cal = 0.0
    base = load_config(CommanderConfig, "commander", overrides={
        "eeg": {"source": "virtual", "virtual": {"subject": opts.subject, "seed": opts.seed}},
    })
    if calibration is None and opts.decoder not in UNCALIBRATED:
        calibration = opts.out / "calibration.npz"
        say(f"calibrating virtual subject {opts.subject} in simulated time "
            f"({opts.calibration_trials} trials) ...")
        t0 = time.perf_counter()
        if calibration.exists():
            calibration.unlink()
        calibrate_virtual(base.eeg.virtual, calibration, opts.calibration_trials)
        t_cal = time.perf_counter() - t0
    for old in ("session.xdf", "gui.mkv", "gui.framelog.csv"):
        (opts.out / old).unlink(missing_ok=True)
    port = free_port_pair()
    # base64, not hex: a key needs 16 distinct bytes, and 32 hex digits rarely have them
    key = secrets.token_urlsafe(32).encode()
    cfg = load_config(CommanderConfig, "commander", overrides={
        "executor": f"127.0.0.1:{port}",
        "eeg": {"source": "virtual", "virtual": {"subject": opts.subject, "seed": opts.seed}},
        "decoder": dict(PAPER_DECODER) if opts.paper else {
            "method": opts.decoder, "steps_s": gaze_steps(opts.gaze_s),
            "calibration": str(calibration) if calibration else None,
            "dynamic": True, "target_accuracy": opts.target_accuracy},
        "gui": {"width": opts.width, "height": opts.height},
        "recorder": recorder_settings(opts.record_gui),
    })
    say(f"starting the executor on udp://127.0.0.1:{port} (video tcp {port + 1}) ...")
    ex = ExecutorProcess(port, key, opts.out / "executor.log", scenario,
                         env={"TELEGRASP_EXECUTOR__VIDEO__FPS": f"{opts.video_fps:g}"})
    try:
        t_ready = ex.wait_ready()
        say(f"executor ready in {t_ready:.1f} s; task: {task.object_name} to the "
            f"{task.box_name} box ({task.posture.name.lower()}, grip level {task.level})")
        table = Compositor(cfg.gui).table
        operator: SimulatedOperator | SelectOperator = SelectOperator(task) \
            if opts.mode == "select" else SimulatedOperator(task, table)
        if opts.mode == "select":
            say("selection mode: the executor must report object candidates (obj=); "
                "one without the autonomous mode reports none and nothing is sent")
        loop_cfg = LoopConfig(gaze_s=opts.gaze_s)

        async def watch(stop: asyncio.Event) -> str:
            why = await ex.watch(stop)
            say(f"{why}: ending the session")
            return why

        async def session() -> tuple[SessionResult, str | None]:
            # a dead executor ends the session now, not after max_s of "executor lost"
            stop = asyncio.Event()
            watcher = asyncio.ensure_future(watch(stop))
            try:
                res = await run_commander(cfg, key, loop_config=loop_cfg, operator=operator,
                                          record_dir=opts.out, stop=stop, max_s=opts.max_s,
                                          mode=opts.mode)
            finally:
                if not watcher.done():
                    watcher.cancel()
            died = watcher.result() if watcher.done() and not watcher.cancelled() else None
            return res, died

        result, died = asyncio.run(session())
        if died is not None:
            result.error = died
        if before_stop is not None:
            before_stop(ex)
    finally:
        code = ex.stop()
    return DemoRun(opts, result, operator, cfg, t_cal, t_ready, code, ex.log_path, died)


def summary(result: SessionResult, operator: SimulatedOperator | SelectOperator,
            opts: DemoOptions,
            t_cal: float, t_ready: float, executor_code: int | None,
            executor_log: Path, failure: str | None = None,
            config: Any = None) -> dict[str, Any]:
    """The demo's summary as a JSON-ready dict; ``failure`` (the executor died) overrides.

    The commander's summary (:func:`telegrasp.commander.summary.summary`) and the
    demo's own keys: ``calibration_s``, ``executor_start_s``, ``executor_exit``
    and the executor's log among the ``files``.
    """
    s = session_summary(result, operator, config, failure=failure)
    s.update({
        "mode": opts.mode,
        "decoder": opts.decoder,
        "paper": opts.paper,
        "gaze_s": opts.gaze_s,
        "calibration_s": round(t_cal, 2),
        "executor_start_s": round(t_ready, 2),
        "executor_exit": executor_code,
        "files": {**s["files"], "executor_log": str(executor_log)},
    })
    return s


def format_summary(s: dict[str, Any]) -> str:
    """The summary for people."""
    return "\n".join([
        format_session_summary(s),
        f"calibrating took {s['calibration_s']} s, the executor's start "
        f"{s['executor_start_s']} s",
    ])
