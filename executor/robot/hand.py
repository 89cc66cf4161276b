"""The hand's postures and the blind-grasp law, as data and pure functions.

Nothing here touches PyBullet: the simulated hand (``grip.py``) measures
contacts, calls these functions and applies what they return.

Blind grasp (Bae et al. 2012, as used by Kim et al. 2023 §2.3.2): the hand
knows no object model.  It closes until contact -- a *guarded* close, in which
a finger that touches holds still until every finger has touched, because most
object drift happens while closing -- and then each finger ``i`` pushes with

    f_i = k (c - p_i),        c = mean of the contact points p_i,

so that the forces sum to zero and have no moment about the contact centroid
``c`` whatever the object's shape (sum of (c - p_i) is zero by definition of
``c``, and (p_i - c) x k (c - p_i) = 0).  ``k`` is adjusted until the measured
summed normal force reaches the grip level's target.  Only contact positions,
normals and measured forces are used.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Final, Mapping

import numpy as np
from numpy.typing import NDArray
from telegrasp.executor.robot.urdf import FINGERS
from telegrasp.protocol.commands import Posture

Triple = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class PostureSpec:
    """One posture of Kim et al. 2023, Fig. 6.

    Attributes
    ----------
    spread : (float, float)
        Spread angles of fingers 1 and 2, rad (0: both close toward -x, facing
        the thumb; +-pi/2: facing each other).
    open_shape : mapping finger -> (proximal, middle, distal)
        Flexion angles of the open pre-shape, rad.
    close_velocity : mapping finger -> (proximal, middle, distal)
        Joint velocities of the closing motion, rad/s.  A finger absent from
        the mapping does not take part and keeps its open shape.
    torque_share : mapping finger -> float
        Relative torque budget of each finger's joints.  The thumb opposes two
        fingers in the parallel and envelope postures and needs about twice
        the torque of each so that the forces can cancel.
    grip_synergy : (float, float, float)
        How the flexion joints move together while squeezing: the proximal
        joint is driven with a torque, and joint ``j`` follows it by
        ``grip_synergy[j]`` radians per radian (0: holds its angle; -1 in the
        parallel posture keeps the pad's orientation so it stays flat).
        ``None`` means every joint is torque-driven on its own (the envelope
        wrap), with torques ``J^T f``.
    """

    spread: tuple[float, float]
    open_shape: Mapping[str, Triple]
    close_velocity: Mapping[str, Triple]
    torque_share: Mapping[str, float] = field(default_factory=dict)
    grip_synergy: Triple | None = (1.0, 0.0, 0.0)

    @property
    def active(self) -> tuple[str, ...]:
        """Fingers that close in this posture, in ``FINGERS`` order."""
        return tuple(f for f in FINGERS if f in self.close_velocity)


_DEG60: Final = float(np.deg2rad(60.0))
_DEG90: Final = float(np.pi / 2)

#: The four postures.  Closing velocities: the parallel close turns proximal
#: and middle joints in opposite senses so the pads stay vertical and flat;
#: the envelope close turns every joint to wrap; three-finger and pinch
#: mostly flex the proximal joint so the fingertips lead.
POSTURES: Final[Mapping[Posture, PostureSpec]] = {
    Posture.THREE_FINGER: PostureSpec(
        spread=(_DEG60, -_DEG60),
        open_shape={f: (-0.45, 0.25, 0.2) for f in FINGERS},
        close_velocity={f: (1.2, 0.3, 0.2) for f in FINGERS},
        torque_share={"f1": 1.0, "f2": 1.0, "thumb": 1.0},
    ),
    Posture.PARALLEL: PostureSpec(
        spread=(0.0, 0.0),
        open_shape={f: (-0.45, 0.45, 0.0) for f in FINGERS},
        close_velocity={f: (1.2, -1.2, 0.0) for f in FINGERS},
        torque_share={"f1": 1.0, "f2": 1.0, "thumb": 2.0},
        grip_synergy=(1.0, -1.0, 0.0),
    ),
    Posture.PINCH: PostureSpec(
        spread=(_DEG90, -_DEG90),
        open_shape={"f1": (-0.2, 0.3, 0.3), "f2": (-0.2, 0.3, 0.3), "thumb": (-0.8, 0.0, 0.0)},
        close_velocity={"f1": (1.2, 0.3, 0.3), "f2": (1.2, 0.3, 0.3)},
        torque_share={"f1": 1.0, "f2": 1.0},
    ),
    Posture.ENVELOPE: PostureSpec(
        spread=(0.0, 0.0),
        # The thumb opens less far and with its middle and distal joints curled: its tip
        # stays 67 mm from the hand's axis (103 mm with the fingers' open shape), so at
        # the 50 mm the operator's descents reach it clears an object 100 mm away
        # instead of resting on it (tests/test_envelope_approach.py).
        open_shape={"f1": (-0.7, 0.2, 0.2), "f2": (-0.7, 0.2, 0.2), "thumb": (-0.6, 0.5, 0.5)},
        close_velocity={f: (1.2, 0.9, 0.7) for f in FINGERS},
        torque_share={"f1": 1.0, "f2": 1.0, "thumb": 2.0},
        grip_synergy=(1.0, 0.75, 0.58),
    ),
}


class FingerAction(enum.StrEnum):
    """What one finger does in a guarded-close step."""

    CLOSE = "close"  # keep closing at the posture's velocity, soft torque
    HOLD = "hold"  # touched (or fully closed): stay where it is


def guarded_close_step(
    active: tuple[str, ...], touching: Mapping[str, bool], at_limit: Mapping[str, bool]
) -> tuple[dict[str, FingerAction], bool]:
    """One decision of the guarded close.

    Parameters
    ----------
    active : tuple of str
        Fingers of the posture.
    touching : mapping finger -> bool
        The finger has a contact now.
    at_limit : mapping finger -> bool
        The finger cannot close further (joint limits reached).

    Returns
    -------
    actions : dict finger -> FingerAction
    done : bool
        Every finger has touched or closed fully: the close is over.
    """
    actions = {
        f: FingerAction.HOLD if touching[f] or at_limit[f] else FingerAction.CLOSE
        for f in active
    }
    done = all(a is FingerAction.HOLD for a in actions.values())
    return actions, done


def balance_forces(
    points: NDArray[np.float64],
    normals: NDArray[np.float64],
    k: float,
    cone_cos: float = 0.6,
) -> NDArray[np.float64]:
    """Bae's balancing law: forces toward the centroid of the contact points.

    Parameters
    ----------
    points : ndarray, shape (n, 3)
        One contact point per touching finger, m (world frame).
    normals : ndarray, shape (n, 3)
        Unit inward normals (the direction each finger pushes the object).
    k : float
        Gain, N/m.
    cone_cos : float
        A force more than ``arccos(cone_cos)`` off its inward normal (outside a
        friction cone of about mu = 1.3) is replaced by a push of the same
        magnitude along the normal, so no finger is asked to pull or slide.

    Returns
    -------
    ndarray, shape (n, 3)
        The force each finger should apply to the object, N.
    """
    points = np.asarray(points, dtype=float)
    normals = np.asarray(normals, dtype=float)
    centroid = points.mean(axis=0)
    forces = k * (centroid - points)
    mags = np.linalg.norm(forces, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.einsum("ij,ij->i", forces, normals) / mags
    outside = ~(cos >= cone_cos)  # also catches 0/0 (a contact at the centroid)
    forces[outside] = normals[outside] * mags[outside, None]
    return forces


def regulate_gain(k: float, target_n: float, measured_n: float, rate: float = 0.05) -> float:
    """Multiplicative update of the balancing gain toward the force target.

    Parameters
    ----------
    k : float
        Current gain, N/m.
    target_n, measured_n : float
        Summed normal force wanted and measured, N.
    rate : float
        Fraction of the relative error corrected per update (small: contact
        forces are noisy step to step).

    Returns
    -------
    float
        The new gain, changed by at most 10 % per update (a contact-force
        spike must not collapse the grip).
    """
    err = (target_n - measured_n) / max(target_n, 1e-6)
    return float(k * np.clip(1.0 + rate * err, 0.9, 1.1))


@dataclass(slots=True)
class ForceWindow:
    """Moving mean of the summed grip force (for crush decisions).

    A single physics step can report an impact spike far above the steady
    force; a paper cup is crushed by a sustained squeeze, so the decision is
    made on the mean over a short window (``n`` steps).
    """

    n: int
    values: list[float] = field(default_factory=list)

    def push(self, value: float) -> float:
        """Add one sample (N) and return the current mean (N)."""
        self.values.append(value)
        if len(self.values) > self.n:
            del self.values[0]
        return float(np.mean(self.values))
