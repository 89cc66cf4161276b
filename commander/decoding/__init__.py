"""SSVEP decoders (CCA, weighted CCA, FBCCA, TRCA, TDCA, DSF), dynamic stopping, no control."""

from commander.decoding.base import Decision, Decoder, NotFittedError, Outcome
from commander.decoding.config import DecoderConfig, build_stopper
from commander.decoding.registry import DECODERS, decoder_class, make_decoder
from commander.decoding.stopping import DynamicStopper, StoppingRule

__all__ = ["Decision", "Decoder", "NotFittedError", "Outcome", "DecoderConfig",
           "build_stopper", "DECODERS", "decoder_class", "make_decoder", "DynamicStopper",
           "StoppingRule"]
