"""The datagram envelope around Table 2 bodies: pure text in, values out.

Every datagram is one line of printable ASCII, at most :data:`MAX_DATAGRAM`
bytes, of space-separated tokens in a fixed order (``protocol/PROTOCOL.md`` is
the normative grammar)::

    TG1 CMD sid=9f3a0c1d2e4b5a69 seq=17 ep=3fa9c01d body=[O,T,x,50] mac=<64 hex>
    TG1 HB sid=9f3a0c1d2e4b5a69 seq=5 ep=3fa9c01d mac=<64 hex>
    TG1 ACK sid=9f3a0c1d2e4b5a69 seq=17 ep=3fa9c01d pos=0.0,0.0,200.0 post=g grip=0 ...

The ``mac`` token, present when a key is configured, is the HMAC-SHA256 of all
the bytes before `` mac=``, in lower-case hex.  Parsing is strict and
canonical: ``format(parse(d)) == d`` for every accepted datagram, so golden
vectors pin the wire form exactly.

Two error types, as in h11: :class:`WireError` for what the peer sent (carries
the reason code to answer with), and ordinary exceptions for our own bugs.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import logging
import re
from dataclasses import dataclass, field, replace
from typing import Final, Union

from telegrasp.protocol.commands import Posture
from telegrasp.protocol.state import Marker, RobotState

_log = logging.getLogger(__name__)

VERSION: Final[str] = "TG1"
MAX_DATAGRAM: Final[int] = 512
MAC_LEN: Final[int] = 64
_MAC_SEP: Final[bytes] = b" mac="

#: The sender-session id of a bare Table 2 body (no envelope).
BARE: Final[str] = "-"


class Kind(str, enum.Enum):
    """Datagram kinds (the second token)."""

    CMD = "CMD"  # commander -> executor: one Table 2 command
    HB = "HB"  # commander -> executor: heartbeat (feeds the watchdog)
    ACK = "ACK"  # executor -> commander: command accepted, motion begins
    NAK = "NAK"  # executor -> commander: refused, with a reason code
    DONE = "DONE"  # executor -> commander: the motion of an accepted command ended
    HBA = "HBA"  # executor -> commander: heartbeat answer, carries state


REQUEST_KINDS: Final = frozenset({Kind.CMD, Kind.HB})


class WireError(ValueError):
    """A datagram the peer got wrong.

    Attributes
    ----------
    code : str
        Reason code from PROTOCOL.md's table (``MALFORMED``, ``OVERSIZE``, ...).
    sid, seq : str or None, int or None
        The sender session and sequence number, when they could be read, so a
        refusal can name the request it answers.
    """

    def __init__(self, code: str, detail: str, sid: str | None = None, seq: int | None = None):
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail
        self.sid = sid
        self.seq = seq


@dataclass(frozen=True, slots=True)
class Request:
    """A commander datagram: a command (``CMD``) or a heartbeat (``HB``).

    ``body`` is the Table 2 text for ``CMD`` and ``None`` for ``HB``; it is
    kept as text here because a bad body is refused per request, after the
    sequence check (see :mod:`protocol.session`).
    """

    kind: Kind
    sid: str
    seq: int
    epoch: str
    body: str | None = None

    def __str__(self) -> str:
        head = f"{VERSION} {self.kind.value} sid={self.sid} seq={self.seq} ep={self.epoch}"
        return head if self.body is None else f"{head} body={self.body}"


@dataclass(frozen=True, slots=True)
class Reply:
    """An executor datagram: ``ACK``, ``NAK``, ``DONE`` or ``HBA``.

    Attributes
    ----------
    result : str or None
        ``NAK``: the reason code.  ``DONE``: ``ok`` or the failure's code.
        ``ACK`` / ``HBA``: ``None``.
    state : RobotState
        The executor's robot state when the reply was made.
    done_seq, done_result : int, str
        The last completed command of this session and how it ended (``0``
        and ``-`` when none): lets the commander learn of a completion whose
        ``DONE`` datagram was lost.
    clock_us : (int, int) or None
        ``HBA`` only: the executor's wall clock when it received the heartbeat
        and when it answered, microseconds since the Unix epoch (PROTOCOL.md
        §6.1); None: not reported.
    """

    kind: Kind
    sid: str
    seq: int | None
    epoch: str
    state: RobotState
    result: str | None = None
    done_seq: int = 0
    done_result: str = "-"
    clock_us: tuple[int, int] | None = None

    def __str__(self) -> str:
        seq = "-" if self.seq is None else str(self.seq)
        parts = [VERSION, self.kind.value, f"sid={self.sid}", f"seq={seq}", f"ep={self.epoch}"]
        if self.kind is Kind.NAK:
            parts.append(f"reason={self.result}")
        elif self.kind is Kind.DONE:
            parts.append(f"result={self.result}")
        s = self.state
        parts += [
            f"pos={s.x_mm:.1f},{s.y_mm:.1f},{s.z_mm:.1f}",
            f"post={s.posture.value}",
            f"grip={s.grip}",
            f"hold={int(s.holding)}",
            f"crush={int(s.crushed)}",
            f"busy={int(s.busy)}",
            f"done={self.done_seq}:{self.done_result}",
        ]
        if s.objects is not None:
            parts.append(f"obj={_format_markers(s.objects)}")
        if s.boxes is not None:
            parts.append(f"box={_format_markers(s.boxes)}")
        if self.clock_us is not None:
            parts.append(f"clk={self.clock_us[0]}:{self.clock_us[1]}")
        return " ".join(parts)


def _format_markers(markers: tuple[Marker, ...]) -> str:
    if not markers:
        return "-"
    return ",".join(f"{m.id}:{m.u}:{m.v}:{m.x_mm}:{m.y_mm}" for m in markers)


def _parse_markers(text: str | None, what: str) -> tuple[Marker, ...] | None:
    if text is None:
        return None
    if text == "-":
        return ()
    out = []
    seen = set()
    for item in text.split(","):
        i, u, v, x, y = (int(t) for t in item.split(":"))
        if i in seen:
            raise WireError("MALFORMED", f"{what} id {i} listed twice")
        seen.add(i)
        out.append(Marker(i, u, v, x, y))
    return tuple(out)


Message = Union[Request, Reply]

# --- grammar -------------------------------------------------------------------
_SID = r"[0-9a-f]{16}"
_SEQ = r"[1-9][0-9]{0,17}"
_EP = r"(?:0|[0-9a-f]{8})"
_CODE = r"[A-Z][A-Z0-9_]{1,23}"
_NUM = r"-?(?:0|[1-9][0-9]{0,4})\.[0-9]"
_BODY = r"\[[ -~]{1,40}?\]"
# Autonomous-mode markers: id:u:v:x:y (pixels, mm), at most 16 of them, or "-" for none.
_PIX = r"(?:0|[1-9][0-9]{0,3})"
_MM = r"(?:0|-?[1-9][0-9]{0,3})"
_MARKER = rf"[1-9][0-9]?:{_PIX}:{_PIX}:{_MM}:{_MM}"
_MARKERS = rf"(?:-|{_MARKER}(?:,{_MARKER}){{0,15}})"
# The executor's wall clock, microseconds since the Unix epoch (§6.1).
_US = r"(?:0|[1-9][0-9]{0,17})"
_REQ_HEAD = re.compile(rf"(CMD|HB) sid=({_SID}) seq=({_SEQ}) ep=({_EP})(?: body=(\S+))?")
_REP_HEAD = re.compile(
    rf"(ACK|NAK|DONE|HBA) sid=({_SID}|-) seq=({_SEQ}|-) ep=({_EP})"
    rf"(?: (?:reason|result)=({_CODE}|ok))?"
    rf" pos=({_NUM}),({_NUM}),({_NUM}) post=([gpme]) grip=([0-3]) hold=([01]) crush=([01])"
    rf" busy=([01]) done=(0|{_SEQ}):({_CODE}|ok|-)"
    rf"(?: obj=({_MARKERS}))?(?: box=({_MARKERS}))?"
    rf"(?: clk=({_US}):({_US}))?"
)
_LOOSE = re.compile(rf"(\w+) sid=({_SID}) seq=({_SEQ})")
_BODY_RE = re.compile(_BODY)


def sign(unsigned: bytes, key: bytes) -> bytes:
    """Append the ``mac`` token to ``unsigned`` (HMAC-SHA256, lower-case hex)."""
    tag = hmac.new(key, unsigned, hashlib.sha256).hexdigest().encode()
    return unsigned + _MAC_SEP + tag


def split_mac(data: bytes) -> tuple[bytes, bytes | None]:
    """Split a datagram into (signed part, tag) ; tag is ``None`` when absent."""
    head, sep, tag = data.rpartition(_MAC_SEP)
    if not sep:
        return data, None
    return head, tag


def verify(data: bytes, key: bytes) -> bytes | None:
    """The signed part of ``data`` when its tag is valid for ``key``, else ``None``.

    The comparison is constant-time (:func:`hmac.compare_digest`).
    """
    head, tag = split_mac(data)
    if tag is None or len(tag) != MAC_LEN:
        return None
    expected = hmac.new(key, head, hashlib.sha256).hexdigest().encode()
    return head if hmac.compare_digest(expected, tag) else None


def encode(message: Message, key: bytes | None = None) -> bytes:
    """Wire bytes of ``message``, signed when ``key`` is given.

    A reply whose autonomous-mode markers would not fit in
    :data:`MAX_DATAGRAM` loses markers from the end of its lists, objects
    first (PROTOCOL.md §4.1: the executor lists the nearest first), until it
    fits; everything else in a datagram is bounded by the grammar.
    """
    if isinstance(message, Reply) and (message.state.objects or message.state.boxes):
        message = _within_grammar(message)
    out = _signed(message, key)
    while len(out) > MAX_DATAGRAM and isinstance(message, Reply):
        s = message.state
        if s.objects:
            s = replace(s, objects=s.objects[:-1])
        elif s.boxes:
            s = replace(s, boxes=s.boxes[:-1])
        else:
            break
        message = replace(message, state=s)
        out = _signed(message, key)
    if len(out) > MAX_DATAGRAM:  # our own bug: every field is bounded
        raise AssertionError(f"datagram of {len(out)} bytes exceeds {MAX_DATAGRAM}")
    return out


#: Most markers one ``obj=`` or ``box=`` token may carry (the grammar's bound).
MAX_MARKERS: Final[int] = 16


def _marker_ok(m: Marker) -> bool:
    return (1 <= m.id <= 99 and 0 <= m.u <= 9999 and 0 <= m.v <= 9999
            and -9999 <= m.x_mm <= 9999 and -9999 <= m.y_mm <= 9999)


def _keep(markers: tuple[Marker, ...] | None) -> tuple[Marker, ...] | None:
    if markers is None:
        return None
    out: list[Marker] = []
    seen: set[int] = set()
    for m in markers:
        if _marker_ok(m) and m.id not in seen and len(out) < MAX_MARKERS:
            out.append(m)
            seen.add(m.id)
    if len(out) != len(markers):
        _log.warning("left %d marker(s) out of a reply: outside the grammar (id 1..99, "
                     "pixels 0..9999, mm within +-9999, unique ids, at most %d)",
                     len(markers) - len(out), MAX_MARKERS)
    return tuple(out)


def _within_grammar(reply: Reply) -> Reply:
    """The reply with only the markers the grammar can carry (a marker off the frame,
    say, would make every reply unparseable for the commander)."""
    s = reply.state
    kept = replace(s, objects=_keep(s.objects), boxes=_keep(s.boxes))
    return reply if kept == s else replace(reply, state=kept)


def _signed(message: Message, key: bytes | None) -> bytes:
    raw = str(message).encode("ascii")
    return sign(raw, key) if key is not None else raw


def check_text(data: bytes) -> str:
    """Decode a datagram's bytes as printable ASCII, or raise :class:`WireError`.

    Raises ``OVERSIZE`` past :data:`MAX_DATAGRAM` bytes and ``NON_ASCII`` for
    any byte outside 0x20..0x7e (a trailing ``\\n`` is tolerated, for
    ``printf ... | nc -u`` by hand).
    """
    if len(data) > MAX_DATAGRAM:
        raise WireError("OVERSIZE", f"{len(data)} bytes > {MAX_DATAGRAM}")
    if data.endswith(b"\n"):
        data = data[:-1]
        if data.endswith(b"\r"):
            data = data[:-1]
    if not data:
        raise WireError("MALFORMED", "empty datagram")
    if any(b < 0x20 or b > 0x7E for b in data):
        raise WireError("NON_ASCII", "bytes outside printable ASCII")
    return data.decode("ascii")


def is_bare(text: str) -> bool:
    """True when ``text`` is a bare Table 2 body rather than an envelope."""
    return text.startswith("[")


def parse_request(text: str) -> Request:
    """Parse the signed part of a commander datagram (no ``mac`` token).

    Raises
    ------
    WireError
        ``VERSION`` for another protocol version, ``MALFORMED`` otherwise.
    """
    version, _, rest = text.partition(" ")
    if version != VERSION:
        if version.startswith("TG"):
            raise WireError("VERSION", f"protocol {version!r} is not {VERSION}")
        raise WireError("MALFORMED", "does not start with " + VERSION)
    m = _REQ_HEAD.fullmatch(rest)
    if m is None:
        loose = _LOOSE.match(rest)
        sid, seq = (loose.group(2), int(loose.group(3))) if loose else (None, None)
        raise WireError("MALFORMED", "envelope does not match the grammar", sid, seq)
    kind = Kind(m.group(1))
    body = m.group(5)
    if (kind is Kind.CMD) != (body is not None):
        raise WireError(
            "MALFORMED",
            f"{kind.value} {'needs' if kind is Kind.CMD else 'takes no'} body",
            m.group(2),
            int(m.group(3)),
        )
    if body is not None and not _BODY_RE.fullmatch(body):
        raise WireError(
            "MALFORMED", "body is not [...] of at most 40 characters", m.group(2), int(m.group(3))
        )
    return Request(kind, m.group(2), int(m.group(3)), m.group(4), body)


def parse_reply(text: str) -> Reply:
    """Parse the signed part of an executor datagram (no ``mac`` token)."""
    version, _, rest = text.partition(" ")
    if version != VERSION:
        raise WireError("VERSION", f"protocol {version!r} is not {VERSION}")
    m = _REP_HEAD.fullmatch(rest)
    if m is None:
        raise WireError("MALFORMED", "reply does not match the grammar")
    kind = Kind(m.group(1))
    result = m.group(5)
    needs_result = kind in (Kind.NAK, Kind.DONE)
    if needs_result != (result is not None) or (kind is Kind.NAK and result == "ok"):
        raise WireError("MALFORMED", f"{kind.value} result token wrong")
    label = "reason" if kind is Kind.NAK else "result"
    if result is not None and f" {label}={result} " not in rest:
        raise WireError("MALFORMED", f"{kind.value} must use {label}=")
    state = RobotState(
        x_mm=float(m.group(6)),
        y_mm=float(m.group(7)),
        z_mm=float(m.group(8)),
        posture=Posture(m.group(9)),
        grip=int(m.group(10)),
        holding=m.group(11) == "1",
        crushed=m.group(12) == "1",
        busy=m.group(13) == "1",
        objects=_parse_markers(m.group(16), "object"),
        boxes=_parse_markers(m.group(17), "box"),
    )
    seq = None if m.group(3) == "-" else int(m.group(3))
    clock = None
    if m.group(18) is not None:
        if kind is not Kind.HBA:
            raise WireError("MALFORMED", f"{kind.value} carries no clk token")
        clock = (int(m.group(18)), int(m.group(19)))
        if clock[1] < clock[0]:
            raise WireError("MALFORMED", "clk answers before it received")
    return Reply(kind, m.group(2), seq, m.group(4), state, result, int(m.group(14)),
                 m.group(15), clock)


@dataclass
class Counters:
    """Monotonic counters a shell exposes as statistics."""

    values: dict[str, int] = field(default_factory=dict)

    def inc(self, name: str, by: int = 1) -> None:
        self.values[name] = self.values.get(name, 0) + by

    def __getitem__(self, name: str) -> int:
        return self.values.get(name, 0)
