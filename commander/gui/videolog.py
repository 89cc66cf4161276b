"""The blocks' luminance measured back from a GUI recording's pixels.

A compact (lossy) GUI recording must still show the flicker the screen showed.
:func:`framelog_from_video` decodes the recording, measures each block's
luminance in every frame exactly as the frame log measured it from the
composited frame (:func:`~telegrasp.commander.gui.layout.measure_luminance`),
and returns a frame log with the recording's luminance and the frame log's
flip times; :func:`~telegrasp.commander.gui.flicker.check_flicker` then fits
frequencies and phases from either and they can be compared
(``telegrasp check-flicker LOG --video VIDEO``).

A video frame is matched to its row of the frame log by its display frame
number: the recorder stamps each frame with ``index - first index`` refresh
periods (:mod:`~telegrasp.commander.gui.recorder`), so a frame shown at ``t``
seconds into the file is the log's row with counter ``first + round(t *
refresh)``, where ``first`` is the log's first counter.
Frames the recording left out are simply missing from the result.
"""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
from telegrasp.commander.gui.config import GuiConfig
from telegrasp.commander.gui.framelog import FrameLog, FrameLogError, framelog_from_arrays
from telegrasp.commander.gui.layout import measure_luminance, resolve_layout


def framelog_from_video(video: Path, log: FrameLog, config: GuiConfig | None = None
                        ) -> FrameLog:
    """The frame log ``log`` with each row's luminance measured from ``video`` instead.

    Parameters
    ----------
    video : Path
        The recording (``*.mkv``) written beside ``log``.
    log : FrameLog
        Its frame log (flip times, onsets, the header's canvas and gamma).
    config : GuiConfig, optional
        The GUI's settings for the block layout (default: the log's canvas size and
        refresh rate with the default blocks).

    Raises
    ------
    FrameLogError
        When the video cannot be read or its frames do not match the log.
    """
    meta = log.meta
    cfg = config or GuiConfig(width=meta.width, height=meta.height, refresh_hz=meta.refresh_hz)
    layout = resolve_layout(cfg)
    row_of = {int(f): i for i, f in enumerate(log.frame)}
    first = int(log.frame[0]) if len(log.frame) else 0
    rows, lum = [], []
    try:
        with av.open(str(video)) as container:
            stream = container.streams.video[0]
            for frame in container.decode(stream):
                img = frame.to_ndarray(format="rgb24")
                if img.shape[:2] != (meta.height, meta.width):
                    raise FrameLogError(f"{video}: frames are {img.shape[1]}x{img.shape[0]}, "
                                        f"the log's canvas is {meta.width}x{meta.height}")
                # Matroska keeps 1 ms timestamps: the frame number is the time in periods
                k = int(round((frame.time or 0.0) * meta.refresh_hz))
                i = row_of.get(first + k)
                if i is None:
                    continue
                rows.append(i)
                lum.append(measure_luminance(img, layout, meta.gamma))
    except (av.error.FFmpegError, OSError) as exc:
        raise FrameLogError(f"{video}: cannot read the recording: {exc}") from None
    if not rows:
        raise FrameLogError(f"{video}: no frame matches the frame log")
    idx = np.asarray(rows)
    return framelog_from_arrays(meta, log.t_flip[idx], log.t_onset[idx], np.asarray(lum),
                                [log.substep[i] for i in idx], log.frame[idx])
