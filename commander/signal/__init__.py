"""Causal streaming preprocessing, signal-quality checks and the live signal buffer."""

from telegrasp.commander.signal.config import FilterConfig, QualityConfig
from telegrasp.commander.signal.filters import PolyphaseResampler, Preprocessor, filter_epochs
from telegrasp.commander.signal.online import BadWindow, SignalBuffer, StreamMismatch
from telegrasp.commander.signal.quality import QualityReport, check_stream, check_window

__all__ = ["FilterConfig", "QualityConfig", "PolyphaseResampler", "Preprocessor",
           "filter_epochs", "BadWindow", "SignalBuffer", "StreamMismatch", "QualityReport",
           "check_stream", "check_window"]
