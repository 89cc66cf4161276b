"""``telegrasp bench video``: executor and commander as two processes on loopback.

The executor process renders a PyBullet scene (the robot of
``telegrasp.executor.robot.pybullet_robot.PyBulletRobot`` with its scenario when it is
importable, else :mod:`telegrasp.executor.video.devscene`) on its real-time physics
thread, encodes and serves it (the encoder in its own process, as in
operation); the commander process
runs a :class:`~telegrasp.commander.video.receiver.VideoReceiver` (see
:mod:`telegrasp.commander.video.probe`).  The benchmark then

1. measures ``frames`` frames of steady streaming (latency, render, encode and
   decode times, CPU share of each process, physics real-time factor);
2. has a second viewer join mid-stream several times (time from starting it to
   its first shown frame, and that frame's age);
3. kills the executor (SIGKILL, so the stream is cut wherever it is) and
   starts a new one on the same port, and measures how long until the
   receiver shows frames again;
4. checks every frame the receiver showed against a thumbnail of the frame the
   executor encoded under the same (stream id, sequence number): a shown frame
   whose thumbnail differs by more than ``CORRUPT_MAD`` grey levels (mean
   absolute difference) counts as a corrupt frame shown.
"""

from __future__ import annotations

import functools
import logging
import multiprocessing as mp
import os
import queue
import threading
import time
from typing import Any, Callable

import numpy as np
from telegrasp.commander.video.probe import thumbnail
from telegrasp.executor.video.config import VideoConfig
from telegrasp.executor.video.encoder import HevcTsEncoder
from telegrasp.shared.logs import setup_logging
from telegrasp.shared.stats import percentiles

log = logging.getLogger(__name__)

#: Mean absolute grey-level difference of 32x24 thumbnails above which a shown
#: frame is not the frame that was encoded (HEVC at crf 28 stays near 1-3).
CORRUPT_MAD = 12.0
WARMUP_FRAMES = 10


def _pct(values: list[float], qs: tuple[int, ...] = (50, 95)) -> dict[str, float] | None:
    return percentiles(values, qs, digits=3) if values else None


# --------------------------------------------------------------------------- executor side


class RecordingEncoder(HevcTsEncoder):
    """An encoder that also reports a thumbnail of every frame it encodes, keyed by its stamp."""

    def __init__(self, config: VideoConfig, thumbs: Any) -> None:
        super().__init__(config)
        self._thumbs = thumbs

    def encode(self, rgb: np.ndarray, capture_time: float, force_key: bool = False) -> list[Any]:
        started = time.time()
        frames = super().encode(rgb, capture_time, force_key)
        ended = time.time()
        thumb = thumbnail(rgb)
        for ef in frames:
            self._thumbs.put((self.stream_id, ef.seq, thumb, started, ended))
        return frames


class _SceneRunner:
    """Builds the development scene on its own physics thread and steps it in real time.

    The scene is built on the thread that renders because PyBullet's EGL
    context belongs to the thread that loaded the plugin.
    """

    def __init__(self, scene: str, render_sizes: list[tuple[int, int]]) -> None:
        self.scene = scene
        self._render_sizes = render_sizes
        self.render_compare_ms: dict[str, float] = {}
        self._hooks: list[tuple[float, Callable[[int, float], None]]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.sim_time = 0.0
        self.wall = 0.0
        self.max_lag = 0.0
        self._thread = threading.Thread(target=self._run, name="bench-physics", daemon=True)

    def start(self) -> None:
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            raise RuntimeError(f"scene {self.scene!r} failed: {self._error}") from self._error

    def add_periodic(self, hz: float, fn: Callable[[int, float], None]) -> None:
        with self._lock:
            self._hooks.append((hz, fn))

    def _build(self) -> tuple[Any, Callable[[], None], float]:
        from telegrasp.executor.video.devscene import DevSimulation

        dev = DevSimulation()
        dev.build()
        return dev, dev.step, dev.dt

    def _run(self) -> None:
        try:
            sim, step, dt = self._build()
            self.render_compare_ms = _compare_renders(sim.client_id, self._render_sizes)
        except BaseException as exc:
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            t0 = time.monotonic()
            n = 0
            while not self._stop.is_set():
                with self._lock:
                    hooks, self._hooks = self._hooks, []
                for hz, fn in hooks:
                    sim.add_periodic(hz, fn)
                step()
                n += 1
                self.sim_time = n * dt
                self.wall = time.monotonic() - t0
                ahead = self.sim_time - self.wall
                if ahead > 0:
                    self._stop.wait(ahead)
                else:
                    self.max_lag = max(self.max_lag, -ahead)
        finally:
            sim.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


def _compare_renders(client_id: int, sizes: list[tuple[int, int]]) -> dict[str, float]:
    """Median render time per size on ``client_id``, ms (call on the rendering thread)."""
    from telegrasp.executor.video.camera import Camera
    from telegrasp.executor.video.config import CameraConfig

    out = {}
    for w, h in sizes:
        cam = Camera(client_id, CameraConfig(render_width=w, render_height=h))
        times = []
        for _ in range(25):
            t0 = time.perf_counter()
            cam.render()
            times.append((time.perf_counter() - t0) * 1e3)
        out[f"{w}x{h}"] = round(float(np.median(times[5:])), 2)
    return out


class _RobotHost:
    """The robot's own real-time shell (``telegrasp.executor.robot.pybullet_robot``).

    With ``command_every_s`` a thread has the robot translate 20 mm back and forth along
    x every that many seconds (each command waits for the previous one to end).
    """

    def __init__(self, sizes: list[tuple[int, int]], command_every_s: float = 0.0,
                 raise_physics_priority: bool = False) -> None:
        self._sizes = sizes
        self._every = command_every_s
        self._raise_physics = raise_physics_priority
        self.physics_priority: str | None = None
        self.render_compare_ms: dict[str, float] = {}
        self.commands_sent = 0
        self.commands_done = 0
        self._stop = threading.Event()
        self._commander: threading.Thread | None = None

    def start(self) -> None:
        from telegrasp.executor.robot.config import RobotConfig
        from telegrasp.executor.robot.pybullet_robot import PyBulletRobot

        self.robot = PyBulletRobot(RobotConfig(render=True))
        self._t0 = time.monotonic()
        self.render_compare_ms = self.robot.call(  # type: ignore[assignment]
            lambda sim: _compare_renders(sim.client_id, self._sizes), 60.0
        )
        if self._raise_physics:
            from telegrasp.shared.priority import raise_priority

            self.physics_priority = self.robot.call(  # type: ignore[assignment]
                lambda _sim: raise_priority("physics")
            )
        if self._every > 0:
            self._commander = threading.Thread(
                target=self._command_loop, name="bench-commands", daemon=True
            )
            self._commander.start()

    def _command_loop(self) -> None:
        from telegrasp.protocol.commands import Axis, Translate

        sign = 1
        while not self._stop.wait(self._every):
            done = threading.Event()

            def finished(_outcome: Any, done: threading.Event = done) -> None:
                self.commands_done += 1
                done.set()

            self.robot.submit(Translate(Axis.X, 20 * sign), lambda _v: None, finished)
            self.commands_sent += 1
            sign = -sign
            done.wait(10 * self._every)

    def physics_cpu_s(self) -> float | None:
        """CPU seconds the physics thread has used (None where psutil cannot tell)."""
        return _thread_cpu_s(self.robot._thread.native_id)

    def add_periodic(self, hz: float, fn: Callable[[int, float], None]) -> None:
        self.robot.add_periodic(hz, fn)

    def render_source(self) -> Any:
        """What renders the stream in the encoder process (see ``VideoPipeline.attach``)."""
        return self.robot.render_source()

    @property
    def sim_time(self) -> float:
        return self.robot.sim_time

    def close(self) -> None:
        self._stop.set()
        if self._commander is not None:
            self._commander.join(5.0)
        self.robot.close()


def _thread_cpu_s(native_id: int | None) -> float | None:
    """CPU seconds (user + system) of thread ``native_id`` of this process."""
    import psutil

    if native_id is None:
        return None
    for t in psutil.Process().threads():
        if t.id == native_id:
            return float(t.user_time + t.system_time)
    return None


def executor_main(
    conn: Any,
    thumbs: Any,
    port: int,
    scene: str,
    render: tuple[int, int],
    log_level: int,
    command_every_s: float = 0.0,
    render_in_child: bool = True,
    raise_priority: bool = True,
    raise_physics_priority: bool = False,
) -> None:
    """Executor process: scene + camera + encoder + server (multiprocessing, spawn)."""
    setup_logging(log_level, prefix="executor")
    from telegrasp.executor.video.config import CameraConfig, VideoConfig
    from telegrasp.executor.video.pipeline import VideoPipeline

    sizes = sorted({(640, 480), (320, 240), render}, reverse=True)
    runner: Any = (
        _RobotHost(sizes, command_every_s, raise_physics_priority) if scene == "robot"
        else _SceneRunner(scene, sizes)
    )
    runner.start()
    pipe = VideoPipeline(
        VideoConfig(render_process=render_in_child, raise_priority=raise_priority),
        CameraConfig(render_width=render[0], render_height=render[1]),
        ("127.0.0.1", port),
        encoder_factory=functools.partial(RecordingEncoder, thumbs=thumbs),
    )
    pipe.start()  # returns once the encoder process listens
    t_listen = time.time()
    pipe.attach(runner)
    assert pipe.address is not None
    conn.send(("ready", pipe.address[1], t_listen, runner.render_compare_ms))
    def physics_cpu() -> float | None:
        fn = getattr(runner, "physics_cpu_s", None)
        return None if fn is None else fn()

    mark = (runner.sim_time, time.monotonic(), physics_cpu())
    try:
        while True:
            cmd = conn.recv()
            if cmd == "mark":
                mark = (runner.sim_time, time.monotonic(), physics_cpu())
                conn.send(("mark",))
            elif cmd == "report":
                stats = pipe.stats()
                sim_dt = runner.sim_time - mark[0]
                wall_dt = time.monotonic() - mark[1]
                cpu_now, cpu0 = physics_cpu(), mark[2]
                cpu_dt = None if cpu_now is None or cpu0 is None else cpu_now - cpu0
                stats["physics"] = {
                    "sim_s": round(sim_dt, 3),
                    "wall_s": round(wall_dt, 3),
                    "realtime_factor": round(sim_dt / wall_dt, 4) if wall_dt > 0 else None,
                    # The physics thread sleeps to keep to real time, so the factor above
                    # stays near 1 while it keeps up; how much faster it could run is
                    # simulated time per CPU second the thread used.
                    "thread_cpu_s": None if cpu_dt is None else round(cpu_dt, 3),
                    "thread_cpu_share": None if cpu_dt is None or wall_dt <= 0
                    else round(cpu_dt / wall_dt, 3),
                    "unpaced_realtime_factor": None if not cpu_dt
                    else round(sim_dt / cpu_dt, 3),
                    "commands_sent": getattr(runner, "commands_sent", 0),
                    "commands_done": getattr(runner, "commands_done", 0),
                    "thread_priority": getattr(runner, "physics_priority", None),
                }
                stats["render_samples_ms"] = pipe.render_samples_ms()
                stats["snapshot_samples_ms"] = pipe.snapshot_samples_ms()
                stats["renderer"] = pipe.renderer_stats()
                stats["render_where"] = pipe.render_where
                stats["encode_samples_ms"] = pipe.encode_samples_ms()
                conn.send(("report", stats))
            elif cmd == "stop":
                break
    finally:
        pipe.close()
        runner.close()
        conn.send(("done",))


# --------------------------------------------------------------------------- orchestration


class _Proc:
    """A spawned child with a duplex pipe."""

    def __init__(self, ctx: Any, target: Callable[..., None], *args: Any) -> None:
        self.conn, child = ctx.Pipe()
        # Not a daemon: the executor process starts its own encoder process.
        self.proc = ctx.Process(target=target, args=(child, *args), daemon=False)
        self.proc.start()
        child.close()

    def ask(self, msg: Any, timeout: float = 30.0) -> Any:
        self.conn.send(msg)
        return self.expect(timeout)

    def expect(self, timeout: float = 60.0) -> Any:
        if not self.conn.poll(timeout):
            raise TimeoutError(f"no answer from process {self.proc.pid} in {timeout:g} s")
        return self.conn.recv()

    def stop(self, timeout: float = 20.0) -> Any:
        try:
            reply = self.ask("stop", timeout)
        finally:
            self.proc.join(timeout)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join()
        return reply


class _Cpu:
    """CPU time of a process and its children (the encoder process) over an interval."""

    def __init__(self, pid: int) -> None:
        import psutil

        root = psutil.Process(pid)
        self._procs = [root, *root.children(recursive=True)]
        self._t0 = time.monotonic()
        self._c0 = self._cpu()

    def _cpu(self) -> float:
        total = 0.0
        for p in self._procs:
            try:
                t = p.cpu_times()
                total += t.user + t.system
            except Exception:  # exited
                pass
        return total

    def percent(self) -> float:
        """Percent of one core used since construction."""
        return 100.0 * (self._cpu() - self._c0) / (time.monotonic() - self._t0)


def default_scene() -> str:
    """``robot`` when the robot simulation is importable, else ``dev``."""
    try:
        import telegrasp.executor.robot.pybullet_robot  # noqa: F401
    except Exception:
        return "dev"
    return "robot"


def run_bench(
    frames: int = 300,
    scene: str | None = None,
    render: tuple[int, int] = (320, 240),
    joins: int = 5,
    progress: Callable[[str], None] = lambda msg: None,
    log_level: int = logging.WARNING,
    hogs: int = 0,
    command_every_s: float = 0.0,
    render_in_child: bool = True,
    raise_priority: bool = True,
    raise_physics_priority: bool = False,
) -> dict[str, Any]:
    """Run the two-process benchmark; returns the result dict (see module docstring).

    ``hogs`` CPU-bound processes run throughout (``telegrasp.lab.soak.Hogs``), and
    with ``command_every_s`` the robot executes a translation that often.
    ``render_in_child`` False renders on the physics thread (the in-process camera)
    instead of in the encoder process.  ``raise_priority``: the encoder process asks
    for a raised priority (``VideoConfig.raise_priority``); ``raise_physics_priority``:
    the physics thread asks for real-time priority
    (:func:`telegrasp.shared.priority.raise_priority`, as the display thread does).
    """
    from telegrasp.lab.soak import Hogs

    with Hogs(hogs) as load:
        result = _run_bench(frames, scene, render, joins, progress, log_level,
                            command_every_s, render_in_child, raise_priority,
                            raise_physics_priority)
        result["load"] = {
            "hogs": hogs,
            "hog_cpu_cores": load.cpu_share(),
            "command_every_s": command_every_s or None,
            "video_raise_priority": raise_priority,
            "physics_raise_priority": raise_physics_priority,
        }
    return result


def _run_bench(
    frames: int,
    scene: str | None,
    render: tuple[int, int],
    joins: int,
    progress: Callable[[str], None],
    log_level: int,
    command_every_s: float,
    render_in_child: bool,
    raise_priority: bool,
    raise_physics_priority: bool,
) -> dict[str, Any]:
    from telegrasp.commander.video import probe

    scene = scene or default_scene()
    ctx = mp.get_context("spawn")
    thumbs_q = ctx.Queue()
    source: dict[tuple[int, int], bytes] = {}
    encode_started: dict[tuple[int, int], tuple[float, float]] = {}

    def drain() -> None:
        while True:
            try:
                sid, seq, thumb, started, ended = thumbs_q.get_nowait()
            except queue.Empty:
                return
            source[(sid, seq)] = thumb
            encode_started[(sid, seq)] = (started, ended)

    progress(f"starting executor ({scene} scene, rendering {render[0]}x{render[1]})")
    args = (scene, render, log_level, command_every_s, render_in_child, raise_priority,
            raise_physics_priority)
    ex = _Proc(ctx, executor_main, thumbs_q, 0, *args)
    _, port, _, render_compare = ex.expect(120)
    progress(f"executor serving on 127.0.0.1:{port}; starting commander")
    cm = _Proc(ctx, probe.run, "127.0.0.1", port, log_level)
    cm.expect(60)
    ex.ask("mark")
    ex_cpu, cm_cpu = _Cpu(ex.proc.pid), _Cpu(cm.proc.pid)
    t_start = time.monotonic()
    n = 0
    while n < frames + WARMUP_FRAMES:
        time.sleep(0.25)
        _, n, _, _ = cm.ask(("status",))
        drain()
        progress(f"steady streaming: {n}/{frames + WARMUP_FRAMES} frames")
        if time.monotonic() - t_start > 30 + frames / 10:
            raise RuntimeError(f"only {n} frames arrived in {time.monotonic() - t_start:.0f} s")
    steady_s = time.monotonic() - t_start
    cpu = {
        "executor_pct_of_one_core": round(ex_cpu.percent(), 1),
        "commander_pct_of_one_core": round(cm_cpu.percent(), 1),
        "executor_includes": "physics/render process and its encoder/server process",
        "cores": os.cpu_count(),
    }
    _, n_steady, _, _ = cm.ask(("status",))
    _, ex_report = ex.ask("report")

    join_results = []
    for k in range(joins):
        time.sleep(0.45)  # beyond the 250 ms keyframe rate limit, and mid-GOP
        _, res = cm.ask(("join", 3.0))
        join_results.append(res)
        progress(
            f"join {k + 1}/{joins}: {res['join_ms']:.0f} ms"
            if res["join_ms"]
            else f"join {k + 1}/{joins}: no frame"
        )

    progress("killing the executor (SIGKILL) and starting a new one on the same port")
    drain()
    _, n_at_kill, _, _ = cm.ask(("status",))
    t_kill = time.time()
    ex.proc.kill()
    ex.proc.join()
    ex2 = _Proc(ctx, executor_main, thumbs_q, port, *args)
    _, port2, t_listen, _ = ex2.expect(120)
    ex2.ask("mark")
    if port2 != port:
        raise RuntimeError(f"the restarted executor got port {port2}, not {port}")
    end = time.monotonic() + 30
    while time.monotonic() < end:
        time.sleep(0.1)
        _, n_now, _, st = cm.ask(("status",))
        if st["streams"] >= 2 and n_now >= n_at_kill + 60:
            break
        drain()
    progress("restart measured; stopping")
    drain()
    _, ex2_report = ex2.ask("report")
    ex2.stop()
    drain()
    _, records, rx_stats = cm.stop()
    drain()
    thumbs_q.close()

    return _summarise(
        records,
        rx_stats,
        source,
        encode_started,
        ex_report,
        ex2_report,
        render_compare,
        cpu,
        join_results,
        t_kill,
        t_listen,
        frames,
        steady_s,
        scene,
        render,
    )


def _stages(
    steady: list[tuple[Any, ...]],
    encode_times: dict[tuple[int, int], tuple[float, float]],
    ex_report: dict[str, Any],
) -> dict[str, Any]:
    """Where a frame's capture-to-decoded time goes, p50/p95/p99 per stage, ms.

    Per frame (all in wall-clock time, one host): ``capture_to_encode`` from the
    capture stamp to the encoder taking the frame (snapshot, hand-over, render and
    the wait for the encoder), ``encode``, ``transport`` (the encoder's output to the
    receiver starting to decode: server send, TCP, parsing) and ``decode``.  The
    executor's own samples split ``capture_to_encode``: ``snapshot`` (the physics
    thread's state capture, or its render where it renders), ``transfer`` (the
    capture stamp to the render process taking the state) and ``render``.
    """
    cap_enc, enc, transport = [], [], []
    for r in steady:
        t = encode_times.get((r[0], r[1]))
        if t is None:
            continue
        cap_enc.append((t[0] - r[2]) * 1e3)
        enc.append((t[1] - t[0]) * 1e3)
        transport.append((r[3] - r[4] - t[1]) * 1e3)
    qs = (50, 95, 99)
    out: dict[str, Any] = {
        "capture_to_encode": _pct(cap_enc, qs),
        "encode": _pct(enc, qs),
        "transport": _pct(transport, qs),
        "decode": _pct([r[4] * 1e3 for r in steady], qs),
    }
    child = ex_report.get("renderer") or {}
    out["snapshot"] = _pct(ex_report.get("snapshot_samples_ms") or [], qs)
    out["transfer"] = _pct(child.get("transfer_samples_ms") or [], qs)
    out["render"] = _pct(child.get("render_samples_ms") or ex_report["render_samples_ms"], qs)
    return out


def _summarise(
    records: list[tuple[Any, ...]],
    rx_stats: dict[str, Any],
    source: dict[tuple[int, int], bytes],
    encode_started: dict[tuple[int, int], tuple[float, float]],
    ex_report: dict[str, Any],
    ex2_report: dict[str, Any],
    render_compare: dict[str, float],
    cpu: dict[str, Any],
    joins: list[dict[str, Any]],
    t_kill: float,
    t_listen: float,
    frames: int,
    steady_s: float,
    scene: str,
    render: tuple[int, int],
) -> dict[str, Any]:
    streams: list[int | None] = []
    for r in records:
        if not streams or streams[-1] != r[0]:
            streams.append(r[0])
    first_sid = streams[0] if streams else None
    steady = [r for r in records if r[0] == first_sid][WARMUP_FRAMES : WARMUP_FRAMES + frames]
    latency = [(r[3] - r[2]) * 1e3 for r in steady]
    # From the encoder taking the frame (after render and hand-over) to shown.
    from_encoder = [
        (r[3] - encode_started[(r[0], r[1])][0]) * 1e3
        for r in steady
        if (r[0], r[1]) in encode_started
    ]
    decode = [r[4] * 1e3 for r in steady]
    stages = _stages(steady, encode_started, ex_report)
    after = [r for r in records if r[0] != first_sid]
    recovery_ms = (after[0][3] - t_listen) * 1e3 if after else None
    outage_ms = (after[0][3] - t_kill) * 1e3 if after else None

    corrupt = 0
    unmatched = 0
    mads = []
    for sid, seq, *_, thumb in records:
        src = source.get((sid, seq))
        if src is None:
            unmatched += 1
            continue
        mad = float(
            np.abs(
                np.frombuffer(thumb, np.uint8).astype(int)
                - np.frombuffer(src, np.uint8).astype(int)
            ).mean()
        )
        mads.append(mad)
        corrupt += mad > CORRUPT_MAD
    # Frames lost in transit: the receiver's count of sequence gaps among the access
    # units it received (a frame decoded but superseded before it was shown, while
    # catching up, is not lost: it is in "frames_superseded").
    lost = int(rx_stats["lost"])
    encoded_first = sorted(s for (sid, s) in source if sid == first_sid)
    shown_first = {r[1] for r in records if r[0] == first_sid}
    lost_at_restart = sum(1 for s in encoded_first if s > max(shown_first, default=-1))

    join_ms = [j["join_ms"] for j in joins if j["join_ms"] is not None]
    enc = ex_report["encoder"]
    return {
        "scene": scene,
        "render_size": f"{render[0]}x{render[1]}",
        "stream": "HEVC 640x480 30 fps, MPEG-TS over TCP loopback",
        "frames_measured": len(steady),
        "warmup_frames_excluded": WARMUP_FRAMES,
        "steady_duration_s": round(steady_s, 2),
        "latency_ms": _pct(latency, (50, 95, 99)),
        "latency_ms_max": round(max(latency), 2) if latency else None,
        "latency_note": "capture (before rendering) to decoded RGB in the commander process",
        "encoder_to_shown_ms": _pct(from_encoder, (50, 95, 99)),
        "render_ms": _pct((ex_report.get("renderer") or {}).get("render_samples_ms")
                          or ex_report["render_samples_ms"]),
        "render_where": ex_report.get("render_where", "physics thread"),
        "stages_ms": stages,
        "render_compare_ms": render_compare,
        "encode_ms": _pct(ex_report["encode_samples_ms"]),
        "decode_ms": _pct(decode),
        "join_ms": round(float(np.median(join_ms)), 2) if join_ms else None,
        "join_ms_all": [round(j, 2) for j in join_ms],
        "join_first_frame_age_ms": [
            round(j["age_ms"], 2) for j in joins if j["age_ms"] is not None
        ],
        "join_frames_decoded_to_catch_up": [j["frames_decoded_to_catch_up"] for j in joins],
        "recovery_ms": round(recovery_ms, 2) if recovery_ms is not None else None,
        "restart_outage_ms": round(outage_ms, 2) if outage_ms is not None else None,
        "frames_lost": lost,
        "frames_lost_at_restart": lost_at_restart,
        "frames_superseded": rx_stats["dropped"],
        "frames_dropped_encoder_busy": enc["dropped_busy"],
        "frames_encoded": enc["encoded"],
        "corrupt_frames_shown": int(corrupt),
        "frames_shown": len(records),
        "frames_unmatched": unmatched,
        "thumbnail_mad_max": round(max(mads), 2) if mads else None,
        "cpu": cpu,
        "physics": ex_report["physics"],
        "physics_after_restart": ex2_report["physics"],
        "receiver": {
            k: rx_stats[k]
            for k in (
                "connects",
                "connect_failures",
                "frames_received",
                "frames_decoded",
                "skipped_waiting_key",
                "damaged",
                "gaps",
                "decode_errors",
                "rejected_corrupt",
                "streams",
                "lost",
            )
        },
        "targets": {
            "latency_p95_ms": 60,
            "join_ms": 100,
            "recovery_ms": 1000,
            "corrupt_frames_shown": 0,
        },
    }
