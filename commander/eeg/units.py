"""Voltage units of EEG channels: their spellings, canonical names and factors to volts.

Senders name a channel's unit in many ways (LSL's ``<unit>`` field: ``microvolts``
from the BrainVision connector, ``uV``, ``µV``, ``μV`` from others).  Every
chunk a source delivers is in volts, so each spelling must map to one factor.

Accepted spellings:

- the words ``volts``, ``millivolts``, ``microvolts``, ``nanovolts`` and their singulars,
  in any letter case;
- the symbols ``V``, ``mV``, ``uV``, ``µV`` (U+00B5 micro sign), ``μV`` (U+03BC Greek
  mu) and ``nV``, with ``v`` or ``V``.  The prefix is case-sensitive: ``M`` is mega and
  ``N`` or ``U`` mean nothing, so ``MV``, ``NV`` and ``UV`` are refused rather than guessed.
"""

from __future__ import annotations

#: Canonical unit name -> factor that turns a value in that unit into volts.
UNITS: dict[str, float] = {
    "volts": 1.0,
    "millivolts": 1e-3,
    "microvolts": 1e-6,
    "nanovolts": 1e-9,
}

_WORDS = {"volt": "volts", "millivolt": "millivolts", "microvolt": "microvolts",
          "nanovolt": "nanovolts"}
_PREFIXES = {"": "volts", "m": "millivolts", "u": "microvolts", "\u00b5": "microvolts",
             "\u03bc": "microvolts", "n": "nanovolts"}

#: The spellings accepted, for error messages.
ACCEPTED = ("volts/volt/V, millivolts/millivolt/mV, microvolts/microvolt/uV/\u00b5V/\u03bcV, "
            "nanovolts/nanovolt/nV")


def canonical_unit(text: str) -> str:
    """The canonical name (``volts``, ``millivolts``, ``microvolts``, ``nanovolts``).

    Parameters
    ----------
    text : str
        A unit as a sender spells it (see the module docs); surrounding blanks are ignored.

    Raises
    ------
    ValueError
        For a unit that is not one of the accepted spellings, naming it and them.
    """
    s = str(text).strip()
    word = s.lower()
    if word in UNITS:
        return word
    if word in _WORDS:
        return _WORDS[word]
    if s[-1:] in ("V", "v") and s[:-1] in _PREFIXES:
        return _PREFIXES[s[:-1]]
    raise ValueError(f"unknown voltage unit {text!r}; accepted: {ACCEPTED}")


def scale_to_volts(text: str) -> float:
    """Factor that turns a value in unit ``text`` into volts (``"uV"`` -> 1e-6).

    Raises
    ------
    ValueError
        As :func:`canonical_unit`.
    """
    return UNITS[canonical_unit(text)]
