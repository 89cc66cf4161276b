"""EEG acquisition: one source interface, adapters in a registry with lazy imports.

Importing this package loads no optional dependency (pylsl, pyxdf, brainflow);
:func:`open_source` imports an adapter only when it is asked for.
"""

from telegrasp.commander.eeg.base import (
                                Chunk,
                                EEGSource,
                                Gap,
                                GapDetector,
                                Marker,
                                SourceError,
                                SourceInfo,
                                find_gaps,
                                make_chunk,
)
from telegrasp.commander.eeg.config import EEGConfig
from telegrasp.commander.eeg.registry import SOURCES, open_source, source_class

__all__ = ["Chunk", "EEGSource", "Gap", "GapDetector", "Marker", "SourceError", "SourceInfo",
           "find_gaps", "make_chunk", "EEGConfig", "SOURCES", "open_source", "source_class"]
