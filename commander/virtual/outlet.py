"""A virtual subject's EEG as a real LSL outlet (``telegrasp simulate-eeg``).

Two ways to drive the subject:

- :func:`publish_lsl`: the stimulus is generated here, on the outlet's clock,
  and the subject looks at one fixed block, so any LSL client (the commander
  with ``--eeg lsl``, a calibration with ``--source lsl``, LabRecorder) sees a
  subject whose EEG follows that block.  It proves nothing about the screen.
- :func:`watch_screen`: the rehearsal rig.  The subject sees only what the X11
  display shows (:class:`~telegrasp.commander.virtual.screen.ScreenPhotodiode`,
  a capture thread at twice the refresh rate, each capture stamped with
  ``pylsl.local_clock`` and presented to the subject) and looks where the
  session's marker stream says
  (:class:`~telegrasp.commander.virtual.gaze.GazeFollower`, a marker thread
  that follows the stream by name across sessions and reads the screen layout
  from each connection's description).  The EEG is generated in real time on
  the same clock, so the loop from the GUI's pixels to the decoder is the one a
  person in the chair closes.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from telegrasp.commander.blocks import to_index
from telegrasp.commander.virtual.config import PopulationConfig, PresetConfig

log = logging.getLogger(__name__)


def publish_lsl(preset: PresetConfig, subject: int, seed: int, name: str, target: int | None,
                duration: float, say: Callable[[str], None], unit: str = "volts") -> None:
    """Publish until ``duration`` s have passed (0: until Ctrl-C).

    Parameters
    ----------
    target : int, optional
        The block the subject looks at, 1-based (None: no block).
    say : callable
        Gets the line announcing the stream.
    unit : str
        The unit the samples are published in (any spelling of
        :mod:`~telegrasp.commander.eeg.units`), named in every channel's ``<unit>``.
    """
    from telegrasp.commander.eeg.lsl import LSLOutlet, local_clock
    from telegrasp.commander.eeg.virtual import VirtualSource
    from telegrasp.commander.virtual.stimulus import StimulusGenerator
    from telegrasp.commander.virtual.subject import make_subject

    p = preset
    t0 = local_clock()
    vs = make_subject(p, PopulationConfig(), seed, subject, t0=t0)
    stim = StimulusGenerator(p.freqs, p.refresh_hz, phase_locked=p.phase_locked, seed=seed)
    if target is not None:
        vs.look_at(to_index(target), t0)
    src = VirtualSource(vs, stim, chunk_s=0.02, realtime=True, clock=local_clock, name=name)
    outlet = LSLOutlet(src.info, source_id=f"{name}-{seed}-{subject}", unit=unit)
    say(f"publishing LSL stream {name!r}: {len(p.ch_names)} channels at {p.rate} Hz "
        f"in {unit} ({', '.join(p.ch_names)}); Ctrl-C to stop")
    try:
        _pump(src, outlet, lambda: duration <= 0 or local_clock() - t0 < duration)
    finally:
        outlet.close()


def _pump(src: Any, outlet: Any, running: Callable[[], bool]) -> None:
    """Move the source's chunks to the outlet while ``running()`` (Ctrl-C ends it too)."""
    try:
        while running():
            chunk = src.read(timeout=0.1)
            if chunk is not None:
                outlet.push(chunk)
    except KeyboardInterrupt:
        pass


# -- the rehearsal rig: a subject that watches the screen ---------------------------------


def _marker_predicate(name: str) -> str:
    if "'" in name:
        raise ValueError(f"marker stream name {name!r} must not contain a quote")
    return f"name='{name}' and type='Markers'"


class MarkerWatcher(threading.Thread):
    """Follows an LSL marker stream by name, across restarts of its sender.

    The calibration's stream closes and the commander's opens later (with the
    same name and possibly another layout), so the inlet does not ask LSL to
    recover: a lost stream is resolved again by name, and every connection
    hands over its description's layout first.

    Parameters
    ----------
    name : str
        The stream's name (type ``Markers``).
    on_connect : callable
        ``(layout or None, t)`` on each (re)connection, ``t`` on ``pylsl.local_clock``.
    on_marker : callable
        ``(text, t)`` for each marker, ``t`` its time-corrected timestamp.
    stop : threading.Event
        Ends the thread.
    say : callable
        Gets a line on each connection and loss.
    """

    def __init__(self, name: str, on_connect: Callable[[Any, float], None],
                 on_marker: Callable[[str, float], None], stop: threading.Event,
                 say: Callable[[str], None] = log.info) -> None:
        super().__init__(name="marker-watcher", daemon=False)
        self.stream_name = name
        self.pred = _marker_predicate(name)
        self.on_connect, self.on_marker = on_connect, on_marker
        self.stop = stop
        self.say = say
        self.connections = 0
        self.markers = 0
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            while not self.stop.is_set():
                inlet = self._connect()
                if inlet is not None:
                    self._follow(inlet)
        except BaseException as exc:  # the main loop reports it and stops
            self.error = exc
            self.stop.set()

    def _connect(self) -> Any:
        import pylsl
        from telegrasp.commander.markers import read_layout

        found = pylsl.resolve_bypred(self.pred, 1, 0.5)
        if not found:
            return None
        try:
            inlet = pylsl.StreamInlet(found[0], max_buflen=60, recover=False,
                                      processing_flags=pylsl.proc_clocksync)
            info = inlet.info(timeout=2.0)
            inlet.open_stream(timeout=2.0)
        except RuntimeError as exc:  # pylsl's TimeoutError / LostError: gone meanwhile
            log.info("marker stream %r vanished while connecting: %s", self.stream_name, exc)
            time.sleep(0.1)
            return None
        try:
            layout = read_layout(info.desc())
        except ValueError as exc:
            log.warning("%s; the screen is not watched until a stream with a layout comes",
                        exc)
            layout = None
        self.connections += 1
        kind = info.desc().child_value("session") or "unknown"
        self.say(f"following marker stream {self.stream_name!r} ({kind} session, source id "
                 f"{info.source_id()}), "
                 + (f"{len(layout.blocks)} blocks in a {layout.width}x{layout.height} window"
                    if layout is not None else "no layout"))
        self.on_connect(layout, _local_clock())
        return inlet

    def _follow(self, inlet: Any) -> None:
        try:
            while not self.stop.is_set():
                try:
                    sample, ts = inlet.pull_sample(timeout=0.2)
                except RuntimeError:  # pylsl's LostError: the sender closed its stream
                    self.say(f"marker stream {self.stream_name!r} lost; waiting for it again")
                    return
                if sample is not None and ts is not None:
                    self.markers += 1
                    self.on_marker(str(sample[0]), float(ts))
        finally:
            inlet.close_stream()


@dataclass
class CaptureStats:
    """How the capture thread kept up."""

    captures: int = 0
    first_t: float = 0.0
    last_t: float = 0.0

    @property
    def rate_hz(self) -> float:
        """Mean capture rate, Hz (0 before two captures)."""
        span = self.last_t - self.first_t
        return (self.captures - 1) / span if self.captures > 1 and span > 0 else 0.0


class CaptureThread(threading.Thread):
    """Reads the photodiode at a steady rate and presents each capture to the subject.

    Parameters
    ----------
    photodiode : ScreenPhotodiode
        The screen.
    present : callable
        ``(t, luminance)`` for each capture (the subject's :meth:`present`).
    rate_hz : callable
        The capture rate wanted now, Hz (it follows the layout's refresh rate).
    stop : threading.Event
        Ends the thread.
    clock : callable
        The photodiode's clock, s.
    """

    def __init__(self, photodiode: Any, present: Callable[[float, Any], None],
                 rate_hz: Callable[[], float], stop: threading.Event,
                 clock: Callable[[], float]) -> None:
        super().__init__(name="screen-capture", daemon=False)
        self.photodiode, self.present = photodiode, present
        self.rate_hz, self.stop, self.clock = rate_hz, stop, clock
        self.stats = CaptureStats()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            due = self.clock()
            while not self.stop.is_set():
                t, lum = self.photodiode.read()
                self.present(t, lum)
                s = self.stats
                if s.captures == 0:
                    s.first_t = t
                s.captures += 1
                s.last_t = t
                period = 1.0 / self.rate_hz()
                due += period
                wait = due - self.clock()
                if wait > 0:
                    self.stop.wait(wait)
                elif wait < -period:
                    due = self.clock()  # fell behind: do not catch up in a burst
        except BaseException as exc:  # the main loop reports it and stops
            self.error = exc
            self.stop.set()


@dataclass(frozen=True)
class WatchReport:
    """What a :func:`watch_screen` run did."""

    seconds: float
    captures: int
    capture_hz: float  # mean rate reached
    windows_found: int
    marker_connections: int
    markers: int


def _local_clock() -> float:
    from telegrasp.commander.eeg.lsl import local_clock

    return local_clock()


def watch_screen(preset: PresetConfig, subject: int, seed: int, name: str, display: str,
                 markers: str, duration: float, say: Callable[[str], None],
                 unit: str = "volts", capture_hz: float = 0.0,
                 stop: threading.Event | None = None, screen: Any = None) -> WatchReport:
    """Publish the EEG of a virtual subject that watches an X11 display.

    Runs until ``duration`` s have passed (0: until ``stop`` is set or Ctrl-C).

    Parameters
    ----------
    display : str
        The X11 display whose window titled ``telegrasp`` the subject watches.
    markers : str
        Name of the marker stream that says where the subject looks and where the
        blocks are (``telegrasp-markers``).
    unit : str
        The unit the samples are published in (any spelling of
        :mod:`~telegrasp.commander.eeg.units`), named in every channel's ``<unit>``.
    capture_hz : float
        Screen captures per second; 0: twice the layout's refresh rate (the
        preset's until a layout arrives).
    stop : threading.Event, optional
        Set it to end the run.
    screen : Screen, optional
        The display to read (default: an :class:`X11Screen` on ``display``).

    Raises
    ------
    ScreenError
        When the display cannot be opened or is lost.
    ValueError
        For a marker stream name with a quote, or a unit that is not one.
    """
    from telegrasp.commander.eeg.lsl import LSLOutlet, local_clock
    from telegrasp.commander.eeg.units import canonical_unit
    from telegrasp.commander.eeg.virtual import VirtualSource
    from telegrasp.commander.virtual.gaze import GazeFollower
    from telegrasp.commander.virtual.screen import ScreenPhotodiode, X11Screen
    from telegrasp.commander.virtual.subject import make_subject

    unit = canonical_unit(unit)
    _marker_predicate(markers)
    if screen is None:
        screen = X11Screen(display)
    p = preset
    stop = stop or threading.Event()
    t0 = local_clock()
    vs = make_subject(p, PopulationConfig(), seed, subject, t0=t0)
    diode = ScreenPhotodiode(screen, len(p.freqs), clock=local_clock)
    follower = GazeFollower(len(p.freqs), seed=seed * 1000 + subject)

    def look(looks: list[Any]) -> None:
        for lk in looks:
            vs.look_at(lk.block, lk.t)

    def on_connect(layout: Any, t: float) -> None:
        diode.set_layout(layout)
        look(follower.reset(t))

    def rate() -> float:
        if capture_hz > 0:
            return capture_hz
        lay = diode.layout
        return 2.0 * (lay.refresh_hz if lay is not None else p.refresh_hz)

    src = VirtualSource(vs, None, chunk_s=0.02, realtime=True, clock=local_clock, name=name)
    outlet = LSLOutlet(src.info, source_id=f"{name}-{seed}-{subject}-screen", unit=unit)
    watcher = MarkerWatcher(markers, on_connect, lambda text, t: look(follower.feed(text, t)),
                            stop, say)
    capture = CaptureThread(diode, vs.present, rate, stop, local_clock)
    say(f"publishing LSL stream {name!r}: {len(p.ch_names)} channels at {p.rate} Hz in {unit} "
        f"({', '.join(p.ch_names)}); watching display {display} for a window titled "
        f"{diode.title!r}, gaze from marker stream {markers!r}; Ctrl-C to stop")
    capture.start()
    watcher.start()
    try:
        _pump(src, outlet, lambda: not stop.is_set() and (
            duration <= 0 or local_clock() - t0 < duration))
    finally:
        stop.set()
        capture.join()
        watcher.join()
        outlet.close()
        close = getattr(screen, "close", None)
        if close is not None:
            close()
    for thread in (capture, watcher):
        if thread.error is not None:
            raise thread.error
    s = capture.stats
    report = WatchReport(local_clock() - t0, s.captures, s.rate_hz,
                         diode.stats.windows_found, watcher.connections, watcher.markers)
    say(f"watched the screen for {report.seconds:.1f} s: {report.captures} captures at "
        f"{report.capture_hz:.0f} Hz, the window appeared {report.windows_found} time(s), "
        f"{report.markers} markers over {report.marker_connections} connection(s)")
    return report
