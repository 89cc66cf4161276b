"""The benchmarks' fan-out helper: the same results in order whatever runs the units, a
journal to resume from, failures reported, dead workers survived."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
from telegrasp.shared.fanout import Done, FanOutError, Unit, failures, fan_out, read_journal


def square_noise(seed: int, n: int = 200) -> dict[str, object]:
    """A pure function of its seed, with BLAS in it (a matrix product)."""
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((n, n))
    return {"seed": seed, "sum": float((a @ a.T).sum()), "pid": os.getpid()}


def fails(seed: int) -> None:
    raise ValueError(f"seed {seed} is refused")


def dies_once(marker: str, seed: int) -> dict[str, object]:
    """Kills its own worker the first time it runs (a ``kill -9``), then succeeds."""
    m = Path(marker)
    if not m.exists():
        m.write_text("died")
        os.kill(os.getpid(), signal.SIGKILL)
    return square_noise(seed)


def always_dies(seed: int) -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def counted(log: str, seed: int) -> dict[str, object]:
    with open(log, "a") as f:
        f.write(f"{seed}\n")
    return square_noise(seed, 20)


def _units(n: int = 5) -> list[Unit]:
    return [Unit(f"u{i}", square_noise, (i,)) for i in range(n)]


def _records(done: list[Done]) -> list[tuple[str, object]]:
    return [(d.key, {k: v for k, v in d.record.items() if k != "pid"}) for d in done]


def test_in_process_keeps_order_and_reports_a_failure_with_its_traceback() -> None:
    units = [*_units(3), Unit("bad", fails, (7,)), Unit("u3", square_noise, (3,))]
    done = fan_out(units)
    assert [d.key for d in done] == ["u0", "u1", "u2", "bad", "u3"]
    assert all(d.ok for d in done if d.key != "bad")
    assert done[0].record["pid"] == os.getpid()  # workers=1: today's behaviour, here
    f = failures(done)
    assert list(f) == ["bad"]
    assert f["bad"]["error"] == "ValueError: seed 7 is refused"
    assert "Traceback" in f["bad"]["traceback"] and "fails" in f["bad"]["traceback"]


def test_two_workers_give_the_same_records_in_the_same_order() -> None:
    one = fan_out(_units(6))
    two = fan_out(_units(6), workers=2)
    assert _records(two) == _records(one)  # bit for bit: the floats compare equal
    assert {d.record["pid"] for d in two} != {os.getpid()}


def test_a_killed_local_worker_is_rerun_and_the_sweep_completes(tmp_path: Path) -> None:
    units = [*_units(3), Unit("dies", dies_once, (str(tmp_path / "m"), 9))]
    done = fan_out(units, workers=2)
    assert all(d.ok for d in done), failures(done)
    assert done[-1].attempts == 2 and done[-1].record["seed"] == 9
    assert _records(done[:3]) == _records(fan_out(_units(3)))


def test_a_unit_that_always_kills_its_worker_is_reported_not_retried_forever() -> None:
    done = fan_out([Unit("u0", square_noise, (0,)), Unit("dies", always_dies, (1,))],
                   workers=2, retries=1)
    assert done[0].ok
    # charged only for the deaths while it ran alone; a first attempt beside u0 may or
    # may not have been under way when the pool broke
    assert not done[1].ok and done[1].attempts in (2, 3)
    assert "worker process died 2 times running it alone" in (done[1].error or "")


def test_the_journal_keeps_what_finished_and_resume_skips_it(tmp_path: Path) -> None:
    log, journal = tmp_path / "calls", tmp_path / "sweep.jsonl"
    header = {"bench": "t", "seed": 0}
    units = [Unit(f"u{i}", counted, (str(log), i)) for i in range(4)]
    fan_out(units[:2], journal=journal, header=header)  # "killed" after two units
    lines = journal.read_text().splitlines()
    assert json.loads(lines[0])["sweep"] == header and len(lines) == 3
    with journal.open("a") as f:
        f.write('{"key": "u2", "ok": tr')  # the line a kill cut short
    done = fan_out(units, journal=journal, resume=journal, header=header)
    assert [d.key for d in done] == ["u0", "u1", "u2", "u3"] and all(d.ok for d in done)
    assert [d.resumed for d in done] == [True, True, False, False]
    assert log.read_text().split() == ["0", "1", "2", "3"]  # each ran once in all
    assert set(read_journal(journal, header)) == {"u0", "u1", "u2", "u3"}
    # a resumed record is the record: the same as a fresh run's
    assert _records(done) == _records(fan_out(units))


def test_resume_refuses_another_sweeps_journal(tmp_path: Path) -> None:
    journal = tmp_path / "j.jsonl"
    fan_out(_units(1), journal=journal, header={"bench": "task", "seed": 0})
    with pytest.raises(FanOutError, match="different sweep .*differs in seed"):
        fan_out(_units(1), resume=journal, header={"bench": "task", "seed": 1})
    (tmp_path / "x.jsonl").write_text("hello\n")
    with pytest.raises(FanOutError, match="not a sweep journal"):
        fan_out(_units(1), resume=tmp_path / "x.jsonl")
    with pytest.raises(FanOutError, match="no such journal"):
        fan_out(_units(1), resume=tmp_path / "none.jsonl")


def test_duplicate_keys_are_refused() -> None:
    with pytest.raises(ValueError, match="share keys"):
        fan_out([Unit("a", square_noise, (0,)), Unit("a", square_noise, (1,))])


@pytest.fixture(scope="module")
def cluster():  # type: ignore[no-untyped-def]
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None,
                                  silence_logs=40) as c:
        yield c


def test_a_dask_cluster_gives_the_same_records_and_survives_a_killed_worker(
        cluster, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    units = [*_units(4), Unit("dies", dies_once, (str(tmp_path / "m"), 9))]
    done = fan_out(units, scheduler=cluster.scheduler_address)
    assert all(d.ok for d in done), failures(done)
    assert _records(done) == _records(fan_out([*_units(4), Unit("dies", square_noise, (9,))]))
    bad = fan_out([Unit("bad", fails, (3,))], scheduler=cluster.scheduler_address)
    assert bad[0].error == "ValueError: seed 3 is refused" and "Traceback" in bad[0].traceback


def test_an_unreachable_scheduler_is_one_clear_error() -> None:
    pytest.importorskip("distributed")
    import socket

    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(FanOutError, match=f"tcp://127.0.0.1:{port}: no Dask scheduler"):
        fan_out(_units(1), scheduler=f"tcp://127.0.0.1:{port}")


def test_a_units_error_names_its_type() -> None:
    from telegrasp.shared.fanout import error_text, error_type

    assert error_text(ValueError("bad: layout")) == "ValueError: bad: layout"
    assert error_type(error_text(ValueError("bad: layout"))) == "ValueError"
    assert error_type("its worker process died 4 times running it alone") is None
    assert error_type(None) is None
