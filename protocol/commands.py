"""The command language of Kim et al. 2023, Table 2: pure values, no I/O.

Canonical wire form (commas, no spaces)::

    [O,T,x,50]    translate the grasp centre +50 mm along x
    [O,G,g,2]     grasp in the three-finger posture at grip level 2 (50 %)
    [O,R,p,0]     release / pre-shape into the parallel posture's open shape
    [S]           stop at once, hold position and grip

`parse_body` is strict: anything that is not exactly one of these forms raises
:class:`BodyError` with a reason code (see ``protocol/PROTOCOL.md``).  The
parser accepts nothing the formatter would not produce, so ``str(parse_body(s))
== s`` for every accepted ``s``.
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass
from typing import Final, Union


class Axis(str, enum.Enum):
    """A Cartesian axis of the executor's table frame."""

    X = "x"
    Y = "y"
    Z = "z"


class Posture(str, enum.Enum):
    """A hand posture (Kim et al. 2023, Fig. 6)."""

    THREE_FINGER = "g"
    PARALLEL = "p"
    PINCH = "m"
    ENVELOPE = "e"


#: Grip level -> fraction of the hand's maximum force (DESIGN §1).
GRIP_FRACTION: Final[dict[int, float]] = {1: 0.2, 2: 0.5, 3: 1.0}

#: Largest translation one command may ask for, in mm (Table 2: -100 to 100).
MAX_STEP_MM: Final[int] = 100


class BodyError(ValueError):
    """A command body that is not valid Table 2 text.

    Attributes
    ----------
    code : str
        The reason code sent back in the refusal (``BAD_BODY`` or
        ``OUT_OF_RANGE``).
    """

    def __init__(self, code: str, detail: str) -> None:
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail


@dataclass(frozen=True, slots=True)
class Translate:
    """Move the grasp centre ``mm`` millimetres along ``axis`` (straight line)."""

    axis: Axis
    mm: int

    def __post_init__(self) -> None:
        if not isinstance(self.mm, int) or isinstance(self.mm, bool):
            raise BodyError("BAD_BODY", f"translation must be an integer of mm, got {self.mm!r}")
        if self.mm == 0 or abs(self.mm) > MAX_STEP_MM:
            raise BodyError(
                "OUT_OF_RANGE",
                f"translation {self.mm} mm is outside -{MAX_STEP_MM}..{MAX_STEP_MM} (non-zero)",
            )

    def __str__(self) -> str:
        return f"[O,T,{self.axis.value},{self.mm}]"


@dataclass(frozen=True, slots=True)
class Grasp:
    """Close the hand in ``posture`` at grip ``level`` (1, 2, 3), then ascend."""

    posture: Posture
    level: int

    def __post_init__(self) -> None:
        if self.level not in GRIP_FRACTION or isinstance(self.level, bool):
            raise BodyError("OUT_OF_RANGE", f"grip level {self.level!r} is not 1, 2 or 3")

    @property
    def force_fraction(self) -> float:
        """Fraction of the hand's maximum force this level asks for."""
        return GRIP_FRACTION[self.level]

    def __str__(self) -> str:
        return f"[O,G,{self.posture.value},{self.level}]"


@dataclass(frozen=True, slots=True)
class Release:
    """Open the hand into ``posture``'s open shape (releases what it holds)."""

    posture: Posture

    def __str__(self) -> str:
        return f"[O,R,{self.posture.value},0]"


@dataclass(frozen=True, slots=True)
class Stop:
    """Halt any motion at once; hold position and grip."""

    def __str__(self) -> str:
        return "[S]"


#: Largest candidate id an autonomous grasp may name, and largest box number.
MAX_OBJECT_ID: Final[int] = 99
MAX_BOX_ID: Final[int] = 9


@dataclass(frozen=True, slots=True)
class AutoGrasp:
    """Autonomous-mode extension (PROTOCOL.md §2.1, not in Table 2).

    Plan and execute a grasp of candidate ``obj`` from the executor's latest
    reported candidate list (the reply's ``obj=`` token), then lift it.
    """

    obj: int

    def __post_init__(self) -> None:
        if isinstance(self.obj, bool) or not isinstance(self.obj, int) or not (
            1 <= self.obj <= MAX_OBJECT_ID
        ):
            raise BodyError("OUT_OF_RANGE", f"object id {self.obj!r} is not 1..{MAX_OBJECT_ID}")

    def __str__(self) -> str:
        return f"[A,G,{self.obj}]"


@dataclass(frozen=True, slots=True)
class AutoPlace:
    """Autonomous-mode extension (PROTOCOL.md §2.1, not in Table 2).

    Carry the held object to box ``box`` (the reply's ``box=`` token) and
    release it there.
    """

    box: int

    def __post_init__(self) -> None:
        if isinstance(self.box, bool) or not isinstance(self.box, int) or not (
            1 <= self.box <= MAX_BOX_ID
        ):
            raise BodyError("OUT_OF_RANGE", f"box {self.box!r} is not 1..{MAX_BOX_ID}")

    def __str__(self) -> str:
        return f"[A,P,{self.box}]"


Command = Union[Translate, Grasp, Release, Stop, AutoGrasp, AutoPlace]

# One regular expression per Table 2 row; the value part is matched loosely
# (any sign and digits) so that an out-of-range number gets OUT_OF_RANGE and
# not BAD_BODY.  Leading zeros and "+" are not canonical and are refused.
_INT = r"(-?(?:0|[1-9][0-9]{0,5}))"
_TRANSLATE = re.compile(r"\[O,T,([xyz]),%s\]" % _INT)
_GRASP = re.compile(r"\[O,G,([gpme]),%s\]" % _INT)
_RELEASE = re.compile(r"\[O,R,([gpme]),%s\]" % _INT)
_AUTO = re.compile(r"\[A,([GP]),%s\]" % _INT)


def parse_body(text: str) -> Command:
    """Parse one Table 2 command body.

    Parameters
    ----------
    text : str
        The body exactly as on the wire, e.g. ``"[O,T,x,50]"``.

    Returns
    -------
    Command
        A frozen value whose ``str()`` is ``text``.

    Raises
    ------
    BodyError
        ``BAD_BODY`` when the text matches no Table 2 form, ``OUT_OF_RANGE``
        when the form is right but the value is not allowed.
    """
    if text == "[S]":
        return Stop()
    if m := _TRANSLATE.fullmatch(text):
        return Translate(Axis(m.group(1)), int(m.group(2)))
    if m := _GRASP.fullmatch(text):
        return Grasp(Posture(m.group(1)), int(m.group(2)))
    if m := _RELEASE.fullmatch(text):
        if m.group(2) != "0":
            raise BodyError("OUT_OF_RANGE", f"release value must be 0, got {m.group(2)}")
        return Release(Posture(m.group(1)))
    if m := _AUTO.fullmatch(text):
        value = int(m.group(2))
        return AutoGrasp(value) if m.group(1) == "G" else AutoPlace(value)
    shown = text if len(text) <= 40 else text[:37] + "..."
    raise BodyError("BAD_BODY", f"{shown!r} is not a Table 2 or autonomous-mode command")
