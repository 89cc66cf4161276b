"""``telegrasp replay FILE``: decide a recorded session's trials again, offline."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer, bench: typer.Typer) -> None:
    @app.command("replay")
    def replay_cmd(
        path: Path = typer.Argument(
            ..., help="Session recording (.xdf) written by the commander or demo."
        ),
        decoder: str = typer.Option(
            "cca", "--decoder", help="cca, fbcca, cca_weighted, trca, tdca or dsf."
        ),
        calibration: Optional[Path] = typer.Option(
            None, "--calibration", help="Per-user file (needed by all but cca and fbcca)."
        ),
        gaze_s: float = typer.Option(
            4.0, "--gaze-s", min=0.5, max=10.0, help="Longest gaze window, s."
        ),
        dynamic: bool = typer.Option(
            False, "--dynamic/--fixed", help="Dynamic stopping (default: fixed window)."
        ),
        config: Optional[Path] = typer.Option(
            None, "--config", "-c", help="Commander TOML (block frequencies, filters)."
        ),
        json_path: Optional[Path] = typer.Option(
            None, "--json", help="Also write the result here."
        ),
        chunk_samples: Optional[int] = typer.Option(
            None,
            "--chunk-samples",
            min=1,
            help="Feed the EEG through the live path in chunks of this many samples "
            "(default: eeg.replay.chunk_s of the config, 0.04 s, as the live sources deliver).",
        ),
    ) -> None:
        """Run a decoder over a recording's EEG, trial by trial; compare with the live decisions.

        Prints a line per trial (intended, recorded and replayed block) and the
        accuracies; the JSON object is the last line.
        """
        import numpy as np
        from telegrasp.commander.config import CommanderConfig
        from telegrasp.commander.decoding.config import DecoderConfig
        from telegrasp.commander.replay import ReplayError, replay, summarise
        from telegrasp.shared.config import ConfigError, load_config

        try:
            cfg = load_config(CommanderConfig, "commander", path=config)
            steps = tuple(s for s in (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0) if s < gaze_s) + (
                gaze_s,
            )
            dec = DecoderConfig(
                method=decoder,
                calibration=calibration,
                dynamic=dynamic,
                steps_s=steps if dynamic else (gaze_s,),
            )
            freqs = np.array([b.freq_hz for b in cfg.gui.blocks.block])
            trials = replay(
                path,
                dec,
                freqs,
                cfg.eeg.filters,
                cfg.eeg.quality,
                chunk_s=cfg.eeg.replay.chunk_s,
                chunk_samples=chunk_samples,
            )
        except (ConfigError, ReplayError, ValueError, OSError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None
        result = summarise(trials)
        for t in trials:
            typer.echo(
                f"trial {t.trial:3d} {t.substep:<11} intended {t.intended!s:>4}  "
                f"recorded {t.recorded!s:>4}  replayed {t.replayed!s:>4} ({t.replayed_outcome}, "
                f"{t.replayed_window_s:.2f} s)"
            )
        typer.echo(
            f"{decoder}: replayed accuracy {result['replayed_accuracy']}, recorded "
            f"{result['recorded_accuracy']}, agreement {result['agreement']}"
        )
        text = json.dumps({"decoder": decoder, "gaze_s": gaze_s, **result})
        if json_path is not None:
            json_path.write_text(text + "\n")
        typer.echo(text)
