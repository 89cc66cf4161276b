"""The virtual subject (DESIGN §8) and the stimulus generator that stands in for the GUI."""

from telegrasp.commander.virtual.config import (
           EXO,
           PAPER,
           PRESETS,
           PopulationConfig,
           PresetConfig,
           VirtualSubjectConfig,
)
from telegrasp.commander.virtual.stimulus import StimulusGenerator
from telegrasp.commander.virtual.subject import (
           SubjectParams,
           VirtualSubject,
           draw_subject,
           make_subject,
)

__all__ = ["EXO", "PAPER", "PRESETS", "PopulationConfig", "PresetConfig",
           "VirtualSubjectConfig", "StimulusGenerator", "SubjectParams", "VirtualSubject",
           "draw_subject", "make_subject"]
