"""What ``telegrasp sys-info`` reports: versions and which optional adapters import."""

from __future__ import annotations

import contextlib
import importlib
import os
import platform
import sys
from collections.abc import Iterator
from typing import Any

#: Optional packages and what needs them.
OPTIONAL = {
    "pylsl": "Lab Streaming Layer EEG inlet / simulated outlet (extra: lsl)",
    "pyxdf": "XDF replay and session read-back (extra: xdf)",
    "brainflow": "BrainFlow boards (extra: brainflow)",
    "pygame": "vsync-locked presentation window (extra: display)",
}


def version() -> str:
    """telegrasp's own version (the installed distribution's; "unknown" from a bare tree)."""
    from importlib import metadata

    try:
        return metadata.version("telegrasp")
    except metadata.PackageNotFoundError:
        return "unknown"


@contextlib.contextmanager
def stdout_to_stderr() -> Iterator[None]:
    """Send what C libraries print on import (pybullet's build time, pygame's greeting) to
    standard error, so standard output carries only what the command prints."""
    sys.stdout.flush()
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # captured, not a real file
        yield
        return
    saved = os.dup(fd)
    try:
        os.dup2(sys.stderr.fileno(), fd)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, fd)
        os.close(saved)


def collect() -> dict[str, Any]:
    """Versions of the runtime stack and the import status of optional adapters."""
    with stdout_to_stderr():
        return _collect()


def _collect() -> dict[str, Any]:
    info: dict[str, Any] = {
        "telegrasp": version(),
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
            found = getattr(m, "__version__", None)
            if mod == "pylsl":
                found = f"{found} (liblsl {m.library_version()})"
            adapters[mod] = f"ok {found or ''}".strip()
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
