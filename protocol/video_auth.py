"""The video hello: who may receive the MPEG-TS stream, pure (no sockets, no clock).

When a key is configured, the executor's TCP video server opens every
connection with a challenge and sends no byte of the stream until the viewer
has answered it with the pre-shared key of the command link (PROTOCOL.md §10)::

    server: TGV1 HELLO nonce=<32 hex>\\n
    client: TGV1 AUTH role=commander cnonce=<32 hex> mac=<64 hex>\\n
    server: TGV1 OK mac=<64 hex>\\n          (then the TS bytes)
        or: TGV1 FULL mac=<64 hex>\\n        (then it closes: no viewer place left)

Each ``mac`` is HMAC-SHA256 over :data:`LABEL` and every byte of the
conversation before its own `` mac=`` token, so it binds both nonces, the
role and the answer.  :data:`LABEL` holds a NUL byte, which no command-link
datagram can (they are printable ASCII), so a tag of one link is never valid
on the other.  The server's tag proves the key to the viewer as well, so a
commander never shows video from a server that does not hold it.

:class:`ServerHandshake` and :class:`ClientHandshake` are the two sides as
byte-in, byte-out objects; the sockets and deadlines are the caller's.  Two
error kinds, as on the command link: :class:`VideoAuthError` for what the
peer got wrong (carries a reason code), ordinary exceptions for our bugs.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import re
from dataclasses import dataclass
from typing import Final

VIDEO_VERSION: Final[str] = "TGV1"
#: Prefix of every tag's input; the NUL keeps it apart from command-link datagrams.
LABEL: Final[bytes] = b"TGV1 video hello\x00"
NONCE_BYTES: Final[int] = 16
#: No hello line is longer (the longest is an AUTH of role ``commander``: 134 bytes).
MAX_LINE: Final[int] = 160
#: What the server may send before the hello ends: any TS packet starts with this.
TS_SYNC: Final[int] = 0x47

_HEX32 = r"[0-9a-f]{32}"
_HEX64 = r"[0-9a-f]{64}"
_HELLO_RE = re.compile(rf"TGV1 HELLO nonce=({_HEX32})\n")
_AUTH_RE = re.compile(rf"TGV1 AUTH role=(commander|viewer) cnonce=({_HEX32}) mac=({_HEX64})\n")
_ANSWER_RE = re.compile(rf"TGV1 (OK|FULL) mac=({_HEX64})\n")
_MAC_SEP: Final[bytes] = b" mac="


class Role(str, enum.Enum):
    """Who is asking for the stream."""

    COMMANDER = "commander"  # the commander's own receiver: always gets a place
    VIEWER = "viewer"  # anyone else holding the key (video-view, a recorder)


class Status(str, enum.Enum):
    """The server's answer to an authenticated viewer."""

    OK = "OK"  # the stream follows
    FULL = "FULL"  # every viewer place is taken; the server closes


class VideoAuthError(ValueError):
    """The peer failed the hello.

    Attributes
    ----------
    code : str
        ``MALFORMED`` (not a hello line), ``VERSION`` (another TGV version),
        ``AUTH`` (the tag does not verify), ``PLAIN`` (the server sent the
        stream without a hello: it has no key), ``FULL`` (no viewer place).
    """

    def __init__(self, code: str, detail: str) -> None:
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail


def tag(key: bytes, transcript: bytes) -> str:
    """HMAC-SHA256 of :data:`LABEL` + ``transcript``, lower-case hex."""
    return hmac.new(key, LABEL + transcript, hashlib.sha256).hexdigest()


def _check_nonce(nonce: bytes, what: str) -> None:
    if len(nonce) != NONCE_BYTES:
        raise ValueError(f"{what} must be {NONCE_BYTES} bytes, got {len(nonce)}")


def encode_hello(nonce: bytes) -> bytes:
    """The server's first line: its fresh random ``nonce`` (16 bytes)."""
    _check_nonce(nonce, "nonce")
    return f"{VIDEO_VERSION} HELLO nonce={nonce.hex()}\n".encode("ascii")


def encode_auth(key: bytes, hello: bytes, cnonce: bytes, role: Role) -> bytes:
    """The client's answer to the server's ``hello`` line (LF included)."""
    _check_nonce(cnonce, "cnonce")
    head = f"{VIDEO_VERSION} AUTH role={role.value} cnonce={cnonce.hex()}".encode("ascii")
    return head + b" mac=" + tag(key, hello + head).encode("ascii") + b"\n"


def encode_answer(key: bytes, hello: bytes, auth: bytes, status: Status) -> bytes:
    """The server's answer to a verified ``auth`` line."""
    head = f"{VIDEO_VERSION} {status.value}".encode("ascii")
    return head + b" mac=" + tag(key, hello + auth + head).encode("ascii") + b"\n"


def _split_line(buf: bytes) -> tuple[bytes, bytes] | None:
    """(line with its LF, rest), or None while the line is incomplete."""
    end = buf.find(b"\n")
    if end < 0:
        if len(buf) >= MAX_LINE:
            raise VideoAuthError("MALFORMED", f"no line end within {MAX_LINE} bytes")
        return None
    if end + 1 > MAX_LINE:
        raise VideoAuthError("MALFORMED", f"a line longer than {MAX_LINE} bytes")
    return buf[: end + 1], buf[end + 1 :]


def _match(pattern: re.Pattern[str], line: bytes, what: str) -> re.Match[str]:
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        raise VideoAuthError("MALFORMED", f"{what}: not ASCII") from None
    m = pattern.fullmatch(text)
    if m is None:
        if text.startswith("TGV") and not text.startswith(VIDEO_VERSION + " "):
            raise VideoAuthError("VERSION", f"{what}: {text.split(' ', 1)[0]!r}, not TGV1")
        raise VideoAuthError("MALFORMED", f"{what}: {text[:60]!r}")
    return m


def _verify(key: bytes, transcript: bytes, line: bytes, got: str) -> bool:
    signed = transcript + line[: line.rindex(_MAC_SEP)]
    return hmac.compare_digest(tag(key, signed), got)


@dataclass(frozen=True)
class Admitted:
    """The viewer proved the key."""

    role: Role
    answer_for: bytes  # the verified AUTH line, for :meth:`ServerHandshake.answer`
    rest: bytes  # bytes the viewer sent after its AUTH line


class ServerHandshake:
    """The server's side of one connection's hello.

    Parameters
    ----------
    key : bytes
        The pre-shared key.
    nonce : bytes
        16 fresh random bytes (the caller draws them, e.g. ``os.urandom``).

    Send :attr:`hello` at once; feed what the viewer sends to :meth:`receive`
    until it returns :class:`Admitted` (or raises: drop the connection); then
    send :meth:`answer`.
    """

    def __init__(self, key: bytes, nonce: bytes) -> None:
        self.key = key
        self.hello = encode_hello(nonce)
        self._buf = b""

    def receive(self, data: bytes) -> Admitted | None:
        """Bytes from the viewer; None while its AUTH line is incomplete.

        Raises
        ------
        VideoAuthError
            The line is malformed or its tag does not verify.
        """
        self._buf += data
        split = _split_line(self._buf)
        if split is None:
            return None
        line, rest = split
        m = _match(_AUTH_RE, line, "viewer's AUTH")
        if not _verify(self.key, self.hello, line, m.group(3)):
            raise VideoAuthError("AUTH", "the viewer's tag does not verify (wrong key?)")
        return Admitted(Role(m.group(1)), line, rest)

    def answer(self, admitted: Admitted, status: Status) -> bytes:
        """The signed answer line for an admitted viewer."""
        return encode_answer(self.key, self.hello, admitted.answer_for, status)


class ClientHandshake:
    """The viewer's side of the hello.

    Parameters
    ----------
    key : bytes
        The pre-shared key.
    cnonce : bytes
        16 fresh random bytes.
    role : Role
        ``COMMANDER`` for the commander's own receiver, else ``VIEWER``.

    Feed the server's bytes to :meth:`receive`; send what it returns; it
    returns ``(b"", rest)`` once the server's answer verified, where ``rest``
    is the first bytes of the stream.
    """

    def __init__(self, key: bytes, cnonce: bytes, role: Role) -> None:
        _check_nonce(cnonce, "cnonce")
        self.key = key
        self.cnonce = cnonce
        self.role = role
        self._buf = b""
        self._hello: bytes | None = None
        self._auth: bytes | None = None
        self.done = False

    def receive(self, data: bytes) -> tuple[bytes, bytes] | None:
        """Bytes from the server.

        Returns
        -------
        (bytes, bytes) or None
            ``(to_send, b"")`` after the server's HELLO: the AUTH line to send;
            ``(b"", stream)`` after its OK: the hello is over and ``stream``
            holds the bytes after it; None while a line is incomplete.

        Raises
        ------
        VideoAuthError
            ``PLAIN`` when the server sends TS at once (it has no key), ``FULL``
            when it has no viewer place, ``AUTH``/``MALFORMED``/``VERSION``
            otherwise.
        """
        if self.done:
            raise RuntimeError("the hello is over; feed the demuxer")
        self._buf += data
        if self._hello is None and self._buf[:1] == bytes([TS_SYNC]):
            raise VideoAuthError(
                "PLAIN", "the server sent the stream without a hello (it has no key)"
            )
        split = _split_line(self._buf)
        if split is None:
            return None
        line, rest = split
        self._buf = rest
        if self._hello is None:
            _match(_HELLO_RE, line, "server's HELLO")
            self._hello = line
            if rest:
                raise VideoAuthError("MALFORMED", "the server sent more before our AUTH")
            self._auth = encode_auth(self.key, line, self.cnonce, self.role)
            return self._auth, b""
        assert self._auth is not None
        m = _match(_ANSWER_RE, line, "server's answer")
        if not _verify(self.key, self._hello + self._auth, line, m.group(2)):
            raise VideoAuthError("AUTH", "the server's tag does not verify (wrong key?)")
        if m.group(1) == Status.FULL.value:
            raise VideoAuthError("FULL", "every viewer place of the server is taken")
        self.done = True
        self._buf = b""
        return b"", rest
