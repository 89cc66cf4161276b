"""``telegrasp bench wan``: the executor and the commander on two hosts, an impaired link.

The executor runs in its namespace, the relay (:mod:`telegrasp.lab.wan.relay`)
in the middle one, the probe (:mod:`telegrasp.lab.wan.probe`: the live
command client and video receiver) in the commander's; see
:mod:`telegrasp.lab.wan.netns`.  Where namespaces cannot be made (not root),
the same three processes run on loopback, the relay listening on other ports
than the executor's, and the report says so (``topology``).

Commands go over UDP (the protocol's own retransmission and sequence rule);
the video is MPEG-TS over TCP, as the executor serves it.  The clocks are
this machine's one kernel clock in every namespace: the heartbeat estimate of
the executor's clock offset (PROTOCOL.md §6.1) should come out 0, and its
distance from 0 is reported as ``clock_offset_error_ms``.
"""

from __future__ import annotations

import json
import secrets
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from telegrasp.lab.wan.netns import Hosts, available, two_hosts

#: The executor's command port in its namespace (the video is the next port).
PORT = 47800


class WanError(RuntimeError):
    """A part of the bench did not start; the message names it and its log's tail."""


def tail(path: Path, n: int = 1500) -> str:
    return path.read_text(errors="replace")[-n:] if path.exists() else "(no log)"


def _start(args: list[str], log: Path, ready: str, timeout: float) -> subprocess.Popen[bytes]:
    out = open(log, "wb")  # noqa: SIM115 - the process owns it until it ends
    proc = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if ready in tail(log, 10**6):
            return proc
        if proc.poll() is not None:
            raise WanError(f"{log.stem} exited ({proc.returncode}) before it was ready:\n"
                           f"{tail(log)}")
        time.sleep(0.1)
    proc.kill()
    raise WanError(f"{log.stem} not ready within {timeout:.0f} s:\n{tail(log)}")


def _stop(proc: subprocess.Popen[bytes] | None, timeout: float = 15.0) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)


@contextmanager
def _hosts() -> Iterator[tuple[Hosts | None, str]]:
    why = available()
    if why is not None:
        yield None, f"loopback (no network namespaces: {why})"
        return
    with two_hosts() as h:
        yield h, (f"two network namespaces ({h.commander_ip} -> relay {h.relay_ns} -> "
                  f"{h.executor_ip}), veth pairs")


@dataclass
class Link:
    """A running executor behind a running relay: where the commander's side connects."""

    topology: str
    work: Path
    key: Path
    #: The executor as the commander reaches it: the relay's near side.
    host: str
    port: int
    relay: subprocess.Popen[bytes]
    executor: subprocess.Popen[bytes]
    inside: Callable[[list[str]], list[str]]


@contextmanager
def wan_link(rtt_ms: float, jitter_ms: float, loss: float, burst: bool = False,
             rate_mbit: float | None = None, seed: int = 0, work: Path | None = None,
             progress: Callable[[str], None] | None = None, *, duplicate: float = 0.0,
             reorder: float = 0.0) -> Iterator[Link]:
    """The executor in its namespace and the relay in the middle one, running; what is
    run with :attr:`Link.inside` runs in the commander's namespace.  Everything stops,
    and the namespaces go, when it ends.

    Raises
    ------
    WanError
        When the executor or the relay did not start.
    """
    say = progress or (lambda s: None)
    work = work or Path(tempfile.mkdtemp(prefix="telegrasp-wan-"))
    work.mkdir(parents=True, exist_ok=True)
    key = work / "key"
    key.write_text(secrets.token_urlsafe(32) + "\n")
    key.chmod(0o600)
    py = [sys.executable, "-m"]
    with _hosts() as (h, topology):
        say(f"topology: {topology}")
        if h is None:
            from telegrasp.lab.demo import free_port_pair

            e_port, r_port = free_port_pair(), free_port_pair()
            e_ip = r_ip = "127.0.0.1"
            e_ns = r_ns = c_ns = ""
        else:
            e_port = r_port = PORT
            e_ip, r_ip = h.executor_ip, h.relay_commander_side_ip
            e_ns, r_ns, c_ns = h.executor_ns, h.relay_ns, h.commander_ns

        def inside(ns: str, args: list[str]) -> list[str]:
            return h.run_in(ns, args) if h is not None else args
        executor = relay = None
        try:
            executor = _start(inside(e_ns, [*py, "telegrasp.lab", "executor", "--bind",
                                            f"{e_ip}:{e_port}", "--video-bind",
                                            f"{e_ip}:{e_port + 1}", "--key-file", str(key),
                                            "--log-level", "info"]),
                              work / "executor.log", "executor ready", 180)
            say("executor ready")
            relay_args = [*py, "telegrasp.lab.wan.relay", "--listen", r_ip, "--upstream", e_ip,
                          "--udp", f"{r_port}:{e_port}", "--tcp", f"{r_port + 1}:{e_port + 1}",
                          "--rtt-ms", str(rtt_ms), "--jitter-ms", str(jitter_ms),
                          "--loss", str(loss), "--seed", str(seed),
                          "--stats", str(work / "relay.json")]
            if burst:
                relay_args.append("--burst")
            if duplicate:
                relay_args += ["--duplicate", str(duplicate)]
            if reorder:
                relay_args += ["--reorder", str(reorder)]
            if rate_mbit:
                relay_args += ["--rate-mbit", str(rate_mbit)]
            relay = _start(inside(r_ns, relay_args), work / "relay.log", "relay ready", 60)
            say(f"relay ready: RTT {rtt_ms} ms ± {jitter_ms} ms, loss {loss}"
                f"{' (bursts)' if burst else ''}, {rate_mbit or 'no'} Mbit/s cap")
            yield Link(topology, work, key, r_ip, r_port, relay, executor,
                       lambda args: inside(c_ns, args))
        finally:
            _stop(relay)
            _stop(executor)


def run_wan(rtt_ms: float = 50.0, jitter_ms: float = 10.0, loss: float = 0.02,
            burst: bool = False, rate_mbit: float | None = 10.0, seconds: float = 30.0,
            seed: int = 0, command_every_s: float = 2.0, cut_after_s: float | None = None,
            work: Path | None = None,
            progress: Callable[[str], None] | None = None, *, duplicate: float = 0.0,
            reorder: float = 0.0, copies: int = 1) -> dict[str, Any]:
    """One measurement across the impaired link; the JSON-ready report.

    Raises
    ------
    WanError
        When the executor, the relay or the probe did not run.
    """
    say = progress or (lambda s: None)
    with wan_link(rtt_ms, jitter_ms, loss, burst, rate_mbit, seed, work, say,
                  duplicate=duplicate, reorder=reorder) as link:
        work, topology = link.work, link.topology
        probe_args = [sys.executable, "-m", "telegrasp.lab.wan.probe", "--executor",
                      f"{link.host}:{link.port}", "--video", f"{link.host}:{link.port + 1}",
                      "--key-file", str(link.key), "--seconds", str(seconds),
                      "--command-every", str(command_every_s), "--copies", str(copies),
                      "--json", str(work / "probe.json")]
        if cut_after_s is not None:
            probe_args += ["--cut-after", str(cut_after_s)]
        with open(work / "probe.log", "wb") as out:
            probe = subprocess.Popen(link.inside(probe_args), stdout=out,
                                     stderr=subprocess.STDOUT)
            cut_wall = None
            if cut_after_s is not None:
                time.sleep(cut_after_s + 1.0)  # the probe is up within ~1 s
                cut_wall = time.time()
                _stop(link.relay)  # the link dies: it forwards nothing more, writes counters
                say(f"link cut after about {cut_after_s} s")
            try:
                probe.wait(timeout=seconds + 60)
            except subprocess.TimeoutExpired:
                probe.kill()
                raise WanError(f"probe still running after {seconds + 60:.0f} s:\n"
                               f"{tail(work / 'probe.log')}") from None
        if probe.returncode != 0:
            raise WanError(f"probe failed ({probe.returncode}):\n{tail(work / 'probe.log')}")
    measured = json.loads((work / "probe.json").read_text())
    if cut_after_s is not None:  # the executor's watchdog saw the link die and held
        cut = measured["commands"]["link_cut"]
        cut["watchdog_held"] = "holding the robot" in tail(work / "executor.log", 10**7)
        after = [t for t in cut.pop("executor_lost_at_wall") if cut_wall and t > cut_wall]
        cut["executor_lost_after_cut_s"] = round(after[0] - cut_wall, 3) \
            if after and cut_wall else None
    relay_stats = json.loads((work / "relay.json").read_text()) \
        if (work / "relay.json").exists() else None
    video = measured["video"]
    return {
        "topology": topology,
        "rtt_ms": rtt_ms, "jitter_ms": jitter_ms, "loss": loss, "burst": burst,
        "rate_mbit": rate_mbit, "duplicate": duplicate, "reorder": reorder,
        "seconds": seconds,
        "transport": f"commands: UDP (retransmitted, sequence-numbered, {copies} "
                     f"cop{'y' if copies == 1 else 'ies'} per transmission); video: MPEG-TS "
                     "over TCP",
        "command_copies": copies,
        "commands": measured["commands"],
        "video_latency_ms": video["latency_ms"],
        "freeze_ms_max": video["freeze_ms_max"],
        "freezes_over_500ms": video["freezes_over_500ms"],
        "rejected_corrupt": video["rejected_corrupt"],
        "video": video,
        # every namespace runs on this machine's one kernel clock: the true offset is 0,
        # so the estimate's distance from 0 is its error
        "clock": measured["commands"]["executor_clock"],
        "clock_offset_error_ms": None if measured["commands"]["executor_clock"]["offset_ms"]
        is None else abs(measured["commands"]["executor_clock"]["offset_ms"]),
        "relay": relay_stats,
        "files": {"work": str(work)},
    }


__all__ = ["run_wan", "wan_link", "Link", "WanError"]
