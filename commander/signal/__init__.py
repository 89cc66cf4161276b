"""Causal streaming preprocessing, signal-quality checks and the live signal buffer."""

from commander.signal.config import FilterConfig, QualityConfig
from commander.signal.filters import PolyphaseResampler, Preprocessor, filter_epochs
from commander.signal.online import BadWindow, SignalBuffer, StreamMismatch
from commander.signal.quality import QualityReport, check_stream, check_window

__all__ = ["FilterConfig", "QualityConfig", "PolyphaseResampler", "Preprocessor",
           "filter_epochs", "BadWindow", "SignalBuffer", "StreamMismatch", "QualityReport",
           "check_stream", "check_window"]
