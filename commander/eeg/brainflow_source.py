"""BrainFlow boards.  The synthetic board (id -1) is sines at fixed frequencies per
channel: a plumbing test only, not a model of EEG.  BrainFlow's EEG rows are in
microvolts; chunks here are in volts.

BrainFlow stamps samples when its reader thread gets them, in bursts (several
samples within microseconds, then a pause), which would look like gaps.  The
board's package counter is the truth about drops, so timestamps here are
rebuilt from it: ``t = offset + n / rate`` with ``n`` the unwrapped counter and
``offset`` following BrainFlow's wall-clock stamps slowly (it tracks clock
drift, not jitter).  A dropped package makes ``n`` jump, hence a real gap.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from telegrasp.commander.eeg.base import Chunk, EEGSource, SourceError, SourceInfo, make_chunk

try:
    from brainflow.board_shim import BoardShim, BrainFlowError, BrainFlowInputParams
except ImportError as exc:
    raise ImportError("the BrainFlow source needs brainflow (pip install brainflow)") from exc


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
        self._info = SourceInfo(f"brainflow-{board_id}", tuple(names), self.rate, str(board_id))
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
        self._open = True

    def read(self, timeout: float = 1.0) -> Chunk | None:
        if not self._open:
            raise SourceError("BrainFlow source is not open")
        deadline = time.monotonic() + timeout
        while True:
            if self._board.get_board_data_count() > 0:
                d = self._board.get_board_data()
                return make_chunk(d[self.rows] * 1e-6, self._timestamps(d))
            if time.monotonic() >= deadline:
                return None
            time.sleep(min(0.01, max(deadline - time.monotonic(), 0)))

    def _timestamps(self, d: np.ndarray) -> np.ndarray:
        """Timestamps from the package counter (see module docs)."""
        pkg = d[self.pkg_row].astype(np.int64)
        raw = d[self.ts_row]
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
