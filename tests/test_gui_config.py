"""GUI configuration: the block layout file, validation, scaling."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError
from telegrasp.commander.gui.config import BlockLayout, BlockSpec, GuiConfig, load_block_layout
from telegrasp.commander.gui.layout import resolve_layout
from telegrasp.shared.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_blocks_toml_is_the_default_layout() -> None:
    layout = load_block_layout(ROOT / "configs" / "blocks.toml")
    assert layout == BlockLayout()
    assert [b.freq_hz for b in layout.block] == [5.0, 6.0, 7.0, 8.0, 9.0, 11.0]


def _blocks(**change: object) -> list[BlockSpec]:
    blocks = list(BlockLayout().block)
    blocks[0] = blocks[0].model_copy(update=change)
    return blocks


@pytest.mark.parametrize(
    ("blocks", "message"),
    [
        (BlockLayout().block[:5], "exactly 6 blocks"),
        (_blocks(freq_hz=6.0), "must differ"),
        (_blocks(x=690.0, y=540.0), "overlap"),
        (_blocks(x=10.0), "leaves the 1920x1080 canvas"),
    ],
)
def test_bad_layouts_are_refused(blocks: list[BlockSpec], message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        BlockLayout(block=blocks)


def test_frequency_must_be_below_half_the_refresh_rate() -> None:
    with pytest.raises(ValidationError, match="not below half the 30.0 Hz"):
        GuiConfig(refresh_hz=30.0, blocks=BlockLayout(block=_blocks(freq_hz=15.0)))


def test_bad_file_names_field_and_source(tmp_path: Path) -> None:
    bad = tmp_path / "blocks.toml"
    bad.write_text("[blocks]\nsymbol_size = -1\n")
    with pytest.raises(ConfigError, match="symbol_size"):
        load_block_layout(bad)


def test_layout_scales_with_the_canvas() -> None:
    full = resolve_layout(GuiConfig())
    small = resolve_layout(GuiConfig(width=1280, height=720))
    for a, b in zip(full.blocks, small.blocks, strict=True):
        assert b.cx == pytest.approx(a.cx * 2 / 3, abs=1)
        assert b.cy == pytest.approx(a.cy * 2 / 3, abs=1)
        assert b.radius == pytest.approx(a.radius * 2 / 3, abs=1)
        # The probe square lies inside the disc.
        assert b.disc[b.probe_rows.start - b.rows.start, b.probe_cols.start - b.cols.start]
        assert b.disc[b.probe_rows.stop - 1 - b.rows.start, b.probe_cols.stop - 1 - b.cols.start]


def test_screen_axes_are_validated_and_drive_the_table() -> None:
    from telegrasp.commander.gui.compositor import Compositor
    from telegrasp.protocol.commands import Axis, Translate

    with pytest.raises(ValidationError, match="screen right '\\+z'"):
        GuiConfig(screen_right="+z")
    with pytest.raises(ValidationError, match="different axes"):
        GuiConfig(screen_right="+x", screen_up="-x")
    comp = Compositor(GuiConfig(width=320, height=180, screen_right="+x", screen_up="+y"))
    from telegrasp.commander.fsm import Substep, action_for

    assert action_for(Substep.TRANSLATE, 3, comp.table).command == Translate(Axis.X, 50)
