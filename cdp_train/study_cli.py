"""``cdp-study``: the paper's experiments in simulation, end to end, in one resumable command."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import click

from cdp_train.study import PRESETS, STAGES, Study


@click.command()
@click.option("--preset", type=click.Choice(sorted(PRESETS)), default="full", show_default=True,
              help="full: the paper's protocol (100 demos per connector, 50 evaluation episodes); soft_gel: the "
                   "same on a softer gel twist, with the tactile pose loss; upright: soft_gel with demos that stand "
                   "the plug upright in the socket, and three DAgger rounds; quick: the same stages, tiny.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Working directory for episodes, datasets and policies (default per preset).")
@click.option("--results", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where the tables, plots and summary.json go (default per preset).")
@click.option("--stages", default=",".join(STAGES), show_default=True, help="Comma-separated stages to run.")
@click.option("--seed", default=0, show_default=True, type=int, help="Training demos use seeds SEED, SEED+1, …")
@click.option("--workers", default=None, type=click.IntRange(min=1), help="Parallel episode workers.")
@click.option("--epochs", default=None, type=click.IntRange(min=1), help="Override the preset's training epochs.")
@click.option("--checkpoint", type=click.Choice(["last", "best"]), default=None,
              help="Evaluate each policy's last epoch or its lowest-validation-loss epoch (default per preset).")
@click.option("--dagger-rounds", default=None, type=click.IntRange(min=1),
              help="Override the preset's DAgger rounds; a resumed study keeps the rounds it has finished.")
def main(preset: str, out: Path | None, results: Path | None, stages: str, seed: int, workers: int | None,
         epochs: int | None, checkpoint: str | None, dagger_rounds: int | None) -> None:
    """Run (or resume) the study; a rerun skips the stages that are done."""
    cfg = PRESETS[preset]
    overrides = {"seed": seed, **({"out": str(out)} if out else {}), **({"results": str(results)} if results else {}),
                 **({"workers": workers} if workers else {}), **({"epochs": epochs} if epochs else {}),
                 **({"checkpoint": checkpoint} if checkpoint else {}),
                 **({"dagger_rounds": dagger_rounds} if dagger_rounds else {})}
    cfg = dataclasses.replace(cfg, **overrides)
    chosen = tuple(s.strip() for s in stages.split(",") if s.strip())
    unknown = [s for s in chosen if s not in STAGES]
    if unknown:
        click.echo(f"cdp-study: error: unknown stage '{unknown[0]}' (stages: {', '.join(STAGES)})", err=True)
        sys.exit(2)
    try:
        Study(cfg, log=lambda line: click.echo(line, err=True)).run(chosen)
    except ValueError as err:
        click.echo(f"cdp-study: error: {err}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
