"""The protocol's command: ``telegrasp send``, for driving an executor by hand.

:func:`register` adds it to the root app (:mod:`telegrasp.lab.cli`).
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import TYPE_CHECKING

import typer
from telegrasp.shared.config import ConfigError, load_config, parse_host_port

if TYPE_CHECKING:
    from telegrasp.protocol.aio import CommandClient
    from telegrasp.protocol.client_core import Completed
    from telegrasp.protocol.config import NetworkConfig
    from telegrasp.protocol.state import RobotState


def load_network(config: Path | None,
                 key_file: Path | None) -> tuple[NetworkConfig, bytes | None]:
    """The ``[network]`` settings (``config``: a TOML file) and the key they name.

    ``key_file`` overrides the file's key file (else ``TELEGRASP_KEY``).

    Raises
    ------
    ConfigError, ValueError
        A bad settings file or key.
    """
    from telegrasp.protocol.config import NetworkConfig

    overrides = {"key_file": str(key_file)} if key_file else {}
    cfg = load_config(NetworkConfig, "network", path=config, overrides=overrides)
    return cfg, cfg.load_key()


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add ``send`` to ``app`` (``bench protocol`` is the lab's: :mod:`telegrasp.lab.cli`)."""
    del bench

    @app.command("send")
    def send(
        target: str = typer.Argument(..., help="Executor HOST:PORT, e.g. 127.0.0.1:47800."),
        bodies: list[str] = typer.Argument(
            ..., help="Table 2 command(s), e.g. '[O,T,x,50]' '[O,G,g,1]'."
        ),
        wait: bool = typer.Option(
            True, "--wait/--no-wait", help="Wait for each motion's completion."
        ),
        key_file: Path | None = typer.Option(
            None, "--key-file", help="Pre-shared key file (or TELEGRASP_KEY)."
        ),
        config: Path | None = typer.Option(
            None, "--config", "-c", help="TOML with a [network] table."
        ),
        timeout: float = typer.Option(30.0, "--timeout", help="Longest wait for a completion, s."),
    ) -> None:
        """Send command(s) to an executor and print its replies, for driving the robot by hand.

        Exit status: 0 all done, 1 a command was refused or failed, 2 bad input, 3 no answer.
        """
        from telegrasp.protocol.aio import CommandClient
        from telegrasp.protocol.client_core import Acked, Completed, Lost, Refused
        from telegrasp.protocol.commands import BodyError, parse_body

        try:
            host, port = parse_host_port(target)
            commands = [parse_body(b) for b in bodies]
            net, key = load_network(config, key_file)
        except (BodyError, ValueError, ConfigError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None

        def show(state: RobotState) -> str:
            return (
                f"at ({state.x_mm:.1f}, {state.y_mm:.1f}, {state.z_mm:.1f}) mm, "
                f"posture {state.posture.value}, "
                f"grip {state.grip}, {'holding' if state.holding else 'empty'}"
                f"{', CRUSHED' if state.crushed else ''}{', busy' if state.busy else ''}"
            )

        async def main() -> int:
            client = await CommandClient.connect(host, port, net, key)
            status = 0
            try:
                for cmd in commands:
                    ev = await client.request(cmd)
                    if isinstance(ev, Lost):
                        typer.echo(
                            f"{cmd}: no acknowledgement from {target} within the command "
                            f"deadline of {net.command_deadline_s:g} s ([network] "
                            "command_deadline_s; --timeout is the wait for the completion): "
                            "executor down, wrong port or wrong key?"
                        )
                        return 3
                    if isinstance(ev, Refused):
                        typer.echo(f"{cmd}: refused {ev.reason}; {show(ev.state)}")
                        status = 1
                        continue
                    assert isinstance(ev, Acked)
                    typer.echo(f"{cmd}: accepted in {ev.rtt_s * 1000:.1f} ms; {show(ev.state)}")
                    if not wait:
                        continue
                    done = await _completion(client, ev.seq, timeout)
                    if done is None:
                        typer.echo(f"{cmd}: accepted, but no completion within --timeout "
                                   f"{timeout:g} s")
                        return 3
                    verdict = "done" if done.ok else f"failed {done.reason}"
                    typer.echo(f"{cmd}: {verdict}; {show(done.state)}")
                    status = status or (0 if done.ok else 1)
                return status
            finally:
                await client.close()

        async def _completion(client: CommandClient, seq: int, limit: float) -> Completed | None:
            async def wait_for_it() -> Completed:
                while True:
                    e = await client.events.get()
                    if isinstance(e, Completed) and e.seq == seq:
                        return e

            try:
                return await asyncio.wait_for(wait_for_it(), limit)
            except TimeoutError:
                return None

        raise typer.Exit(asyncio.run(main()))
