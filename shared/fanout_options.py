"""The options every fanned-out benchmark takes: ``--workers``, ``--scheduler``, ``--resume``.

``def bench_x(..., workers: WorkersOption = 1, scheduler: SchedulerOption = None,
resume: ResumeOption = None)``, then :func:`run_units` runs the bench's units
with them (see :mod:`telegrasp.shared.fanout`), turning a sweep that cannot
run as asked (a journal of another sweep, no scheduler) into one line, exit 2.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer
from telegrasp.shared.fanout import Done, FanOutError, Unit, fan_out

WorkersOption = Annotated[int, typer.Option(
    "--workers", min=1, max=256, help="Local worker processes for the independent units "
    "(runs, subjects, placements); 1 runs them one after another in this process. The "
    "results are the same for any number.")]
SchedulerOption = Annotated[str | None, typer.Option(
    "--scheduler", metavar="tcp://HOST:PORT", help="Send the units to this Dask "
    "distributed scheduler instead of local workers (pip install 'telegrasp[cluster]'; "
    "start `dask scheduler` and `dask worker` yourself, with telegrasp installed on "
    "each worker).")]
ResumeOption = Annotated[Path | None, typer.Option(
    "--resume", help="A journal (.jsonl) an earlier run of the same sweep wrote: its "
    "finished units are not run again.")]


@contextmanager
def usage_errors() -> Iterator[None]:
    """A :class:`~telegrasp.shared.fanout.FanOutError` inside (a journal of another sweep,
    an unreachable scheduler) becomes ``typer.BadParameter``: one line naming the option,
    exit 2."""
    try:
        yield
    except FanOutError as exc:
        raise typer.BadParameter(str(exc)) from None  # the message names the option


def run_units(units: Iterable[Unit], *, workers: int, scheduler: str | None,
              resume: Path | None, journal: Path | None, header: Mapping[str, Any],
              on_done: Callable[[Done], None] | None = None,
              desc: str = "units") -> list[Done]:
    """:func:`~telegrasp.shared.fanout.fan_out` for a command: its errors become
    ``typer.BadParameter`` naming the option (exit 2, one line)."""
    with usage_errors():
        return fan_out(units, workers=workers, scheduler=scheduler, journal=journal,
                       resume=resume, header=header, on_done=on_done, desc=desc)


__all__ = ["WorkersOption", "SchedulerOption", "ResumeOption", "run_units", "usage_errors"]
