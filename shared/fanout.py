"""Independent benchmark units, run here, in local worker processes or on a Dask cluster.

A benchmark sweep is a list of :class:`Unit`: a stable key and a pure function of
its arguments (settings and seed) that returns the unit's JSON-ready record.
:func:`fan_out` runs them

- one after another in this process (``workers=1``, the default),
- in ``workers`` local processes (:class:`concurrent.futures.ProcessPoolExecutor`,
  started with ``spawn``, so no worker inherits a PyBullet client or a thread), or
- on a Dask distributed cluster (``scheduler="tcp://HOST:PORT"``; the optional
  extra ``telegrasp[cluster]``), whose scheduler re-runs a unit whose worker died.

and returns one :class:`Done` per unit in the units' order, whatever order they
finished in, so a report assembled from them is the same for any ``workers`` or
scheduler.  Every unit runs with one BLAS thread (threadpoolctl): a sum over a
different number of threads can differ in its last bit.

A unit that raises is reported (its error and traceback) and the sweep goes on;
a local worker that dies (killed, out of memory) breaks the pool: the pool is
rebuilt and the units that were running on it are run again, up to
``retries`` times each.  Each finished unit is appended to a journal (JSON
Lines, flushed and synced line by line) when one is given; ``resume`` reads
such a journal and skips the units it holds as finished.  The journal's first
line describes the sweep (``header``): a journal written by a different sweep
is refused, not mixed in.

This module lives in ``shared`` so that every benchmark, the commander's and
the executor's included, uses the same helper (dependencies point down).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

#: The journal's format, in its first line.
JOURNAL_FORMAT = "telegrasp-fanout-journal"
JOURNAL_VERSION = 1


class FanOutError(Exception):
    """A sweep that cannot run as asked (a bad journal, an unreachable scheduler)."""


@dataclass(frozen=True)
class Unit:
    """One independent piece of a sweep: ``fn(*args, **kwargs)`` -> a JSON-ready record.

    ``fn`` must be a module-level function (a worker imports it by name); ``key`` is
    unique in the sweep and the same every time the sweep is set up.  ``cost`` is a
    rough relative run time: workers start the costliest units first, so that a long
    unit does not finish alone at the end (the results do not depend on it).
    """

    key: str
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    cost: float = 1.0


@dataclass
class Done:
    """A finished unit: its record, or why it has none."""

    key: str
    ok: bool
    record: Any = None
    error: str | None = None
    traceback: str | None = None
    attempts: int = 1
    wall_s: float = 0.0
    resumed: bool = False

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("resumed")
        return d


def error_text(exc: BaseException) -> str:
    """A unit's error as its record keeps it: ``"TypeName: message"``."""
    return f"{type(exc).__name__}: {exc}"


def error_type(error: str | None) -> str | None:
    """The exception type's name in an :func:`error_text` (None for a worker that died)."""
    if not error:
        return None
    kind, sep, _ = error.partition(": ")
    return kind if sep and kind.isidentifier() else None


def call_unit(fn: Callable[..., Any], args: tuple[Any, ...], kwargs: Mapping[str, Any]
              ) -> tuple[bool, Any, str | None, str | None, float]:
    """Run one unit where it lands (here or in a worker) with one BLAS thread:
    ``(ok, record, error, traceback, wall_s)``; an exception becomes its text."""
    from threadpoolctl import threadpool_limits

    t0 = time.perf_counter()
    try:
        with threadpool_limits(limits=1):
            record = fn(*args, **dict(kwargs))
    except Exception as exc:  # the unit's failure is its result, the sweep goes on
        return (False, None, error_text(exc), traceback.format_exc(),
                time.perf_counter() - t0)
    return True, record, None, None, time.perf_counter() - t0


def _worker_init() -> None:
    """Before a local worker imports numpy: one thread per BLAS library."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


# -- the journal --------------------------------------------------------------------------


def read_journal(path: Path, header: Mapping[str, Any] | None = None) -> dict[str, Done]:
    """The finished units of the journal ``path`` (a unit that failed is not finished:
    a resumed sweep runs it again).  A line cut short by a kill is skipped.

    Raises
    ------
    FanOutError
        When ``path`` is not a journal, or was written by a sweep whose header differs.
    """
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise FanOutError(f"--resume {path}: no such journal") from None
    except UnicodeDecodeError:
        raise FanOutError(f"--resume {path}: not a journal (not text)") from None
    try:
        head = json.loads(lines[0]) if lines else None
    except json.JSONDecodeError:
        head = None
    if not isinstance(head, dict) or head.get("format") != JOURNAL_FORMAT:
        raise FanOutError(f"--resume {path}: not a sweep journal (its first line is not "
                          f"a {JOURNAL_FORMAT} header)")
    if header is not None and head.get("sweep") != _plain(header):
        theirs, ours = head.get("sweep") or {}, _plain(header)
        diff = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
        raise FanOutError(f"--resume {path}: written by a different sweep "
                          f"(differs in {', '.join(diff)}); start a new journal or "
                          f"repeat that sweep's settings")
    done: dict[str, Done] = {}
    for line in lines[1:]:
        try:
            d = json.loads(line)
            if d.get("ok"):
                done[d["key"]] = Done(**d, resumed=True)
        except (json.JSONDecodeError, TypeError, AttributeError):
            continue  # a line a kill cut short: that unit runs again
    return done


def _plain(obj: Any) -> Any:
    """``obj`` as JSON would give it back (tuples as lists, paths as text)."""
    return json.loads(json.dumps(obj, default=str))


class _Journal:
    """Appends finished units, one JSON line each, flushed and synced."""

    def __init__(self, path: Path, header: Mapping[str, Any], keep: Iterable[Done],
                 append: bool) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        if append:
            with path.open("rb") as f:  # its last byte only
                cut = f.seek(0, os.SEEK_END) > 0 and f.seek(-1, os.SEEK_END) >= 0 \
                    and f.read(1) != b"\n"
            self._f = path.open("a", encoding="utf-8")
            if cut:
                self._f.write("\n")  # after the line a kill cut short
            return
        self._f = path.open("w", encoding="utf-8")
        self._line({"format": JOURNAL_FORMAT, "version": JOURNAL_VERSION,
                    "sweep": _plain(header)})
        for d in keep:
            self.add(d)

    def _line(self, obj: Any) -> None:
        self._f.write(json.dumps(obj, default=str) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def add(self, d: Done) -> None:
        self._line(d.to_json())

    def close(self) -> None:
        self._f.close()


# -- the engines --------------------------------------------------------------------------


def _in_process(units: list[Unit]) -> Iterator[Done]:
    for u in units:
        ok, rec, err, tb, wall = call_unit(u.fn, u.args, u.kwargs)
        yield Done(u.key, ok, rec, err, tb, 1, wall)


def _local_pool(units: list[Unit], workers: int, retries: int) -> Iterator[Done]:
    """At most ``workers`` units in flight.  When the pool breaks (a worker died), the
    units that were on it are suspects: each runs again alone in a new pool, so only
    the unit whose own worker dies is charged with it, ``retries`` times at most."""
    ctx = multiprocessing.get_context("spawn")
    todo, suspects = deque(units), deque[Unit]()
    attempts = {u.key: 0 for u in units}
    deaths = {u.key: 0 for u in units}
    while todo or suspects:
        broken: list[Unit] = []
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init) as pool:
            running: dict[Future[Any], Unit] = {}
            while todo or suspects or running:
                while len(running) < workers and (todo or suspects):
                    solo = bool(suspects)
                    if solo and running:
                        break  # a suspect runs alone
                    u = suspects.popleft() if solo else todo.popleft()
                    attempts[u.key] += 1
                    running[pool.submit(call_unit, u.fn, u.args, u.kwargs)] = u
                    if solo:
                        break
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in finished:
                    u = running.pop(fut)
                    try:
                        ok, rec, err, tb, wall = fut.result()
                    except BrokenProcessPool:
                        broken.append(u)
                        continue
                    yield Done(u.key, ok, rec, err, tb, attempts[u.key], wall)
                if broken:  # the pool is dead: every unit still on it failed with it
                    broken.extend(running.values())
                    break
        if len(broken) > 1:
            suspects.extend(broken)
            continue
        for u in broken:  # it was alone: its own worker died
            deaths[u.key] += 1
            if deaths[u.key] > retries:
                yield Done(u.key, False, None,
                           f"its worker process died {deaths[u.key]} times running it alone "
                           f"(killed, out of memory or crashed)", None, attempts[u.key], 0.0)
            else:
                suspects.append(u)


def _dask(units: list[Unit], scheduler: str) -> Iterator[Done]:
    """On the Dask cluster at ``scheduler``; a unit whose worker died is re-run by the
    scheduler (``distributed.scheduler.allowed-failures`` times, 3 by default)."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise FanOutError("--scheduler needs Dask distributed: pip install "
                          "'telegrasp[cluster]'") from None
    try:
        client = Client(scheduler, timeout="10s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise FanOutError(f"--scheduler {scheduler}: no Dask scheduler answered "
                          f"({type(exc).__name__}: {exc})") from None
    try:
        tag = f"{os.getpid()}-{time.time_ns()}"
        futs = {client.submit(call_unit, u.fn, u.args, dict(u.kwargs), pure=False,
                              key=f"telegrasp-unit-{u.key}-{tag}"): u for u in units}
        for fut in as_completed(list(futs), loop=client.loop):
            u = futs[fut]
            try:
                ok, rec, err, tb, wall = fut.result()
            except Exception as exc:  # KilledWorker: its workers kept dying
                yield Done(u.key, False, None, error_text(exc),
                           traceback.format_exc(), 1, 0.0)
                continue
            yield Done(u.key, ok, rec, err, tb, 1, wall)
    finally:
        client.close()


# -- the helper ---------------------------------------------------------------------------


def fan_out(units: Iterable[Unit], *, workers: int = 1, scheduler: str | None = None,
            journal: Path | None = None, resume: Path | None = None,
            header: Mapping[str, Any] | None = None, retries: int = 2,
            on_done: Callable[[Done], None] | None = None,
            desc: str = "units") -> list[Done]:
    """Run ``units`` (see the module's docstring); one :class:`Done` per unit, in order.

    ``on_done`` is called in this process as each unit finishes (or is resumed), e.g.
    to print a line; a progress bar on standard error counts them.

    Raises
    ------
    FanOutError
        When ``resume`` is not this sweep's journal, or ``scheduler`` does not answer.
    ValueError
        When two units share a key, or ``workers`` < 1.
    """
    from telegrasp.shared.progress import progress

    units = list(units)
    keys = [u.key for u in units]
    if len(set(keys)) != len(keys):
        dup = sorted({k for k in keys if keys.count(k) > 1})
        raise ValueError(f"units share keys: {dup[:5]}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, not {workers}")
    header = dict(header or {})
    kept = read_journal(resume, header) if resume is not None else {}
    kept = {k: d for k, d in kept.items() if k in set(keys)}
    log = None
    if journal is not None:
        same = resume is not None and Path(resume).resolve() == Path(journal).resolve()
        log = _Journal(Path(journal), header, kept.values(), append=same)
    got: dict[str, Done] = {}
    bar = progress(total=len(units), desc=desc, unit="unit")
    try:
        for d in kept.values():
            got[d.key] = d
            bar.update(1)
            if on_done:
                on_done(d)
        todo = [u for u in units if u.key not in got]
        if not todo:
            engine: Iterator[Done] = iter(())
        elif workers == 1 and not scheduler:
            engine = _in_process(todo)
        else:  # the costliest first (a stable sort: equal costs keep their order)
            todo = sorted(todo, key=lambda u: -u.cost)
            engine = (_dask(todo, scheduler) if scheduler
                      else _local_pool(todo, workers, retries))
        for d in engine:
            got[d.key] = d
            if log is not None:
                log.add(d)
            bar.update(1)
            if on_done:
                on_done(d)
    finally:
        bar.close()
        if log is not None:
            log.close()
    return [got[k] for k in keys]


def failures(done: Iterable[Done]) -> dict[str, dict[str, Any]]:
    """The report's ``failed_units``: each unit that has no record, with why."""
    return {d.key: {"error": d.error, "traceback": d.traceback, "attempts": d.attempts}
            for d in done if not d.ok}


def journal_beside(json_path: Path | None, folder: Path, name: str) -> Path:
    """Where a bench writes its journal: ``REPORT.jsonl`` beside ``--json REPORT.json``,
    else ``folder/name.jsonl``."""
    if json_path is not None and str(json_path) != "-":
        return Path(json_path).with_suffix(".jsonl")
    return folder / f"{name}.jsonl"


__all__ = ["Unit", "Done", "FanOutError", "fan_out", "failures", "read_journal",
           "error_text", "error_type", "journal_beside", "call_unit"]
