"""The encoder process: frames through shared memory, death of the parent, join keyframes."""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import socket
import threading
import time

import numpy as np
import pytest
from telegrasp.commander.video.config import VideoReceiverConfig
from telegrasp.commander.video.receiver import DecodedFrame, VideoReceiver
from telegrasp.executor.video.config import VideoConfig
from telegrasp.executor.video.encoder import EncodedFrame, EncoderThread, HevcTsEncoder
from telegrasp.executor.video.worker import EncoderProcess


def frame(i: int) -> np.ndarray:
    img = np.zeros((480, 640, 3), np.uint8)
    img[:, (i * 16) % 600 : (i * 16) % 600 + 40] = (255, 128, 0)
    return img


def wait_for(cond, timeout: float = 10.0) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return bool(cond())


def test_frames_go_through_the_encoder_process() -> None:
    proc = EncoderProcess(VideoConfig(), ("127.0.0.1", 0))
    proc.start()
    rx = VideoReceiver(VideoReceiverConfig(), proc.address)
    shown: list[DecodedFrame] = []
    rx.add_listener(shown.append)
    try:
        assert not proc.wants_frames()
        rx.start()
        assert wait_for(proc.wants_frames, 5.0)  # the child says someone watches
        with pytest.raises(ValueError, match="uint8"):
            proc.submit(np.zeros((480, 640, 3), np.int16), time.time())
        t0 = time.time()
        for i in range(20):
            proc.submit(frame(i), t0 + i / 30)
            time.sleep(1 / 30)
            # The next frame waits for the child to take this one: a busy child drops
            # what it cannot encode in time (the newest frame wins), and on a loaded
            # machine an encode took 0.2-0.7 s.
            wait_for(lambda i=i: proc.stats()["encoder"]["encoded"] > i, 5.0)
        assert wait_for(lambda: len(shown) >= 15, 10.0)
        st = proc.stats()
        assert st["encoder"]["encoded"] >= 15 and st["torn_frames"] == 0
        assert st["server"]["accepted"] == 1
        last = shown[-1]
        assert abs(last.capture_time - (t0 + (last.seq or 0) / 30)) < 0.5
        assert np.abs(last.rgb.astype(int) - frame(19).astype(int)).mean() < 10
    finally:
        rx.close()
        proc.close()


def _hold_encoder_process(port_conn) -> None:  # type: ignore[no-untyped-def]
    proc = EncoderProcess(VideoConfig(), ("127.0.0.1", 0))
    proc.start()
    port_conn.send(proc.address[1])
    time.sleep(60)  # killed long before


def refused(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
    except ConnectionRefusedError:
        return True
    return False


def test_encoder_process_exits_when_its_parent_is_killed() -> None:
    """A crashed executor must not leave its video port held by an orphan."""
    ctx = mp.get_context("spawn")
    here, there = ctx.Pipe()
    parent = ctx.Process(target=_hold_encoder_process, args=(there,))
    parent.start()
    try:
        assert here.poll(60), "the encoder process did not start"
        port = here.recv()
        assert not refused(port)
        os.kill(parent.pid, signal.SIGKILL)
        parent.join()
        assert wait_for(lambda: refused(port), 10.0)
    finally:
        if parent.is_alive():
            parent.kill()
        parent.join()


def test_join_reencodes_the_last_frame_as_a_keyframe_at_once() -> None:
    got: list[EncodedFrame] = []
    now = [0.0]  # the keyframe rate limit runs on this clock

    class Sink:
        def wants_frames(self) -> bool:
            return True

        def on_frame(self, ef: EncodedFrame) -> None:
            got.append(ef)

    enc = EncoderThread(
        VideoConfig(keyframe_min_interval_s=0.25), sinks=[Sink()], clock=lambda: now[0]
    )
    enc.start()
    try:
        enc.submit(frame(0), 100.0)
        assert wait_for(lambda: len(got) == 1)
        enc.request_keyframe()  # no new frame is coming: the last one is encoded again
        assert wait_for(lambda: len(got) == 2, 5.0)
        assert got[1].key and got[1].seq == 1
        assert got[1].capture_time == pytest.approx(100.0, abs=1e-4)  # the same image, same time
        assert enc.stats().repeated_for_join == 1
        now[0] = 0.1
        enc.request_keyframe()  # too soon after the last forced one: it waits
        time.sleep(0.4)
        assert len(got) == 2
        now[0] = 0.3
        enc.request_keyframe()  # (wakes the encoder; the waiting request is due now)
        assert wait_for(lambda: len(got) == 3, 5.0)
        assert got[2].key and enc.stats().forced_keyframes == 2
        time.sleep(0.3)
        assert len(got) == 3  # nothing more without a request or a frame
    finally:
        enc.close()


def test_a_keyframe_request_left_without_viewers_does_not_spin() -> None:
    """A viewer joins and leaves before its keyframe is made: the encoder goes back to sleep."""
    watching = [True]
    got: list[EncodedFrame] = []

    class Sink:
        def wants_frames(self) -> bool:
            return watching[0]

        def on_frame(self, ef: EncodedFrame) -> None:
            got.append(ef)

    enc = EncoderThread(VideoConfig(), sinks=[Sink()])
    enc.start()
    try:
        enc.submit(frame(0), 100.0)
        assert wait_for(lambda: len(got) == 1)
        watching[0] = False  # the viewer left ...
        enc.request_keyframe()  # ... but its join request is still on its way
        assert wait_for(lambda: enc.stats().skipped_idle >= 1, 5.0)
        time.sleep(0.3)
        # The request was dropped with the repeat nobody wanted; before, the thread kept
        # breaking out to repeat the frame (about 500 000 times in 0.3 s, a core busy).
        st = enc.stats()
        assert st.skipped_idle == 1 and st.repeated_for_join == 1, st
        watching[0] = True  # a new viewer joins: its request is served as before
        enc.request_keyframe()
        assert wait_for(lambda: len(got) == 2, 5.0)
        assert got[1].key and enc.stats().repeated_for_join == 2
    finally:
        enc.close()


def test_a_failing_forced_keyframe_is_retried_at_the_keyframe_rate() -> None:
    class KeyFails(HevcTsEncoder):
        def encode(self, rgb, capture_time, force_key=False):  # type: ignore[no-untyped-def]
            if force_key:
                raise RuntimeError("encoder refused the keyframe")
            return super().encode(rgb, capture_time, force_key)

    got: list[EncodedFrame] = []

    class Sink:
        def wants_frames(self) -> bool:
            return True

        def on_frame(self, ef: EncodedFrame) -> None:
            got.append(ef)

    enc = EncoderThread(
        VideoConfig(keyframe_min_interval_s=0.25), sinks=[Sink()], encoder_factory=KeyFails
    )
    enc.start()
    try:
        enc.submit(frame(0), 100.0)
        assert wait_for(lambda: len(got) == 1)
        logging.disable(logging.ERROR)  # one traceback per try
        try:
            enc.request_keyframe()
            time.sleep(0.6)
        finally:
            logging.disable(logging.NOTSET)
        # Tried now, after 0.25 s and after 0.5 s; not thousands of times.
        assert 1 <= enc.stats().errors <= 4, enc.stats()
    finally:
        enc.close()


def test_a_stopped_encoder_process_never_blocks_submit() -> None:
    """The child is alive but reads nothing (SIGSTOP): frames are dropped, not waited for."""
    cfg = VideoConfig(width=32, height=16)
    proc = EncoderProcess(cfg, ("127.0.0.1", 0))
    proc.start()
    child = proc._child
    assert child is not None and child.proc.pid is not None
    img = np.zeros((16, 32, 3), np.uint8)
    done = threading.Event()

    def flood() -> None:
        for i in range(10_000):  # ~240 KB of notices, several times a pipe's capacity
            proc.submit(img, 100.0 + i / 30)
        done.set()

    os.kill(child.proc.pid, signal.SIGSTOP)
    try:
        t = threading.Thread(target=flood, name="video-test-flood", daemon=True)
        t.start()
        # Before, submit() blocked in the pipe write once the pipe was full (forever).
        assert done.wait(20.0), "submit() blocked on a child that does not read"
        st = proc.stats(timeout=0.2)  # the stopped child cannot answer: the parent's own
        assert st["submitted_to_process"] == 10_000 and st["dropped_pipe_full"] > 1000, st
    finally:
        os.kill(child.proc.pid, signal.SIGCONT)
        proc.close()


def test_a_dead_encoder_process_is_replaced_on_the_same_port() -> None:
    proc = EncoderProcess(VideoConfig(), ("127.0.0.1", 0))
    proc.start()
    port = proc.address[1]
    rx = VideoReceiver(VideoReceiverConfig(reconnect_s=0.05), ("127.0.0.1", port))
    shown: list[DecodedFrame] = []
    rx.add_listener(shown.append)
    rx.start()
    stop = threading.Event()

    def feed() -> None:  # the physics thread's part: keeps submitting regardless
        i = 0
        while not stop.wait(1 / 30):
            proc.submit(frame(i), time.time())
            i += 1

    feeder = threading.Thread(target=feed, name="video-test-feeder")
    feeder.start()
    try:
        assert wait_for(lambda: len(shown) >= 5, 10.0)
        first_stream = shown[-1].stream_id
        os.kill(proc._child.proc.pid, signal.SIGKILL)  # type: ignore[union-attr]
        assert wait_for(lambda: shown[-1].stream_id != first_stream, 20.0)
        st = proc.stats()
        assert st["process_restarts"] == 1 and st["dropped_no_process"] >= 1
        assert proc.address == ("127.0.0.1", port)
        assert rx.stats().streams == 2
    finally:
        stop.set()
        feeder.join()
        rx.close()
        proc.close()
