"""BrainFlow boards.  The synthetic board (id -1) is sines at fixed frequencies per
channel: a plumbing test only, not a model of EEG.  BrainFlow's EEG rows are in
microvolts; chunks here are in volts.

BrainFlow stamps samples when its reader thread gets them, in bursts (several
samples within microseconds, then a pause), which would look like gaps.  The
board's package counter is the truth about drops, so timestamps here are
rebuilt from it: ``t = offset + n / rate`` with ``n`` the unwrapped counter and
``offset`` following BrainFlow's wall-clock stamps slowly (it tracks clock
drift, not jitter).  A dropped package makes ``n`` jump, hence a real gap.

BrainFlow's stamps are wall-clock time (``time.time``); the commander's clock is
``time.perf_counter``.  The offset between the two is measured at :meth:`open`
(:func:`wall_to_perf`, the best of a few readings) and again every
``CLOCK_CHECK_S`` while reading: a change smaller than ``CLOCK_STEP_S`` is followed
slowly (it is reading noise or drift), a larger one is taken at once (the wall clock
was set).  Stamps are mapped onto ``perf_counter`` before the counter rebuild.
"""

from __future__ import annotations

import time
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np
from telegrasp.commander.eeg.base import Chunk, EEGSource, SourceError, SourceInfo, make_chunk

try:
    from brainflow.board_shim import BoardShim, BrainFlowError, BrainFlowInputParams
except ImportError as exc:
    raise ImportError("the BrainFlow source needs brainflow (pip install brainflow)") from exc

#: How often the wall-clock offset is measured again while reading, seconds.
CLOCK_CHECK_S = 1.0
#: A change of the offset larger than this is a step of the wall clock, taken at once, s.
CLOCK_STEP_S = 0.01
#: Share of a smaller change followed at each check.
CLOCK_FOLLOW = 0.1


def wall_to_perf(readings: int = 5) -> float:
    """``time.perf_counter() - time.time()`` now, seconds.

    Of ``readings`` tries, the one whose two ``perf_counter`` readings around
    ``time.time`` lie closest together (the least disturbed by the scheduler).
    """
    best, offset = float("inf"), 0.0
    for _ in range(max(1, readings)):
        a = time.perf_counter()
        wall = time.time()
        b = time.perf_counter()
        if b - a < best:
            best, offset = b - a, (a + b) / 2 - wall
    return offset


def board_header(board_id: int, names: list[str], rows: list[int], rate: float) -> str:
    """A small XML description of the board, for the recording."""
    root = ET.Element("brainflow")
    ET.SubElement(root, "board_id").text = str(board_id)
    try:
        name = str(BoardShim.get_board_descr(board_id).get("name", ""))
    except (BrainFlowError, ValueError, TypeError):
        name = ""
    ET.SubElement(root, "board_name").text = name
    ET.SubElement(root, "sampling_rate").text = f"{rate:g}"
    chans = ET.SubElement(root, "channels")
    for label, row in zip(names, rows, strict=True):
        ch = ET.SubElement(chans, "channel")
        ET.SubElement(ch, "label").text = label
        ET.SubElement(ch, "row").text = str(row)
        ET.SubElement(ch, "unit").text = "microvolts"
        ET.SubElement(ch, "type").text = "EEG"
    return ET.tostring(root, encoding="unicode")


class BrainFlowSource(EEGSource):
    """A BrainFlow board.

    Parameters
    ----------
    board_id : BrainFlow board id (-1 = synthetic)
    serial_port : for boards on a serial port
    channels : EEG channel names to keep (None = all)
    """

    kind = "brainflow"

    def __init__(self, board_id: int = -1, serial_port: str = "",
                 channels: tuple[str, ...] | None = None) -> None:
        self.board_id = int(board_id)
        params = BrainFlowInputParams()
        params.serial_port = serial_port
        BoardShim.disable_board_logger()
        try:
            self.rate = float(BoardShim.get_sampling_rate(self.board_id))
            rows = list(BoardShim.get_eeg_channels(self.board_id))
            self.ts_row = BoardShim.get_timestamp_channel(self.board_id)
            try:
                names = list(BoardShim.get_eeg_names(self.board_id))
            except BrainFlowError:
                names = [f"ch{i + 1}" for i in range(len(rows))]
        except BrainFlowError as exc:
            raise SourceError(f"BrainFlow board {board_id}: {exc}") from exc
        if channels is not None:
            missing = [c for c in channels if c not in names]
            if missing:
                raise SourceError(f"board {board_id} has no channels {missing}; it has {names}")
            rows = [rows[names.index(c)] for c in channels]
            names = list(channels)
        self.rows = rows
        self.pkg_row = BoardShim.get_package_num_channel(self.board_id)
        self._n: int | None = None  # unwrapped counter of the last sample
        self._last_pkg = 0
        self._offset: float | None = None
        self._wall_offset = 0.0  # perf_counter - time.time (set at open)
        self._next_check = float("inf")
        self._info = SourceInfo(f"brainflow-{board_id}", tuple(names), self.rate, str(board_id),
                                unit_in="microvolts",
                                header_xml=board_header(self.board_id, names, rows, self.rate),
                                ch_types=("EEG",) * len(names))
        self._board = BoardShim(self.board_id, params)
        self._open = False

    @classmethod
    def from_config(cls, config: Any, **overrides: Any) -> BrainFlowSource:
        c = config.brainflow
        kw = dict(board_id=c.board_id, serial_port=c.serial_port, channels=c.channels)
        kw.update(overrides)
        return cls(**kw)

    @property
    def info(self) -> SourceInfo:
        return self._info

    def open(self) -> None:
        try:
            self._board.prepare_session()
            self._board.start_stream()
        except BrainFlowError as exc:
            raise SourceError(f"BrainFlow board {self.board_id} did not start: {exc}") from exc
        self._wall_offset = wall_to_perf()
        self._next_check = time.perf_counter() + CLOCK_CHECK_S
        self._open = True

    def _follow_wall_clock(self) -> None:
        """Measure the wall-clock offset again when it is due (see module docs)."""
        now = time.perf_counter()
        if now < self._next_check:
            return
        self._next_check = now + CLOCK_CHECK_S
        change = wall_to_perf() - self._wall_offset
        self._wall_offset += change if abs(change) > CLOCK_STEP_S else CLOCK_FOLLOW * change

    def read(self, timeout: float = 1.0) -> Chunk | None:
        if not self._open:
            raise SourceError("BrainFlow source is not open")
        deadline = time.monotonic() + timeout
        while True:
            if self._board.get_board_data_count() > 0:
                d = self._board.get_board_data()
                self._follow_wall_clock()
                return make_chunk(d[self.rows] * 1e-6, self._timestamps(d))
            if time.monotonic() >= deadline:
                return None
            time.sleep(min(0.01, max(deadline - time.monotonic(), 0)))

    def _timestamps(self, d: np.ndarray) -> np.ndarray:
        """Timestamps on ``perf_counter`` from the package counter (see module docs)."""
        pkg = d[self.pkg_row].astype(np.int64)
        raw = d[self.ts_row] + self._wall_offset
        prev = self._last_pkg if self._n is not None else int(pkg[0]) - 1
        steps = np.diff(np.concatenate([[prev], pkg])) % 256  # counters wrap at 256
        steps[steps == 0] = 256
        n = (self._n if self._n is not None else -1) + np.cumsum(steps)
        self._n, self._last_pkg = int(n[-1]), int(pkg[-1])
        local = raw - n / self.rate
        if self._offset is None:
            self._offset = float(np.median(local))
        else:
            # slow: a drift of the board clock against the wall clock, not the bursts
            self._offset += 0.01 * (float(np.median(local)) - self._offset)
        return self._offset + n / self.rate

    def close(self) -> None:
        if self._open:
            try:
                self._board.stop_stream()
            finally:
                self._board.release_session()
            self._open = False
