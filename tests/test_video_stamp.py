"""The capture stamp SEI: golden bytes, both halves of the contract, NAL helpers."""

from __future__ import annotations

import re

import pytest
from hypothesis import given
from hypothesis import strategies as st
from telegrasp.protocol.video_stamp import (
    Stamp,
    build_sei,
    escape_rbsp,
    find_stamp,
    insert_stamp,
    is_irap,
    nal_types,
    unescape_rbsp,
)

# The wire form pinned: start code, NAL header 4e 01 (prefix SEI), payload type 5,
# size 38 (0x26), UUID, version 1, reserved, stream id, seq 256, time 0, with
# emulation-prevention bytes after every two zeros, then the stop bit 0x80.
GOLDEN = bytes.fromhex(
    "000000014e0105"
    "26"
    "27285a15ac1f4275b1cbe3566df90de6"
    "01"
    "00"
    "01020304"
    "000003000003000003010000030000030000030000030080"
)

VPS, SPS, PPS = (
    b"\x00\x00\x00\x01\x40\x01\xaa",
    b"\x00\x00\x01\x42\x01\xbb",
    b"\x00\x00\x01\x44\x01\xcc",
)
IDR = b"\x00\x00\x01\x28\x01\xaf\x00\x10"  # type 20 IDR_N_LP
TRAIL = b"\x00\x00\x00\x01\x02\x01\xd0"  # type 1 TRAIL_R


def test_golden_bytes() -> None:
    assert build_sei(0x01020304, 256, 0) == GOLDEN


def test_reader_decodes_the_golden_bytes() -> None:
    assert find_stamp(GOLDEN) == Stamp(0x01020304, 256, 0)


@given(
    st.integers(0, 2**32 - 1),
    st.integers(0, 2**64 - 1),
    st.integers(-(2**63), 2**63 - 1),
)
def test_round_trip_any_values(stream_id: int, seq: int, t_ns: int) -> None:
    sei = build_sei(stream_id, seq, t_ns)
    # No start-code emulation inside the NAL unit.
    assert not re.search(b"\x00\x00[\x00-\x02]", sei[4:])
    assert find_stamp(TRAIL + sei) == Stamp(stream_id, seq, t_ns)


@given(st.binary(max_size=64))
def test_escape_unescape_inverse(data: bytes) -> None:
    escaped = escape_rbsp(data)
    assert not re.search(b"\x00\x00[\x00-\x03](?<!\x00\x00\x03)", escaped)
    assert unescape_rbsp(escaped) == data


def test_stamp_goes_before_the_first_slice() -> None:
    au = VPS + SPS + PPS + IDR
    stamped = insert_stamp(au, build_sei(1, 2, 3))
    assert nal_types(stamped) == [32, 33, 34, 39, 20]
    assert find_stamp(stamped) == Stamp(1, 2, 3)
    assert stamped.endswith(IDR)


def test_irap_detection() -> None:
    assert is_irap(VPS + SPS + PPS + IDR)
    assert not is_irap(TRAIL)
    assert not is_irap(b"")


@pytest.mark.parametrize(
    "payload",
    [
        b"\x05\x26" + b"\x00" * 38 + b"\x80",  # wrong UUID
        b"\x05\x10" + bytes(16) + b"\x80",  # wrong size
        b"\x04\x26" + GOLDEN[7:-1],  # wrong payload type (registered user data)
        b"\x05\xff",  # truncated
    ],
)
def test_foreign_or_broken_sei_is_not_a_stamp(payload: bytes) -> None:
    assert find_stamp(b"\x00\x00\x01\x4e\x01" + escape_rbsp(payload)) is None


def test_version_other_than_1_is_ignored() -> None:
    sei = bytearray(build_sei(9, 9, 9))
    assert sei[24] == 1  # version byte: after start code 4, header 2, type 1, size 1, UUID 16
    sei[24] = 2
    assert find_stamp(bytes(sei)) is None
