"""``cdp-train``: train the ContactDP policy (or its vision-only baseline / an ablation) on shards."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import click

from cdp_data.dataset import DatasetError
from cdp_data.modalities import CONTACTDP
from cdp_train.checkpoint import CheckpointError
from cdp_train.configuration import MODALITIES, PRESETS, PolicyConfig, PolicyConfigError, checked_value
from cdp_train.train import BatchEta, TrainConfig, TrainingError, run_exists, train


def _fail(message: str) -> None:
    click.echo(f"cdp-train: error: {' '.join(message.split())}", err=True)
    sys.exit(2)


class _Progress:
    def __init__(self) -> None:
        self.eta = BatchEta()
        self.last = 0.0

    def __call__(self, done: int, total: int, message: str) -> None:
        eta = self.eta(done, total)  # every batch: the first one seen marks where a resumed run starts
        now = time.perf_counter()
        if now - self.last < 1.0 and done != total:
            return
        self.last = now
        click.echo(f"\r{message}: batch {done}/{total}  ETA {eta:6.0f} s", nl=done == total, err=True)


@click.command()
@click.option("--dataset", type=click.Path(exists=True, file_okay=False, path_type=Path), required=True)
@click.option("--modalities", default=",".join(CONTACTDP.modalities), show_default=True,
              help=f"Comma-separated subset of {', '.join(sorted(MODALITIES))}; 'vision' alone is the DP baseline.")
@click.option("--preset", type=click.Choice(PRESETS), default="cpu", show_default=True)
@click.option("--epochs", default=10, show_default=True, type=click.IntRange(min=1))
@click.option("--batch-size", default=64, show_default=True, type=click.IntRange(min=1))
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Run directory.")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last epoch.")
@click.option("--init", "init", type=click.Path(exists=True, path_type=Path), default=None,
              help="Start from this checkpoint (fine-tuning on a few demos of a new connector).")
@click.option("--vision-weights", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Pretrained ViT weights (a local .safetensors or state-dict file).")
@click.option("--tactile-weights", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Pretrained ResNet-18 weights (a local file).")
@click.option("--connectors", default=None, help="Train on these connectors only (comma-separated).")
@click.option("--workers", default=0, show_default=True, type=click.IntRange(min=0), help="DataLoader workers.")
@click.option("--max-batches", default=None, type=click.IntRange(min=1), help="Cap batches per epoch (quick runs).")
@click.option("--set", "settings", multiple=True, metavar="FIELD=VALUE",
              help="Override a PolicyConfig field of the preset, the value as JSON or a bare word (repeatable), "
                   "e.g. --set prediction_type=sample --set lr=3e-4 (the study's settings).")
@click.option("--lr", default=None, type=click.FloatRange(min=0, min_open=True),
              help="Peak learning rate of this run (e.g. lower for fine-tuning with --init).")
@click.option("--freeze", "frozen", multiple=True, metavar="PREFIX",
              help="Keep the parameters under this name prefix fixed (repeatable), e.g. --freeze obs_encoder.wrist.")
@click.option("--train-on-failures", is_flag=True,
              help="Train on failed episodes too (DAgger rollouts, recorded with --driver dagger:RUN_DIR, "
                   "carry the expert's label on every step, whatever the outcome).")
def main(dataset: Path, modalities: str, preset: str, epochs: int, batch_size: int, seed: int, out: Path,
         resume: bool, init: Path | None, vision_weights: Path | None, tactile_weights: Path | None,
         connectors: str | None, workers: int, max_batches: int | None, settings: tuple[str, ...],
         lr: float | None, frozen: tuple[str, ...], train_on_failures: bool) -> None:
    """Train a diffusion policy; launch with torchrun for several ranks (DDP, gloo on CPU, NCCL on GPU)."""
    if run_exists(out) and not resume:
        _fail(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    if resume and not run_exists(out):
        _fail(f"{out}: no run to resume (no train_config.json); leave out --resume to start one")
    init_dir = init / "checkpoint" if init is not None and (init / "checkpoint").is_dir() else init
    cfg = TrainConfig(
        dataset=str(dataset), out=str(out), modalities=tuple(m.strip() for m in modalities.split(",") if m.strip()),
        preset=preset, epochs=epochs, batch_size=batch_size, seed=seed, num_workers=workers,
        init=str(init_dir) if init_dir else None, vision_weights=str(vision_weights) if vision_weights else None,
        tactile_weights=str(tactile_weights) if tactile_weights else None,
        connectors=tuple(connectors.split(",")) if connectors else None, max_batches_per_epoch=max_batches,
        policy_overrides=tuple(_policy_setting(s) for s in settings), lr=lr, frozen=frozen,
        train_on_failures=train_on_failures)
    try:
        summary = train(cfg, progress=_Progress())
    except (TrainingError, CheckpointError, PolicyConfigError, DatasetError) as err:
        _fail(str(err))
    except OSError as err:  # e.g. a full disk while saving: the last committed epoch stays whole
        _fail(f"{err.filename}: {err.strerror}" if err.filename else str(err))
    if int(os.environ.get("RANK", "0")) == 0:
        click.echo(f"{summary['modalities']}: {summary['epochs']} epochs, {summary['steps']} steps on "
                   f"{summary['windows']} windows ({summary['train_episodes']} episodes, "
                   f"{summary['val_episodes']} held out); train loss {summary['final_train_loss']:.4f}"
                   + (f", val loss {summary['final_val_loss']:.4f}" if summary["final_val_loss"] is not None else "")
                   + f" -> {out}")


def _policy_setting(text: str) -> tuple[str, object]:
    name, sep, value = (part.strip() for part in text.partition("="))
    if not sep or name not in {f.name for f in dataclasses.fields(PolicyConfig)}:
        _fail(f"--set {text}: expected FIELD=VALUE with a PolicyConfig field")
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value  # a bare word: a string field such as prediction_type=sample
    try:
        return name, checked_value(name, parsed)
    except PolicyConfigError as err:
        _fail(f"--set {text}: {err}")


if __name__ == "__main__":
    main()
