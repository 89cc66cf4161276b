"""What ``telegrasp sys-info`` reports: versions and which optional adapters import."""

from __future__ import annotations

import importlib
import platform
import sys
from typing import Any

#: Optional packages and what needs them.
OPTIONAL = {
    "pylsl": "Lab Streaming Layer EEG inlet / simulated outlet (extra: lsl)",
    "pyxdf": "XDF replay and session read-back (extra: xdf)",
    "brainflow": "BrainFlow boards (extra: brainflow)",
    "pygame": "vsync-locked presentation window (extra: display)",
}


def collect() -> dict[str, Any]:
    """Versions of the runtime stack and the import status of optional adapters."""
    info: dict[str, Any] = {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "machine": platform.machine(),
    }
    for mod in ("numpy", "scipy", "pydantic", "typer", "cv2"):
        try:
            info[mod] = importlib.import_module(mod).__version__
        except Exception as exc:  # a broken install is reported, not raised
            info[mod] = f"unavailable: {exc}"
    try:
        import pybullet

        info["pybullet"] = f"API {pybullet.getAPIVersion()}"
    except Exception as exc:
        info["pybullet"] = f"unavailable: {exc}"
    try:
        import av

        info["av"] = av.__version__
        info["ffmpeg_libavcodec"] = ".".join(map(str, av.library_versions["libavcodec"]))
        info["libx265"] = "libx265" in av.codecs_available
    except Exception as exc:
        info["av"] = f"unavailable: {exc}"
    adapters: dict[str, str] = {}
    for mod, purpose in OPTIONAL.items():
        try:
            m = importlib.import_module(mod)
            version = getattr(m, "__version__", None)
            if mod == "pylsl":
                version = f"{version} (liblsl {m.library_version()})"
            adapters[mod] = f"ok {version or ''}".strip()
        except Exception as exc:
            adapters[mod] = f"missing ({type(exc).__name__}): {purpose}"
    info["optional"] = adapters
    return info


def text_lines(info: dict[str, Any]) -> list[str]:
    """:func:`collect`'s result for people: one ``name  value`` line each, sections indented."""
    lines = []
    for key, value in info.items():
        if isinstance(value, dict):
            lines.append(f"{key}:")
            lines.extend(f"  {k:<10} {v}" for k, v in value.items())
        else:
            lines.append(f"{key:<18} {value}")
    return lines
