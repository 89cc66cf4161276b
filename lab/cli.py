"""The ``telegrasp`` command: one typer app, subcommands per part.

Each part of the system registers its own subcommands from a ``register(app,
bench)`` function in its own module (listed in ``_PARTS``), so the CLI grows
without one file knowing every part's options.
"""

from __future__ import annotations

import importlib
import importlib.util

import typer

app = typer.Typer(
    name="telegrasp",
    help="Hands-free tele-grasping: SSVEP commander and PyBullet executor.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
bench = typer.Typer(
    help="Benchmarks. Each prints human-readable progress, then JSON as its last line.",
    no_args_is_help=True,
)
app.add_typer(bench, name="bench")

# Modules that add subcommands.  Each defines register(app, bench).
_PARTS = [
    "telegrasp.shared.sysinfo",
    "telegrasp.protocol.cli",
    "telegrasp.executor.cli",
    "telegrasp.executor.robot.cli",
    "telegrasp.executor.video.cli",
    "telegrasp.commander.cli",
    "telegrasp.commander.signal_cli",
    "telegrasp.commander.gui_cli",
    "telegrasp.commander.replay_cli",
    "telegrasp.lab.experiments_cli",
]


def _register_parts() -> None:
    for name in _PARTS:
        try:
            if importlib.util.find_spec(name) is None:
                continue
        except ModuleNotFoundError:  # parent package not there yet
            continue
        importlib.import_module(name).register(app, bench)


_register_parts()


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
