"""The commander's side of ``bench wan``: commands and video across the link, measured.

``python -m telegrasp.lab.wan.probe --executor HOST:PORT --video HOST:PORT
--key-file K --seconds S [--command-every 2] [--cut-after S] --json PATH``
runs in the commander's namespace with the live command client
(:class:`telegrasp.protocol.aio.CommandClient`: heartbeats, retransmission)
and the live video receiver, and writes:

- ``commands``: ``sent``; ``acked``; ``executed_once`` (each accepted command
  completed exactly once); ``in_order`` (completions in the order sent);
  ``lost`` (no answer before the deadline); ``ack_ms`` {p50, p99}: submit to
  the executor's acknowledgement;
- ``video``: capture → decoded latency {p50, p95, p99} over every frame
  (the hosts share this machine's clock, so the latency needs no offset),
  ``freeze_ms_max``: the longest time with no new frame, ``frames``,
  ``rejected_corrupt`` (frames the decoder flagged, which the receiver's gate
  never shows) and the receiver's own counters;
- with ``--cut-after S``: ``link_cut`` — no command is sent after S s (the
  bench stops the relay then) and ``executor_lost_at_wall``: when (wall clock)
  the client declared the executor lost.

Commands are small moves, ±10 mm along x in turn, one every
``--command-every`` s, so the robot stays near its start.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np


def _pct(values: list[float], qs: tuple[int, ...]) -> dict[str, float] | None:
    from telegrasp.shared.stats import percentile

    return {f"p{q}": round(percentile(values, q), 1) for q in qs} if values else None


def _addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host, int(port)


class _Frames:
    """Latency and freezes of the frames the receiver hands out."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.latency_ms: list[float] = []
        self.arrivals: list[float] = []

    def __call__(self, frame: Any) -> None:
        with self.lock:
            self.latency_ms.append(frame.latency_s * 1e3)
            self.arrivals.append(time.monotonic())


async def _commands(args: argparse.Namespace, key: bytes | None,
                    until: float) -> dict[str, Any]:
    from telegrasp.protocol.aio import CommandClient
    from telegrasp.protocol.client_core import Acked, Completed, ExecutorLost, Lost, Refused
    from telegrasp.protocol.commands import Axis, Translate
    from telegrasp.protocol.config import NetworkConfig

    host, port = _addr(args.executor)
    client = await CommandClient.connect(
        host, port, NetworkConfig(command_copies=args.copies), key)
    # as the commander does, send nothing before the executor has answered a heartbeat:
    # the first command then carries the executor's epoch (else it is refused EPOCH
    # and its answer takes two round trips, which the commander never sees)
    while client.core.state is None and time.monotonic() < until:
        await asyncio.sleep(0.01)
    sent: dict[int, float] = {}
    acked: dict[int, float] = {}
    completed: list[int] = []
    lost: list[int] = []
    refused: list[int] = []
    lost_at: list[float] = []

    async def watch() -> None:
        while True:
            ev = await client.events.get()
            now = time.monotonic()
            if isinstance(ev, Acked):
                acked.setdefault(ev.seq, now)
            elif isinstance(ev, Completed):
                completed.append(ev.seq)
            elif isinstance(ev, Lost):
                lost.append(ev.seq)
            elif isinstance(ev, Refused):
                refused.append(ev.seq)
            elif isinstance(ev, ExecutorLost):
                lost_at.append(time.time())

    watcher = asyncio.create_task(watch())
    i = 0
    try:
        while time.monotonic() < until:
            if args.cut_after is None or time.monotonic() < args.t0 + args.cut_after:
                seq = client.submit(Translate(Axis.X, 10 if i % 2 else -10))
                sent[seq] = time.monotonic()
                i += 1
            await asyncio.sleep(args.command_every)
        await asyncio.sleep(1.0)  # the last answers
    finally:
        watcher.cancel()
        clock = client.core.clock.as_dict()
        await client.close()
    ok = [s for s in sent if s in acked]
    out: dict[str, Any] = {
        "sent": len(sent), "acked": len(ok), "refused": len(refused), "lost": len(lost),
        "executed_once": all(completed.count(s) == 1 for s in ok) and
        len(completed) == len(set(completed)),
        "in_order": completed == sorted(completed),
        "ack_ms": _pct([(acked[s] - sent[s]) * 1e3 for s in ok], (50, 99)),
        "executor_clock": clock,
    }
    if args.cut_after is not None:  # the bench cuts the link and knows when
        out["link_cut"] = {"at_s": args.cut_after, "executor_lost_at_wall": lost_at}
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    from telegrasp.commander.video.config import VideoReceiverConfig
    from telegrasp.commander.video.receiver import VideoReceiver
    from telegrasp.protocol.config import NetworkConfig

    key = NetworkConfig(key_file=args.key_file).load_key() if args.key_file else None
    args.t0 = time.monotonic()
    until = args.t0 + args.seconds
    frames = _Frames()
    rx = VideoReceiver(VideoReceiverConfig(), address=_addr(args.video), key=key)
    rx.add_listener(frames)
    rx.start()
    try:
        commands = asyncio.run(_commands(args, key, until))
    finally:
        stats = rx.stats()
        rx.close()
    with frames.lock:
        arr = np.array(frames.arrivals)
        lat = list(frames.latency_ms)
    # the first frame opens the stream: freezes are the gaps after it
    gaps = np.diff(arr) * 1e3 if len(arr) > 1 else np.array([])
    return {
        "seconds": args.seconds,
        "commands": commands,
        "video": {"frames": len(lat), "latency_ms": _pct(lat, (50, 95, 99)),
                  "freeze_ms_max": round(float(gaps.max()), 1) if len(gaps) else None,
                  "freezes_over_500ms": int((gaps > 500).sum()),
                  # flagged corrupt by the decoder and so never shown (the receiver's gate)
                  "rejected_corrupt": stats.rejected_corrupt,
                  "receiver": stats.as_dict()},
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m telegrasp.lab.wan.probe")
    p.add_argument("--executor", required=True)
    p.add_argument("--video", required=True)
    p.add_argument("--key-file", type=Path, default=None)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--command-every", type=float, default=2.0)
    p.add_argument("--copies", type=int, default=1)
    p.add_argument("--cut-after", type=float, default=None)
    p.add_argument("--json", type=Path, required=True)
    args = p.parse_args(argv)
    try:
        result = run(args)
    except (OSError, ValueError) as exc:
        print(f"probe: {exc}", file=sys.stderr)
        sys.exit(2)
    args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
