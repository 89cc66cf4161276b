"""The session's events as an LSL marker stream, and the screen layout it describes.

Labs synchronise eye trackers, EMG and LabRecorder through an LSL marker
stream.  The commander and ``telegrasp calibrate`` publish one
(:class:`MarkerOutlet`): name ``telegrasp-markers``, type ``Markers``, one
string channel, irregular rate, and a source id that is the same on every
start on a host (``telegrasp-markers@HOST``), so a LabRecorder or an inlet that
was following a calibration picks up the commander's stream after it.

Every marker is one line ``CODE key=value ...`` whose first word is an event
code of :data:`EVENTS` (stable: a code is never renamed or reused; the table is
docs/lab.md's too).  The same text, at the same time, goes into the session's
XDF recording.  Timestamps are on the commander's clock (``time.perf_counter``,
the domain of ``pylsl.local_clock``); a trial's ``onset`` is the flip time of
its onset frame.

The stream's description carries the screen layout (:func:`layout_xml` /
:func:`read_layout`): the window's size and refresh rate, and for each block
its centre, radius and probe square in window pixels, its frequency and its
phase at onset — what a photodiode rig (``telegrasp simulate-eeg
--watch-screen``) needs to watch the blocks.
"""

from __future__ import annotations

import logging
import socket
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

#: The marker stream's name and type.
STREAM_NAME = "telegrasp-markers"
STREAM_TYPE = "Markers"

#: Event code -> (number, meaning). The number is for trigger hardware and tables that want
#: integers; the code (the marker's first word) is what the stream carries.
EVENTS: dict[str, tuple[int, str]] = {
    "session": (1, "a commander session starts: mode, decoder, canvas (key=value)"),
    "calibration": (2, "a calibration session starts: its protocol (key=value)"),
    "end": (3, "the session ends"),
    "cue": (10, "calibration: the target is cued on screen (trial, target)"),
    "onset": (11, "trial onset: flip time of the frame on which the flicker phase restarts "
                  "(trial, substep, intended)"),
    "gaze_end": (12, "calibration: the gaze period ends (trial)"),
    "report": (13, "calibration, free selection: the block the operator reports (trial, "
                   "block)"),
    "feedback": (14, "calibration: the chosen block is shown (trial, target, chosen)"),
    "decision": (15, "the decoder decided (trial, outcome, block, intended, gaze_s)"),
    "intent": (16, "the simulated operator's intended block (only with --operator; trial, "
                   "block)"),
    "send": (20, "command sent (seq, command)"),
    "acked": (21, "command acknowledged by the executor (seq, command, rtt_ms)"),
    "done": (22, "command finished by the executor (seq, command, result)"),
    "refused": (23, "command refused by the executor; final (seq, command, reason)"),
    "lost": (24, "command lost: no answer within its deadline (seq, command, reason)"),
    "substep": (30, "the substep machine moved (old -> new)"),
    "link_lost": (40, "a link was lost (link=executor|eeg|video, silent_s)"),
    "link_back": (41, "a lost link is back (link, restarted)"),
    "status": (42, "the status line changed (free text; 'status ok' when all is well)"),
}


def event_of(text: str) -> str:
    """The event code of a marker's text (its first word).

    Raises
    ------
    ValueError
        When the first word is not a code of :data:`EVENTS`.
    """
    code = text.split(" ", 1)[0]
    if code not in EVENTS:
        raise ValueError(f"marker {text!r} does not start with an event code "
                         f"({', '.join(EVENTS)})")
    return code


def fields_of(text: str) -> dict[str, str]:
    """The ``key=value`` words of a marker (words without ``=`` are left out)."""
    out = {}
    for word in text.split()[1:]:
        key, sep, value = word.partition("=")
        if sep:
            out[key] = value
    return out


def default_source_id() -> str:
    """The stream's source id: the same on every start on this host."""
    return f"{STREAM_NAME}@{socket.gethostname()}"


@dataclass(frozen=True)
class BlockSpot:
    """One block in window pixels, as the marker stream describes it."""

    number: int  # 1-based, as on screen
    cx: int
    cy: int
    radius: int
    probe_half: int  # half-side of the centre square whose mean is the block's luminance
    freq_hz: float
    phase_rad: float


@dataclass(frozen=True)
class ScreenLayout:
    """The window the blocks are drawn in, as the marker stream describes it."""

    width: int
    height: int
    refresh_hz: float
    gamma: float
    blocks: tuple[BlockSpot, ...]


def screen_layout(gui: Any) -> ScreenLayout:
    """The :class:`ScreenLayout` of a :class:`~telegrasp.commander.gui.config.GuiConfig`."""
    from telegrasp.commander.gui.layout import resolve_layout

    lay = resolve_layout(gui)
    spots = tuple(BlockSpot(b.number, b.cx, b.cy, b.radius,
                            (b.probe_rows.stop - b.probe_rows.start - 1) // 2,
                            float(b.freq_hz), float(b.phase_rad)) for b in lay.blocks)
    return ScreenLayout(lay.width, lay.height, float(gui.refresh_hz), float(gui.display_gamma),
                        spots)


def write_layout(desc: Any, layout: ScreenLayout) -> None:
    """Append ``<layout>`` to a pylsl description element (``StreamInfo.desc()``)."""
    el = desc.append_child("layout")
    el.append_child_value("width", str(layout.width))
    el.append_child_value("height", str(layout.height))
    el.append_child_value("refresh_hz", repr(layout.refresh_hz))
    el.append_child_value("gamma", repr(layout.gamma))
    el.append_child_value("units", "window pixels; (0, 0) is the window's top-left corner")
    blocks = el.append_child("blocks")
    for b in layout.blocks:
        x = blocks.append_child("block")
        for key in ("number", "cx", "cy", "radius", "probe_half"):
            x.append_child_value(key, str(getattr(b, key)))
        x.append_child_value("freq_hz", repr(b.freq_hz))
        x.append_child_value("phase_rad", repr(b.phase_rad))


def read_layout(desc: Any) -> ScreenLayout:
    """The ``<layout>`` of a pylsl description element (an inlet's ``info().desc()``).

    Raises
    ------
    ValueError
        When the description has no complete layout.
    """
    el = desc.child("layout")
    if el.empty():
        raise ValueError(f"the {STREAM_NAME} stream's description has no <layout>")
    try:
        spots = []
        b = el.child("blocks").child("block")
        while not b.empty():
            n, cx, cy, r, half = (int(b.child_value(k)) for k in
                                  ("number", "cx", "cy", "radius", "probe_half"))
            spots.append(BlockSpot(n, cx, cy, r, half, float(b.child_value("freq_hz")),
                                   float(b.child_value("phase_rad"))))
            b = b.next_sibling()
        layout = ScreenLayout(int(el.child_value("width")), int(el.child_value("height")),
                              float(el.child_value("refresh_hz")),
                              float(el.child_value("gamma") or 1.0), tuple(spots))
    except ValueError as exc:
        raise ValueError(f"the {STREAM_NAME} stream's <layout> is malformed: {exc}") from None
    if not spots:
        raise ValueError(f"the {STREAM_NAME} stream's <layout> has no blocks")
    return layout


class MarkerOutlet:
    """The ``telegrasp-markers`` LSL outlet.

    Parameters
    ----------
    layout : ScreenLayout, optional
        Written into the stream's description.
    name, source_id : the stream's name and source id (default: stable per host)
    kind : ``commander`` or ``calibrate``, in the description (``<session>``)

    Raises
    ------
    ImportError
        Without pylsl (``pip install 'telegrasp[lsl]'``); :func:`open_marker_outlet` logs it
        and goes on without.
    """

    def __init__(self, layout: ScreenLayout | None = None, name: str = STREAM_NAME,
                 source_id: str | None = None, kind: str = "commander") -> None:
        import pylsl

        self._pylsl = pylsl
        info = pylsl.StreamInfo(name, STREAM_TYPE, 1, pylsl.IRREGULAR_RATE, pylsl.cf_string,
                                source_id or default_source_id())
        desc = info.desc()
        desc.append_child_value("session", kind)
        desc.append_child_value("clock", "time.perf_counter (pylsl.local_clock)")
        ch = desc.append_child("channels").append_child("channel")
        ch.append_child_value("label", "event")
        ch.append_child_value("type", "Markers")
        codes = desc.append_child("events")
        for code, (number, meaning) in EVENTS.items():
            e = codes.append_child("event")
            e.append_child_value("code", code)
            e.append_child_value("number", str(number))
            e.append_child_value("meaning", meaning)
        if layout is not None:
            write_layout(desc, layout)
        self.name = name
        self.layout = layout
        self._outlet = pylsl.StreamOutlet(info)
        self.pushed = 0

    def push(self, text: str, t: float) -> None:
        """Publish one marker at ``t`` (commander clock, s); its first word must be a code."""
        event_of(text)
        self._outlet.push_sample([text], float(t))
        self.pushed += 1

    def have_consumers(self) -> bool:
        return bool(self._outlet.have_consumers())

    def close(self) -> None:
        if getattr(self, "_outlet", None) is not None:
            del self._outlet
            self._outlet = None


def open_marker_outlet(layout: ScreenLayout | None, kind: str,
                       enabled: bool = True) -> MarkerOutlet | None:
    """A :class:`MarkerOutlet`, or None (logged) when disabled or pylsl is missing."""
    if not enabled:
        return None
    try:
        outlet = MarkerOutlet(layout, kind=kind)
    except ImportError:
        log.warning("no %s LSL stream: pylsl is not installed (pip install 'telegrasp[lsl]')",
                    STREAM_NAME)
        return None
    log.info("publishing LSL marker stream %r (source id %s)", outlet.name,
             default_source_id())
    return outlet
