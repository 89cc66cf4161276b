"""``telegrasp demo --wan RTT,LOSS``: the whole task across the impaired link.

The virtual subject is calibrated first (the paper's session, in simulated
time, as the plain demo does); then :func:`telegrasp.lab.wan.bench.wan_link`
starts the executor in its namespace behind the relay (RTT ms, jitter
min(10, RTT/5) ms, LOSS per direction, 10 Mbit/s), and ``telegrasp
commander`` runs in the commander's namespace with the virtual subject, the
calibrated decoder, the simulated operator and a headless GUI, its commands
and video crossing the relay.  Its summary is the demo's, with the link's
settings and the relay's counters beside it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from telegrasp.lab.wan.bench import WanError, tail, wan_link


def parse_wan(text: str) -> tuple[float, float]:
    """``"50,0.02"`` -> (RTT ms, loss).

    Raises
    ------
    ValueError
        Naming what is wrong.
    """
    try:
        rtt, loss = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--wan {text!r}: give RTT_MS,LOSS, e.g. 50,0.02") from None
    if not 0 <= rtt <= 2000 or not 0 <= loss < 0.5:
        raise ValueError(f"--wan {text!r}: RTT 0-2000 ms, loss 0-0.5")
    return rtt, loss


def run_wan_demo(rtt_ms: float, loss: float, out: Path, *, object_name: str, subject: int,
                 seed: int, decoder: str, gaze_s: float, max_s: float,
                 calibration: Path | None = None, paper: bool = False,
                 progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The whole task across the link; the commander's summary plus ``wan``
    (``paper``: the commander's ``--paper`` instead of ``decoder`` and ``gaze_s``).

    Raises
    ------
    WanError
        When a part did not start or the commander wrote no summary.
    """
    from telegrasp.commander.virtual.config import VirtualSubjectConfig
    from telegrasp.lab.demo import calibrate_virtual

    say = progress or (lambda s: None)
    out.mkdir(parents=True, exist_ok=True)
    if calibration is None and decoder not in ("cca", "fbcca") and not paper:
        calibration = out / "calibration.npz"
        say(f"calibrating virtual subject {subject} (simulated time)")
        calibrate_virtual(VirtualSubjectConfig(subject=subject, seed=seed), calibration)
    jitter = min(10.0, rtt_ms / 5)
    with wan_link(rtt_ms, jitter, loss, rate_mbit=10.0, seed=seed, work=out / "link",
                  progress=say) as link:
        args = [sys.executable, "-m", "telegrasp.lab", "commander",
                "--executor", f"{link.host}:{link.port}", "--key-file", str(link.key),
                "--display", "headless", "--operator", object_name,
                *(["--paper"] if paper else ["--decoder", decoder, "--gaze-s", str(gaze_s)]),
                "--max-s", str(max_s), "--json", str(out / "summary.json"),
                "--record", str(out / "runs"), "--record-gui", "off", "--log-level", "info"]
        if calibration is not None and not paper:
            args += ["--calibration", str(calibration)]
        env_subject = {"TELEGRASP_COMMANDER__EEG__VIRTUAL__SUBJECT": str(subject),
                       "TELEGRASP_COMMANDER__EEG__VIRTUAL__SEED": str(seed)}
        say("commander running across the link")
        with open(out / "commander.log", "wb") as log:
            try:
                proc = subprocess.run(link.inside(args), stdout=log,
                                      stderr=subprocess.STDOUT, timeout=max_s + 120,
                                      env={**os.environ, **env_subject}, check=False)
            except subprocess.TimeoutExpired:
                raise WanError(f"commander still running after {max_s + 120:.0f} s:\n"
                               f"{tail(out / 'commander.log')}") from None
        topology = link.topology
    if not (out / "summary.json").exists():
        raise WanError(f"the commander wrote no summary (exit {proc.returncode}):\n"
                       f"{tail(out / 'commander.log')}")
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    relay = out / "link" / "relay.json"
    summary["wan"] = {"topology": topology, "rtt_ms": rtt_ms, "jitter_ms": jitter,
                      "loss": loss, "rate_mbit": 10.0,
                      "relay": json.loads(relay.read_text()) if relay.exists() else None}
    return summary


__all__ = ["run_wan_demo", "parse_wan"]
