"""One ``Reason`` enum, and it is PROTOCOL.md §8's table exactly."""

from __future__ import annotations

import re
from pathlib import Path

import telegrasp.protocol
from telegrasp.protocol.reasons import Reason

PROTOCOL_MD = Path(telegrasp.protocol.__file__).parent / "PROTOCOL.md"


def _section_8_codes() -> list[str]:
    text = PROTOCOL_MD.read_text(encoding="utf-8")
    section = text[text.index("## 8. Reason codes") : text.index("## 9.")]
    return re.findall(r"^\| `([A-Z_]+)` \|", section, re.M)


def test_reason_enum_is_section_8_in_order() -> None:
    codes = _section_8_codes()
    assert len(codes) > 20
    assert [r.value for r in Reason] == codes


def test_reason_is_its_code() -> None:
    assert Reason.BUSY == "BUSY" and f"{Reason.STALE}" == "STALE"
    assert all(r.name == r.value for r in Reason)


def test_robot_descriptions_name_only_protocol_codes() -> None:
    from telegrasp.executor.robot.reasons import REASONS

    assert set(REASONS) <= set(Reason)
