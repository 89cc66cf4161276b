"""SSVEP decoders (CCA, weighted CCA, FBCCA, TRCA, TDCA, DSF), dynamic stopping, no control."""

from telegrasp.commander.decoding.base import Decision, Decoder, NotFittedError, Outcome
from telegrasp.commander.decoding.config import DecoderConfig, build_stopper
from telegrasp.commander.decoding.registry import DECODERS, decoder_class, make_decoder
from telegrasp.commander.decoding.stopping import DynamicStopper, StoppingRule

__all__ = ["Decision", "Decoder", "NotFittedError", "Outcome", "DecoderConfig",
           "build_stopper", "DECODERS", "decoder_class", "make_decoder", "DynamicStopper",
           "StoppingRule"]
