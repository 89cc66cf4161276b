"""The one place where block numbers change base.

The screen, the GUI, the FSMs, the recordings and PROTOCOL.md count blocks
1..N (block 1 is the top block); the decoder, the stimulus and the virtual
subject count classes 0..N-1.  Everything that crosses between the two goes
through :func:`to_index` and :func:`to_block`.
"""

from __future__ import annotations

from typing import overload


@overload
def to_index(block: int) -> int: ...
@overload
def to_index(block: None) -> None: ...
def to_index(block: int | None) -> int | None:
    """The decoder's class index (0-based) of screen block ``block`` (1-based); None stays."""
    return None if block is None else block - 1


@overload
def to_block(index: int) -> int: ...
@overload
def to_block(index: None) -> None: ...
def to_block(index: int | None) -> int | None:
    """The screen block (1-based) of the decoder's class ``index`` (0-based); None stays."""
    return None if index is None else index + 1
