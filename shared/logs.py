"""Logging set-up for the CLI: one format for every process, level by flag."""

from __future__ import annotations

import logging

LEVELS = ("debug", "info", "warning", "error")


def setup_logging(level: str = "info") -> None:
    """Log to stderr as ``time level name: message``."""
    if level not in LEVELS:
        raise ValueError(f"--log-level {level!r}: choose one of {', '.join(LEVELS)}")
    logging.basicConfig(
        level=getattr(logging, level.upper()),
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
