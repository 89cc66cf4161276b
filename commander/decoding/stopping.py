"""Dynamic stopping and the "no control" outcome.

A gaze trial's window grows from its onset.  At each step length ``L_i``
(e.g. 0.5, 0.75, ... 4 s) the decoder scores the first ``L_i`` seconds and the
stopper decides as soon as the margin of the top score over the runner-up
reaches that step's threshold; at the last step it decides anyway, unless the
top score is below the "no control" threshold, in which case the operator is
taken to be looking at no block and nothing is sent.

Thresholds are learned from labelled calibration scores: per step, the
smallest margin above which the decisions were at least ``target_accuracy``
correct; the no-control threshold is the top score that only ``rest_pass``
of rest trials (looking at no block) exceeded.

The stopper is pure: :meth:`DynamicStopper.decide` takes the samples since the
onset and returns a :class:`~telegrasp.commander.decoding.base.Decision`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from telegrasp.commander.decoding.base import Decision, Decoder, Outcome, margin
from telegrasp.shared.stats import wilson_bounds


def gaze_steps(gaze_s: float) -> tuple[float, ...]:
    """Dynamic-stopping steps up to ``gaze_s``: every 0.25 s from 0.5 s (and ``gaze_s``)."""
    steps = [s / 4 for s in range(2, int(gaze_s * 4) + 1) if s / 4 < gaze_s - 1e-9]
    return (*steps, gaze_s)


@dataclass(frozen=True)
class StoppingRule:
    """Learned thresholds of a :class:`DynamicStopper`.

    Attributes
    ----------
    steps_s : (n_steps,) window lengths in seconds, increasing
    margins : (n_steps,) margin thresholds (inf = never stop at that step)
    no_control : top-score threshold at the last step (None = always choose a block)
    strict_margins : (n_steps,) thresholds for *costly* blocks (None = as any block):
        a block whose action cannot be undone (releasing the object over no
        box) must reach these, learned at a higher target accuracy; below them
        the stopper keeps gazing, and at the last step decides "no control"
        rather than risk it.
    held_out_accuracy : the calibration's held-out accuracy at the last step (None: no
        calibration)
    final_margin : the margin a decision at the last step must reach (None: it decides
        whatever the margin); below it the outcome is "no control" and nothing is sent
    """

    steps_s: tuple[float, ...]
    margins: tuple[float, ...]
    no_control: float | None = None
    strict_margins: tuple[float, ...] | None = None
    held_out_accuracy: float | None = None
    final_margin: float | None = None


#: How sure the margins must be of their precision: the lower end of its Wilson
#: interval at this z (1.0: one standard error, 84 % one-sided) must reach the target.
MARGIN_Z = 1.0


def learn_margins(scores_by_step: Sequence[np.ndarray], y: np.ndarray,
                  target_accuracy: float, z: float = MARGIN_Z) -> tuple[float, ...]:
    """Per step, the smallest margin whose accepted decisions reach ``target_accuracy``.

    The precision of "accept the trials with at least this margin" is estimated from a
    few dozen calibration trials; its point estimate is optimistic exactly where the
    threshold is chosen (the smallest margin at which it happens to be high enough), so
    the lower end of its Wilson interval (``z``; 0 for the point estimate) must reach the
    target.  Measured on 10 simulated paper subjects (TDCA, 60 calibration trials, 2 s
    gaze, 132 further trials of each tested): at a 0.95 target the point estimate's
    early decisions were right in 91.7 % of trials, ``z = 1``'s in 93.8 %; at 0.9,
    85.4 % and 91.7 %; the ITR was the same or higher (51.3 / 51.6, 49.5 / 50.6 bits/min).

    Parameters
    ----------
    scores_by_step : n_steps arrays ``(n_trials, n_classes)`` (held-out scores)
    y : (n_trials,) true classes
    target_accuracy : required precision of early decisions (0..1)
    z : the Wilson interval's z
    """
    out = []
    for s in scores_by_step:
        m = margin(s)
        ok = np.argmax(s, axis=1) == y
        order = np.argsort(-m)
        # precision of "accept the top j" for every j, at its lower bound
        prec = wilson_bounds(np.cumsum(ok[order]), np.arange(1, len(m) + 1), z)[0]
        good = np.nonzero(prec >= target_accuracy)[0]
        # need at least a few accepted trials, or the estimate is noise
        good = good[good >= min(4, len(m) - 1)]
        out.append(float(m[order[good[-1]]]) if good.size else float("inf"))
    return tuple(out)


def learn_no_control(rest_scores: np.ndarray | None, rest_pass: float) -> float | None:
    """Top-score threshold that only ``rest_pass`` of rest windows exceed (None if no rest)."""
    if rest_scores is None or len(rest_scores) == 0:
        return None
    return float(np.quantile(rest_scores.max(axis=1), 1.0 - rest_pass))


class DynamicStopper:
    """Decide as soon as the evidence suffices (pure).

    Parameters
    ----------
    decoder : a fitted decoder
    rule : learned thresholds
    """

    def __init__(self, decoder: Decoder, rule: StoppingRule) -> None:
        if len(rule.steps_s) != len(rule.margins) or not rule.steps_s:
            raise ValueError("rule needs one margin per step and at least one step")
        if rule.strict_margins is not None and len(rule.strict_margins) != len(rule.steps_s):
            raise ValueError("rule needs one strict margin per step")
        self.decoder = decoder
        self.rule = rule
        self._n = [int(round(s * decoder.rate)) for s in rule.steps_s]

    @property
    def max_s(self) -> float:
        return self.rule.steps_s[-1]

    def decide(self, window: np.ndarray, costly: frozenset[int] = frozenset()) -> Decision:
        """Decision from the samples since the onset.

        Parameters
        ----------
        window : (n_channels, n_samples) filtered samples from the gaze onset on
        costly : class indices whose action cannot be undone in this trial; with
            ``rule.strict_margins`` they must reach the stricter threshold

        Returns
        -------
        Decision
            ``UNDECIDED`` while no step's threshold is met and the maximum
            window has not been reached; ``BLOCK`` or ``NO_CONTROL`` otherwise.
        """
        n_have = window.shape[1]
        last = -1
        for i, n in enumerate(self._n):
            if n <= n_have:
                last = i
        if last < 0:
            return Decision(Outcome.UNDECIDED, None, np.zeros(0), 0.0, n_have / self.decoder.rate,
                            "window shorter than the first step")
        n = self._n[last]
        d = self._decide(window[:, :n], last, costly)
        observe = getattr(self.decoder, "observe", None)
        if observe is not None and d.outcome is not Outcome.UNDECIDED:
            observe(window[:, :n])  # a decoder that adapts to its user (unlabelled) sees it
        return d

    def _decide(self, window: np.ndarray, last: int, costly: frozenset[int]) -> Decision:
        s = self.decoder.decision_function(window)
        m = float(margin(s))
        top = int(np.argmax(s))
        step_s = self.rule.steps_s[last]
        strict = self.rule.strict_margins
        if top in costly and strict is not None and m < strict[last]:
            if last == len(self._n) - 1:
                return Decision(Outcome.NO_CONTROL, None, s, m, step_s,
                                "a costly block below its stricter margin: nothing sent")
            return Decision(Outcome.UNDECIDED, None, s, m, step_s,
                            "a costly block below its stricter margin")
        if last == len(self._n) - 1:
            if self.rule.no_control is not None and s[top] < self.rule.no_control:
                return Decision(Outcome.NO_CONTROL, None, s, m, step_s,
                                "top score below the no-control threshold")
            if self.rule.final_margin is not None and m < self.rule.final_margin:
                return Decision(Outcome.NO_CONTROL, None, s, m, step_s,
                                "not sure enough at the longest window: nothing sent")
            return Decision(Outcome.BLOCK, top, s, m, step_s, "maximum window")
        if m >= self.rule.margins[last]:
            return Decision(Outcome.BLOCK, top, s, m, step_s, "margin reached")
        return Decision(Outcome.UNDECIDED, None, s, m, step_s, "margin below threshold")

    def simulate(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run the rule over whole trials ``X (n, C, N >= max)``, as if growing online (for
        a decoder that adapts to its user, ``X`` are a new user's trials in order).

        Returns
        -------
        choice : (n,) chosen class, or -1 for no control
        time_s : (n,) window length at which each decision was made
        """
        choice = np.full(len(X), -1)
        when = np.full(len(X), self.max_s)
        if hasattr(self.decoder, "observe"):
            # it adapts to the user trial by trial: a new user's trials, one after the
            # other, in order
            self.decoder.reset_user()
            for j, x in enumerate(X):
                for n in self._n:
                    d = self.decide(x[:, :n])
                    if d.outcome is not Outcome.UNDECIDED:
                        break
                choice[j] = -1 if d.block is None else d.block
                when[j] = d.window_s
            return choice, when
        pending = np.ones(len(X), bool)
        for i, n in enumerate(self._n):
            if not pending.any():
                break
            idx = np.nonzero(pending)[0]
            s = self.decoder.decision_function(X[idx, :, :n])
            m = margin(s)
            top = np.argmax(s, axis=1)
            if i == len(self._n) - 1:
                accept = np.ones(len(idx), bool)
                if self.rule.no_control is not None:
                    accept = s[np.arange(len(idx)), top] >= self.rule.no_control
                if self.rule.final_margin is not None:
                    accept &= m >= self.rule.final_margin
            else:
                accept = m >= self.rule.margins[i]
            sel = idx[accept]
            choice[sel] = top[accept]
            when[idx] = self.rule.steps_s[i]
            pending[idx] = False
            pending[idx[~accept]] = i < len(self._n) - 1
        return choice, when
