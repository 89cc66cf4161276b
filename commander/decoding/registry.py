"""Decoders by name, imported lazily (``"module:Class"``), so adding one is one line."""

from __future__ import annotations

import importlib
from typing import Any

from telegrasp.commander.decoding.base import Decoder

DECODERS: dict[str, str] = {
    "cca": "telegrasp.commander.decoding.cca:CCADecoder",
    "cca_weighted": "telegrasp.commander.decoding.cca:WeightedCCADecoder",
    "fbcca": "telegrasp.commander.decoding.cca:FBCCADecoder",
    "trca": "telegrasp.commander.decoding.calibrated:TRCADecoder",
    "tdca": "telegrasp.commander.decoding.calibrated:TDCADecoder",
    "dsf": "telegrasp.commander.decoding.calibrated:DSFDecoder",
}


def decoder_class(name: str) -> type[Decoder]:
    """The class registered as ``name``.

    Raises
    ------
    KeyError
        Naming the known decoders when ``name`` is not one of them.
    """
    try:
        target = DECODERS[name]
    except KeyError:
        raise KeyError(f"unknown decoder {name!r}; known: {', '.join(sorted(DECODERS))}") from None
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def make_decoder(name: str, freqs: Any, rate: float, **options: Any) -> Decoder:
    """Construct the decoder ``name`` for ``freqs`` (Hz) at ``rate`` (Hz)."""
    return decoder_class(name)(freqs, rate, **options)
