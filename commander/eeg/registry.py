"""EEG sources by name, imported lazily so a missing optional package (pylsl, pyxdf,
brainflow) breaks only its own adapter."""

from __future__ import annotations

import importlib
from typing import Any

from telegrasp.commander.eeg.base import EEGSource, SourceError
from telegrasp.commander.eeg.config import EEGConfig

SOURCES: dict[str, str] = {
    "virtual": "telegrasp.commander.eeg.virtual:VirtualSource",
    "lsl": "telegrasp.commander.eeg.lsl:LSLSource",
    "brainflow": "telegrasp.commander.eeg.brainflow_source:BrainFlowSource",
    "npz": "telegrasp.commander.eeg.replay:NpzReplay",
    "xdf": "telegrasp.commander.eeg.replay:XdfReplay",
}


def source_class(kind: str) -> type[EEGSource]:
    """The adapter class registered as ``kind``.

    Raises
    ------
    SourceError
        For an unknown kind, or when the adapter's optional package is missing.
    """
    try:
        target = SOURCES[kind]
    except KeyError:
        raise SourceError(f"unknown EEG source {kind!r}; known: {', '.join(SOURCES)}") from None
    module, _, attr = target.partition(":")
    try:
        return getattr(importlib.import_module(module), attr)
    except ImportError as exc:
        raise SourceError(f"EEG source {kind!r} is unavailable: {exc}") from exc


def open_source(config: EEGConfig, **overrides: Any) -> EEGSource:
    """Build (not yet open) the source that ``config.source`` names."""
    return source_class(config.source).from_config(config, **overrides)  # type: ignore[attr-defined]
