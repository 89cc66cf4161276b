"""``telegrasp bench sweep CONFIG.toml``: the task benchmark over a grid of settings.

The grid (``[sweep.grid]``) crosses decoders, longest gaze windows, the
dynamic stopping rule's target accuracy and the number of virtual subjects
(a decoder without calibration, CCA or FBCCA, has no learned stopping margins
and runs with its longest window, whatever the target accuracy);
every point runs the chosen tasks ``runs`` times with the same seeded
placements (run ``i``: placement ``i``, subject ``i mod subjects``), so the
points differ only in their setting.  Each run is one unit of
:func:`telegrasp.shared.fanout.fan_out` (``--workers``, ``--scheduler``,
``--resume``), exactly as in ``bench task``.

The result is one table and one plot: per setting and task, the success rate
with its 95 % Wilson interval and the mean completion time of the successful
runs with its 95 % Student-t interval; the JSON report holds the same, and
the per-run records are in the journal.

An example: ``configs/sweep.toml``.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from telegrasp.lab import taskbench as tb

DECODER_NAMES = ("cca", "cca_weighted", "fbcca", "trca", "tdca", "dsf")


class Grid(BaseModel):
    """The axes; every combination is one setting."""

    model_config = ConfigDict(extra="forbid")

    decoder: list[str] = Field(default_factory=lambda: ["tdca"], min_length=1)
    max_gaze_s: list[float] = Field(default_factory=lambda: [2.0], min_length=1)
    target_accuracy: list[float] = Field(default_factory=lambda: [0.95], min_length=1)
    subjects: list[int] = Field(default_factory=lambda: [10], min_length=1)


class SweepConfig(BaseModel):
    """``[sweep]`` of the sweep's TOML file."""

    model_config = ConfigDict(extra="forbid")

    tasks: list[str] = Field(default_factory=lambda: ["whole"], min_length=1)
    runs: int = Field(10, ge=1, le=1000)
    seed: int = Field(0, ge=0)
    #: Dynamic stopping (steps every 0.25 s up to max_gaze_s); false: one fixed window.
    dynamic: bool = True
    calibration_trials: int = Field(60, ge=12, le=600)
    grid: Grid = Field(default_factory=Grid)

    def check(self) -> None:
        """Values pydantic's types cannot judge.

        Raises
        ------
        ValueError
            Naming the setting and what is allowed.
        """
        bad = [t for t in self.tasks if t not in tb.TASKS]
        if bad:
            raise ValueError(f"sweep.tasks: unknown {bad}; known: {', '.join(tb.TASKS)}")
        bad = [d for d in self.grid.decoder if d not in DECODER_NAMES]
        if bad:
            raise ValueError(f"sweep.grid.decoder: unknown {bad}; known: "
                             f"{', '.join(DECODER_NAMES)}")
        for g in self.grid.max_gaze_s:
            if not 0.5 <= g <= 8.0:
                raise ValueError(f"sweep.grid.max_gaze_s: {g} is outside 0.5-8 s")
        for a in self.grid.target_accuracy:
            if not 0.5 <= a < 1.0:
                raise ValueError(f"sweep.grid.target_accuracy: {a} is outside [0.5, 1)")
        for n in self.grid.subjects:
            if not 1 <= n <= 100:
                raise ValueError(f"sweep.grid.subjects: {n} is outside 1-100")


def load_sweep(path: Path) -> SweepConfig:
    """The sweep of the TOML file ``path`` (its ``[sweep]`` table).

    Raises
    ------
    telegrasp.shared.config.ConfigError
        A file that cannot be read or a value that cannot be used, in one message.
    """
    from telegrasp.shared.config import ConfigError, load_config

    if not Path(path).is_file():
        raise ConfigError(f"{path}: no such sweep file")
    cfg = load_config(SweepConfig, "sweep", path=Path(path), environ={})
    try:
        cfg.check()
    except ValueError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return cfg


def grid_settings(cfg: SweepConfig) -> list[tuple[tb.Setting, int]]:
    """``(setting, subjects)`` per grid point, in the file's order (decoder slowest)."""
    from telegrasp.commander.decoding.stopping import gaze_steps

    out = []
    g = cfg.grid
    for dec, gaze, acc, n in itertools.product(g.decoder, g.max_gaze_s, g.target_accuracy,
                                               g.subjects):
        # stopping margins are learned from a calibration: a decoder without one (CCA,
        # FBCCA) always uses its longest window, so it is swept as a fixed window
        dynamic = cfg.dynamic and dec not in ("cca", "fbcca")
        steps = gaze_steps(gaze) if dynamic else (gaze,)
        name = f"{dec} {gaze:g}s{' dyn acc' + f'{acc:g}' if dynamic else ''} n{n}"
        out.append((tb.Setting(name, dec, steps, dynamic, acc), n))
    return out


def run_sweep(cfg: SweepConfig, out: Path, *, scenario_path: Path | None = None,
              workers: int = 1, scheduler: str | None = None, journal: Path | None = None,
              resume: Path | None = None,
              progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every grid point's runs; the JSON-ready report (``rows``: one per setting and task).

    Raises
    ------
    telegrasp.shared.fanout.FanOutError
        When ``resume`` is another sweep's journal or ``scheduler`` does not answer.
    """
    from telegrasp.shared.fanout import failures, fan_out, read_journal
    from telegrasp.shared.scenario import SCENARIO_DIR

    say = progress or (lambda s: None)
    out.mkdir(parents=True, exist_ok=True)
    scenario_path = scenario_path or SCENARIO_DIR / "default.toml"
    points = grid_settings(cfg)
    rng = np.random.default_rng(cfg.seed)
    placements = [tb.draw_placement(rng) for _ in range(cfg.runs)]
    header = {"bench": "sweep", **cfg.model_dump(), "scenario": str(scenario_path)}
    if resume is not None:
        read_journal(resume, header)
    wall0 = time.perf_counter()
    used = sorted({i % n for st, n in points for i in range(cfg.runs)
                   if tb.needs_calibration(st)})
    if used:
        tb.calibrate_subjects(out, cfg.seed, used, cfg.calibration_trials, workers=workers,
                              scheduler=scheduler, progress=say)
    pairs = [(st, i % n) for st, n in points for i in range(cfg.runs)]
    with tb.built_stoppers(out, pairs, cfg.seed, workers=workers,
                           scheduler=scheduler) as built:
        units = tb.task_units(points, cfg.tasks, placements, out, cfg.seed, scenario_path,
                              built)
        done = fan_out(units, workers=workers, scheduler=scheduler, journal=journal,
                       resume=resume, header=header, on_done=tb.say_run(say, cfg.runs),
                       desc="runs")
    rec = {d.key: d.record for d in done if d.ok}
    rows = []
    for st, n in points:
        for task in cfg.tasks:
            runs = [r for i in range(cfg.runs)
                    if (r := rec.get(f"{st.name}/{task}/{i}")) and "skipped" not in r]
            rows.append({
                "setting": st.name, "decoder": st.method, "max_gaze_s": st.gaze_s,
                "target_accuracy": st.target_accuracy, "subjects": n, "task": task,
                **tb.summarise(runs),
            })
    report: dict[str, Any] = {"sweep": cfg.model_dump(), "rows": rows,
                              "failed_units": failures(done),
                              "wall_s": round(time.perf_counter() - wall0, 1)}
    report["files"] = {"plot": str(plot_sweep(rows, out / "sweep.png"))}
    if journal is not None:
        report["files"]["journal"] = str(journal)
    return report


def table(rows: list[dict[str, Any]]) -> str:
    """The sweep's rows for people: success and completion time with their intervals."""
    def ci(v: tuple[float, float] | None, pct: bool) -> str:
        if v is None:
            return "-"
        return f"[{100 * v[0]:.0f}, {100 * v[1]:.0f}]" if pct else f"[{v[0]:.1f}, {v[1]:.1f}]"

    width = max([len(r["setting"]) for r in rows] + [7])
    lines = [f"{'setting':{width}s}  task    runs  success  (95 % CI)    time, s  (95 % CI)",
             "-" * (width + 58)]
    for r in rows:
        sr = "-" if r["success_rate"] is None else f"{100 * r['success_rate']:.0f} %"
        ct = "-" if r["completion_s"] is None else f"{r['completion_s']:.1f}"
        lines.append(f"{r['setting']:{width}s}  {r['task']:6s}  {r['runs']:4d}  {sr:>7s}  "
                     f"{ci(r['success_ci95'], True):12s} {ct:>7s}  "
                     f"{ci(r['completion_ci95'], False)}")
    return "\n".join(lines)


def plot_sweep(rows: list[dict[str, Any]], path: Path) -> Path:
    """Success rate and completion time per setting (one colour per task), 95 % CIs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["setting"] for r in rows))
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(max(8.0, 1.2 * len(names) + 4), 4.5))
    width = 0.8 / len(tasks)
    x = np.arange(len(names))
    for k, task in enumerate(tasks):
        mine = {r["setting"]: r for r in rows if r["task"] == task}
        for ax, key, ci_key, scale in ((a1, "success_rate", "success_ci95", 100.0),
                                       (a2, "completion_s", "completion_ci95", 1.0)):
            vals = np.array([scale * (mine[n][key] or 0.0) for n in names])
            lo = np.array([scale * c[0] if (c := mine[n][ci_key]) else np.nan for n in names])
            hi = np.array([scale * c[1] if (c := mine[n][ci_key]) else np.nan for n in names])
            err = np.nan_to_num(np.vstack([vals - lo, hi - vals]))
            ax.bar(x + k * width, vals, width, yerr=err, capsize=3, label=task)
    for ax, ylabel in ((a1, "success rate, % (95 % Wilson CI)"),
                       (a2, "completion time, s (95 % t CI, successful runs)")):
        ax.set_xticks(x + width * (len(tasks) - 1) / 2, names, rotation=30, ha="right",
                      fontsize=8)
        ax.set_ylabel(ylabel)
        ax.grid(axis="y", alpha=0.3)
    a1.set_ylim(0, 105)
    a2.legend(fontsize=8, title="task")
    runs = rows[0]["runs"] if rows else 0
    fig.suptitle(f"telegrasp bench sweep: {len(names)} settings, about {runs} runs each")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
