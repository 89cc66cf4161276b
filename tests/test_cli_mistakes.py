"""A user's mistake gets one line naming the problem and exit status 2, never a traceback.

Each command runs as a user runs it (a process of its own), with a bad input.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("mistakes")
    bad = d / "bad.csv"
    bad.write_text("nonsense\n")
    toml = d / "bad.toml"
    toml.write_text("[commander.decoder]\nsteps_s = 'soon'\n")
    layout = d / "layout.npz"
    np.savez(layout, a=np.zeros(3))  # an .npz, but not of the SSVEP-Exo layout
    return {"bad": bad, "missing": d / "nope.npz", "toml": toml, "layout": layout}


CASES = [
    (["replay", "{missing}"], "does not exist"),
    (["check-flicker", "{missing}"], "cannot read"),
    (["check-flicker", "{bad}"], "not a telegrasp frame log"),
    (["bench", "decode", "--windows", "a,b"], "--windows 'a,b'"),
    (["bench", "protocol", "--executor", "127.0.0.1:9"], "no executor answers at 127.0.0.1:9"),
    (["commander", "--calibration", "{missing}", "--max-s", "1"], "does not exist"),
    (["commander", "--decoder", "tdca", "--calibration", "{bad}", "--max-s", "1"],
     "not a telegrasp calibration file"),
    (["commander", "--config", "{toml}", "--max-s", "1"], "commander.decoder.steps_s"),
    (["executor", "--config", "{bad}"], "not valid TOML"),
    (["calibrate", "--trials", "7", "--no-xdf"], "not a multiple of the 6 blocks"),
    (["send", "127.0.0.1:9", "[X]"], "BAD_BODY"),
    (["simulate-eeg", "--target", "9"], "--target must be 1..6"),
    (["demo", "--decoder", "nope"], "'nope' is not one of cca, cca_weighted"),
    (["bench", "decode", "--dataset", "{bad}"], "is not an .npz file"),
    (["bench", "decode", "--dataset", "{layout}"], "lacks keys"),
    (["bench", "decode", "--dataset", "{missing}"], "no .npz files at"),
    (["simulate-dataset", "--subjects", "1", "--out", "{bad}/sim"], "Not a directory"),
    (["gui-record", "--seconds", "1", "--no-live", "--out", "{bad}/gui.mkv"],
     "bad.csv: File exists"),  # its folder would be a file that is there
    (["eeg-check", "--source", "nope"], "'nope' is not one of lsl, brainflow, virtual"),
    (["commander", "--display", "wall"], "'wall' is not one of auto, window, headless"),
    (["executor", "--log-level", "loud"], "'loud' is not one of debug, info"),
]


@pytest.mark.parametrize(("args", "says"), CASES, ids=lambda c: " ".join(c)
                         if isinstance(c, list) else None)
def test_a_mistake_is_one_line_and_exit_2(files: dict[str, Path], args: list[str],
                                          says: str) -> None:
    argv = [a.format(**files) for a in args]
    env = dict(os.environ, LSLAPICFG=str(ROOT / "configs" / "lsl_api.cfg"))
    # in a folder of its own: a command that gets further than it should writes nothing here
    out = subprocess.run([sys.executable, "-m", "telegrasp.lab", *argv], capture_output=True,
                         text=True, timeout=120, env=env, cwd=files["bad"].parent)
    text = out.stdout + out.stderr
    assert "Traceback" not in text, text
    assert out.returncode == 2, (out.returncode, text[-2000:])
    assert says in text, text[-2000:]
    errors = [line for line in out.stderr.splitlines()
              if line.startswith(("error:", "Error:"))]
    assert len(errors) == 1, out.stderr
