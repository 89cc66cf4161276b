"""Settings of the live decoder, and the factory that builds it from a calibration file."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Final

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator
from telegrasp.commander.decoding.registry import DECODERS

#: Kim et al. 2023's decoding, which ``--paper`` restores: standard CCA over a fixed 4 s
#: gaze window, every block decided alike.  The project's departures it undoes: a
#: calibrated decoder (TDCA by default in the demo), dynamic stopping (a decision as soon
#: as the calibration's margin for the target accuracy is reached) and the stricter
#: margin for a costly block (the release over the box substep).  Spelled as overrides of
#: :func:`telegrasp.shared.config.load_config`, which ignores a None and reads "none" as one.
PAPER_DECODER: Final[dict[str, Any]] = {
    "method": "cca", "steps_s": (4.0,), "dynamic": False, "costly_accuracy": "none",
    "calibration": "none",
}


class DecoderConfig(BaseModel):
    """Which decoder turns gaze windows into blocks, and when it may decide."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    method: str = Field(
        "cca", description="Decoder name: cca, cca_weighted, fbcca, trca, tdca or dsf "
        "(all but cca and fbcca need a calibration file)."
    )
    n_harmonics: int = Field(5, ge=1, le=10, description="N_h of the CCA references (count).")
    calibration: Path | None = Field(
        None, description="Per-user file written by `telegrasp calibrate` (None = none)."
    )
    steps_s: tuple[float, ...] = Field(
        (1.0, 1.5, 2.0, 3.0, 4.0), description="Window lengths at which dynamic stopping may "
        "decide, seconds, increasing; the last is the maximum gaze."
    )
    dynamic: bool = Field(
        True, description="Decide early when the margin suffices (else only at the last step)."
    )
    target_accuracy: float = Field(
        0.9, gt=0, le=1, description="Accuracy early decisions must have had in calibration."
    )
    costly_accuracy: float | None = Field(
        0.99, gt=0, le=1, description="Accuracy a decision for a block whose action cannot "
        "be undone (the release over the box substep, a box choice in the selection mode) "
        "must have had in calibration; below it the gaze goes on, and at the longest window "
        "nothing is sent unless the block reaches the ordinary early-decision margin (or, "
        "if calibration never reached that, it is decided as any block).  None: like any "
        "block."
    )
    final_accuracy: float | None = Field(
        None, gt=0, le=1, description="With dynamic stopping: accuracy a decision at the "
        "longest window must have had in calibration; below its margin nothing is sent "
        "(no control) and the operator looks again, as a wrong block costs a correction "
        "as well (if calibration never reached it, the longest window decides anyway).  "
        "None: the longest window decides whatever the margin, as in Kim et al."
    )
    min_calibration_accuracy: float | None = Field(
        0.6, gt=0, le=1, description="Held-out accuracy the calibration must show at the "
        "longest window before a live session may start (6 blocks: chance is 0.17); below "
        "it the commander refuses, as a decoder near chance would drive the robot at "
        "random (bench task refuses such runs alike).  None: no check (replay and bench "
        "decode do not check)."
    )
    rest_pass: float | None = Field(
        None, gt=0, lt=1, description="No control: fraction of rest windows allowed to pass as "
        "a block (needs rest trials in calibration; None = always choose a block)."
    )
    latency_s: float = Field(
        0.14, ge=0, description="Window start after the gaze onset (visual latency), seconds."
    )

    @field_validator("method")
    @classmethod
    def _known(cls, v: str) -> str:
        if v not in DECODERS:
            raise ValueError(f"unknown decoder {v!r}; known: {', '.join(sorted(DECODERS))}")
        return v

    @field_validator("steps_s")
    @classmethod
    def _increasing(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not v or any(b <= a for a, b in zip(v, v[1:], strict=False)) or v[0] <= 0:
            raise ValueError(f"steps_s must be positive and increasing, got {v}")
        return v


def build_stopper(config: DecoderConfig, freqs: np.ndarray, rate: float,
                  ch_names: tuple[str, ...]):
    """Decoder + stopping rule for live use, from ``config`` and its calibration file.

    Raises
    ------
    ValueError
        When the method needs a calibration file and none is configured.
    telegrasp.commander.calibration.CalibrationMismatch
        When the file was made for another montage, frequency set or rate.
    """
    from telegrasp.commander import calibration as cal
    from telegrasp.commander.decoding.registry import make_decoder
    from telegrasp.commander.decoding.stopping import (
        DynamicStopper,
        StoppingRule,
        learn_margins,
        learn_no_control,
    )

    kw = {"n_harmonics": config.n_harmonics} if config.method in ("cca", "cca_weighted",
                                                                  "fbcca") else {}
    dec = make_decoder(config.method, freqs, rate, **kw)
    steps = config.steps_s
    margins = tuple(np.inf for _ in steps)
    strict: tuple[float, ...] | None = None
    final: float | None = None
    held_out: float | None = None
    c = None
    people: np.ndarray | None = None
    rest: dict[str, Any] = {}
    if config.calibration is None:
        if dec.calibrated:
            raise ValueError(f"decoder {config.method!r} needs a calibration file "
                             "(run `telegrasp calibrate`)")
    else:
        c = cal.load(config.calibration, ch_names, freqs, rate)
        if c.X.shape[2] < int(round(steps[-1] * rate)):
            raise ValueError(f"calibration windows ({c.X.shape[2] / rate:.1f} s) are shorter "
                             f"than the longest step ({steps[-1]} s)")
        if abs(c.latency_s - config.latency_s) > 1e-9:
            raise ValueError(f"calibration windows start {c.latency_s} s after the onset, the "
                             f"decoder's latency_s is {config.latency_s} s")
        X = c.X.astype(np.float64)
        if c.pretrained and (config.method == "cca_weighted" or not dec.calibrated):
            raise ValueError(f"{config.calibration} is pretrained on other people: it is for "
                             f"the decoders that learn from trials (trca, tdca, dsf), not "
                             f"{config.method}")
        if config.method == "cca_weighted":
            dec.set_params(weights=np.asarray(c.weights, float))
        elif c.pretrained:
            # other people's trials: each person recentred, the user recentred as they go
            from telegrasp.commander.decoding.transfer import RecentredDecoder

            people = np.asarray(c.pretrained_from)[c.groups]
            rest = {"X_rest": c.X_rest.astype(np.float64),
                    "rest_groups": np.asarray(c.pretrained_from)[c.rest_groups]}
            dec = RecentredDecoder(freqs, rate, base=config.method).fit(X, c.y, groups=people,
                                                                         **rest)
        elif dec.calibrated:
            # rest trials are not shown to the decoder here: they set the no-control
            # threshold below, which must see them as new data
            dec.fit(X, c.y)
        scores = _held_out_scores(config, dec, X, c.y, freqs, rate,
                                  steps if config.dynamic else steps[-1:], kw,
                                  None if people is None else (people, rest))
        held_out = float(np.mean(np.argmax(scores[-1], axis=1) == c.y))
        if config.dynamic:
            margins = learn_margins(scores, c.y, config.target_accuracy)
            if config.final_accuracy is not None:
                last = learn_margins(scores[-1:], c.y, config.final_accuracy)[0]
                final = last if np.isfinite(last) else None
            if config.costly_accuracy is not None:
                strict = learn_margins(scores, c.y, max(config.costly_accuracy,
                                                        config.target_accuracy))
                if not np.isfinite(strict[-1]):
                    # at the longest window a costly block must at least be as sure as
                    # an early decision; if even that was never reached, as any block
                    last = learn_margins(scores[-1:], c.y, config.target_accuracy)[0]
                    strict = (*strict[:-1], last if np.isfinite(last) else 0.0)
    no_control = None
    if config.rest_pass is not None:
        if c is not None and c.pretrained:
            raise ValueError("rest_pass needs a calibration of the user (telegrasp calibrate "
                             "--rest-trials N), not a pretrained file")
        if c is None or len(c.X_rest) == 0:
            raise ValueError("rest_pass needs a calibration with rest trials "
                             "(telegrasp calibrate --rest-trials N)")
        n = int(round(steps[-1] * rate))
        no_control = learn_no_control(dec.decision_function(c.X_rest[:, :, :n].astype(np.float64)),
                                      config.rest_pass)
    return DynamicStopper(dec, StoppingRule(steps, margins, no_control, strict, held_out,
                                            final))


def _held_out_scores(config: DecoderConfig, dec: Any, X: np.ndarray, y: np.ndarray,
                     freqs: np.ndarray, rate: float, steps: tuple[float, ...],
                     kw: dict[str, Any],
                     groups: tuple[np.ndarray, dict[str, Any]] | None = None) -> list[np.ndarray]:
    """The calibration trials' scores at each of ``steps``, each trial scored by a decoder
    that did not learn from it (5-fold; a decoder that learns nothing scores them all;
    a pretrained one, leave-one-person-out over ``groups``: each trial's person and the
    rest trials with theirs), or the thresholds and the accuracy would trust in-sample
    margins."""
    from telegrasp.commander.decoding.registry import make_decoder

    scores = [np.empty((len(y), len(freqs))) for _ in steps]
    if groups is not None and hasattr(dec, "observe"):
        # pretrained on other people: how sure it is on someone it never saw
        from telegrasp.commander.decoding.transfer import held_out_person_scores

        people, rest = groups
        return held_out_person_scores(config.method, freqs, rate, X, y, people,
                                      [int(round(s * rate)) for s in steps], **rest)
    if dec.calibrated and config.method != "cca_weighted":
        folds = np.arange(len(y)) % 5
        for f in range(5):
            tr, te = folds != f, folds == f
            d = make_decoder(config.method, freqs, rate, **kw).fit(X[tr], y[tr])
            for k, s in enumerate(steps):
                scores[k][te] = d.decision_function(X[te, :, :int(round(s * rate))])
        return scores
    return [dec.decision_function(X[:, :, :int(round(s * rate))]) for s in steps]


def check_calibration(stopper: Any, config: DecoderConfig) -> None:
    """Refuse a live session whose calibration decides near chance.

    Raises
    ------
    ValueError
        When the calibration's held-out accuracy at the longest window is below
        ``config.min_calibration_accuracy`` (nothing to check without a calibration).
    """
    acc = stopper.rule.held_out_accuracy
    floor = config.min_calibration_accuracy
    if acc is None or floor is None or acc >= floor:
        return
    chance = 1 / len(stopper.decoder.freqs)
    if getattr(stopper.decoder, "groups_", None):
        raise ValueError(
            f"pretrained file {config.calibration}: {config.method} decides {acc:.0%} of the "
            f"trials of people it did not learn from right at {config.steps_s[-1]:g} s "
            f"(chance {chance:.0%}), below the {floor:.0%} a session needs "
            "(decoder.min_calibration_accuracy): pretrain on more or better recordings, "
            "or calibrate this user (telegrasp calibrate)")
    raise ValueError(
        f"calibration {config.calibration}: {config.method} decides {acc:.0%} of its "
        f"held-out trials right at {config.steps_s[-1]:g} s (chance {chance:.0%}), below the "
        f"{floor:.0%} a session needs (decoder.min_calibration_accuracy): the robot would "
        "move at random; check the signal (telegrasp eeg-check) and calibrate again")
