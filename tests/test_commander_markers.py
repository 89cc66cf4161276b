"""The live commander's LSL marker stream: what the XDF records, at the same times.

A short live session (virtual EEG and subject, a simulated operator, the
recording robot double behind a real command server on loopback) with a real
pylsl inlet on the commander's ``telegrasp-markers`` stream.  About 6 s.
"""

from __future__ import annotations

import asyncio
import uuid

import numpy as np
import pytest
from robot_double import RecordingRobot
from telegrasp.commander import markers
from telegrasp.commander.config import CommanderConfig
from telegrasp.commander.loop import LoopConfig, run_commander
from telegrasp.commander.markers import EVENTS, event_of, read_layout, screen_layout
from telegrasp.commander.operator import SimulatedOperator, Task
from telegrasp.protocol.aio import start_server
from telegrasp.protocol.commands import Posture
from telegrasp.protocol.config import NetworkConfig

pylsl = pytest.importorskip("pylsl")
pyxdf = pytest.importorskip("pyxdf")
TASK = Task("cube", (0.0, 100.0), 70.0, "toys", (-100.0, 200.0), 50.0, Posture.PARALLEL, 2)
KEY = b"0123456789abcdef0123"


@pytest.fixture()
def inlet(monkeypatch):
    """The inlet on the commander's marker stream, connected before its first marker."""
    source_id = f"telegrasp-markers-test-{uuid.uuid4().hex[:8]}"  # not another test's stream
    monkeypatch.setattr(markers, "default_source_id", lambda: source_id)
    opened = markers.open_marker_outlet
    got: dict = {}

    def open_and_connect(*args, **kwargs):
        outlet = opened(*args, **kwargs)
        (info,) = pylsl.resolve_bypred(f"source_id='{source_id}'", 1, 10.0)
        got["inlet"] = pylsl.StreamInlet(info, max_buflen=60)
        got["inlet"].open_stream(timeout=10.0)
        got["info"] = got["inlet"].info(timeout=10.0)  # the full header, while the outlet lives
        assert outlet.have_consumers()
        return outlet

    monkeypatch.setattr(markers, "open_marker_outlet", open_and_connect)
    yield got
    if "inlet" in got:
        got["inlet"].close_stream()


def _pull(inlet) -> list[tuple[str, float]]:
    out = []
    while True:
        sample, t = inlet.pull_sample(timeout=0.5)
        if sample is None:
            return out
        out.append((sample[0], t))


@pytest.mark.slow
def test_the_marker_stream_carries_the_recordings_markers_at_their_times(tmp_path, inlet):
    async def main():
        robot = RecordingRobot()
        server = await start_server(robot, "127.0.0.1", 0, NetworkConfig(), KEY)
        cfg = CommanderConfig.model_validate({
            "executor": f"127.0.0.1:{server.address[1]}",
            "decoder": {"method": "cca", "steps_s": [1.0]},
            "gui": {"width": 320, "height": 180},
        })
        from telegrasp.commander.gui.compositor import Compositor

        op = SimulatedOperator(TASK, Compositor(cfg.gui).table)
        try:
            res = await run_commander(cfg, KEY, loop_config=LoopConfig(gaze_s=1.0, motion_s=0.3),
                                      operator=op, use_video=False, record_dir=tmp_path,
                                      max_s=5.0)
        finally:
            server.close()
            robot.close()
        return cfg, res

    cfg, res = asyncio.run(main())
    received = _pull(inlet["inlet"])
    assert read_layout(inlet["info"].desc()) == screen_layout(cfg.gui)

    streams, _ = pyxdf.load_xdf(res.files["session"], synchronize_clocks=False,
                                dejitter_timestamps=False)
    by_name = {s["info"]["name"][0]: s for s in streams}
    recorded = [(row[0], float(t)) for name in ("telegrasp-markers", "telegrasp-commands")
                for row, t in zip(by_name[name]["time_series"], by_name[name]["time_stamps"],
                                  strict=True)]
    assert len(received) == len(recorded) > 10
    for (text, t), (rtext, rt) in zip(sorted(received, key=lambda x: (x[1], x[0])),
                                      sorted(recorded, key=lambda x: (x[1], x[0])), strict=True):
        assert text == rtext and t == pytest.approx(rt, abs=1e-3)
    texts = [text for text, _ in received]
    assert all(event_of(text) in EVENTS for text in texts), texts
    assert texts[0].startswith("session mode=substep decoder=cca eeg=virtual canvas=320x180")
    assert texts[-1].startswith("end by=time_limit trials=")
    assert any(t.startswith("intent trial=1 block=") for t in texts)
    assert any(t.startswith("onset trial=1 substep=translate intended=") for t in texts)
    assert any(t.startswith("send seq=") for t in texts) and \
        any(t.startswith("done seq=") for t in texts)

    # the robot state's units and the marker streams' channel types
    robot = by_name["telegrasp-robot"]["info"]["desc"][0]["channels"][0]["channel"]
    assert [(c["label"][0], c["unit"][0]) for c in robot] == [
        ("x_mm", "millimetres"), ("y_mm", "millimetres"), ("z_mm", "millimetres"),
        ("grip", "level"), ("holding", "boolean"), ("crushed", "boolean"), ("busy", "boolean")]
    for name in ("telegrasp-markers", "telegrasp-commands"):
        (ch,) = by_name[name]["info"]["desc"][0]["channels"][0]["channel"]
        assert ch["type"] == ["Markers"]
    eeg = next(s for s in streams if s["info"]["type"] == ["EEG"])
    assert {c["unit"][0] for c in eeg["info"]["desc"][0]["channels"][0]["channel"]} == {"volts"}
    assert eeg["info"]["desc"][0]["unit_in"] == ["volts"]


class _Decider:
    """The session's decoder double: a buffer that takes anything, no decision."""

    class buffer:  # noqa: N801 - the attribute the session feeds
        @staticmethod
        def feed(chunk: object) -> None:
            pass


def test_intents_are_marked_only_with_an_operator_and_link_events_have_codes():
    """The session's own marker texts (sans-IO, no clock)."""
    from telegrasp.commander.modes import SubstepMode
    from telegrasp.commander.session import CommanderSession, LookAt, Mark
    from telegrasp.commander.trials import LoopConfig as Timing
    from telegrasp.protocol.client_core import ExecutorBack, ExecutorLost, StateUpdate
    from telegrasp.protocol.state import RobotState

    for operator in (None, SimulatedOperator(TASK)):
        s = CommanderSession(SubstepMode(), _Decider(), Timing(gaze_s=1.0),  # type: ignore[arg-type]
                             operator=operator)
        s.handle_link_event(StateUpdate(RobotState()), 0.0)
        first = s.handle_timer(0.0)  # the first trial is announced: the eyes go to a block
        (look,) = [e for e in first if isinstance(e, LookAt)]
        intents = [e.text for e in first if isinstance(e, Mark) and e.text.startswith("intent")]
        if operator is None:
            assert look.block is None and intents == []
        else:
            assert look.block is not None and intents == [f"intent trial=1 block={look.block}"]
        lost = s.handle_link_event(ExecutorLost(1.234), 1.0)
        back = s.handle_link_event(ExecutorBack(restarted=True), 2.0)
        assert [m.text for m in lost + back if isinstance(m, Mark)] == [
            "link_lost link=executor silent_s=1.2", "link_back link=executor restarted=True"]


def test_the_eeg_and_the_video_links_are_marked_lost_and_back():
    """Once every link was up, a silent EEG or video gives link_lost, its return link_back."""
    from telegrasp.commander.config import LoopSettings
    from telegrasp.commander.eeg.base import Chunk
    from telegrasp.commander.modes import SubstepMode
    from telegrasp.commander.session import CommanderSession, Mark
    from telegrasp.commander.trials import LoopConfig as Timing
    from telegrasp.protocol.client_core import StateUpdate
    from telegrasp.protocol.state import RobotState

    s = CommanderSession(SubstepMode(), _Decider(), Timing(gaze_s=1.0),  # type: ignore[arg-type]
                         LoopSettings(eeg_stale_s=1.0, video_lost_s=1.0), video=True)
    chunk = Chunk(np.zeros((9, 1), np.float32), np.zeros(1))

    def links(effects: list[object]) -> list[str]:
        return [e.text for e in effects if isinstance(e, Mark) and e.text.startswith("link_")]

    s.handle_link_event(StateUpdate(RobotState()), 0.0)
    s.receive_eeg(chunk, 0.0)
    s.video_frame(0.0)
    assert links(s.handle_timer(0.1)) == []  # all up: nothing to mark
    s.video_frame(1.0)
    assert links(s.handle_timer(1.5)) == ["link_lost link=eeg silent_s=1.5"]
    assert links(s.handle_timer(1.6)) == []  # marked once
    s.receive_eeg(chunk, 2.0)
    assert links(s.handle_timer(2.1)) == ["link_back link=eeg restarted=False",
                                          "link_lost link=video silent_s=1.1"]
    s.video_frame(2.2)
    assert links(s.handle_timer(2.3)) == ["link_back link=video restarted=False"]
