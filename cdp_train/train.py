"""Training a diffusion policy on a shard dataset: epochs of AdamW + EMA, validation on held-out
episodes, a checkpoint per epoch, exact resume, and data-parallel ranks through ``torchrun``.

A run directory holds ``train_config.json`` (the resolved settings), ``policy_config.json``,
``summary.json`` and what each epoch's save writes into a new ``epochs/epoch-NNNN/``:
``checkpoint/`` (the latest policy, loadable by the runner), ``best_checkpoint/`` (the epoch of
lowest validation loss, when there is a validation split), ``train_state/`` (optimizer, LR schedule,
EMA, RNG, epoch) for ``--resume``, and ``losses.csv`` / ``losses.png``. The save is committed by
one rename, of the link ``current`` to that directory; the run's ``checkpoint``, ``best_checkpoint``,
``train_state`` and ``losses.*`` are links through ``current``. So a kill at any moment leaves the
last committed epoch whole, and a resume goes on from it exactly.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import pickle
import shutil
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import save_file

from cdp_data.dataset import WindowDataset, manifest_digest, read_manifest
from cdp_data.modalities import CONTACTDP
from cdp_data.shards import PLUG_IN_HAND, TACTILE, WRIST
from cdp_train.checkpoint import (
    load_backbone_weights,
    load_policy,
    load_weights,
    read_checkpoint_config,
    read_tensors,
    save_checkpoint,
)
from cdp_train.configuration import PolicyConfig
from cdp_train.modeling import DiffusionPolicy, make_ema, make_lr_schedule, make_optimizer

BEST_CHECKPOINT = "best_checkpoint"  # the epoch with the lowest validation loss (EMA weights), beside the last
TRAIN_CONFIG = "train_config.json"
EPOCHS = "epochs"  # epochs/epoch-NNNN: all that one epoch's save writes
CURRENT = "current"  # the link to the committed epoch directory
COMMITTED = ("checkpoint", BEST_CHECKPOINT, "train_state", "losses.csv", "losses.png")  # links through `current`


class TrainingError(ValueError):
    """A training run cannot start or continue; ``str`` names the file and the problem."""


@dataclass(frozen=True)
class TrainConfig:
    dataset: str
    out: str
    modalities: tuple[str, ...] = CONTACTDP.modalities
    preset: str = "cpu"
    epochs: int = 10
    batch_size: int = 64
    seed: int = 0
    val_fraction: float = 0.1
    num_workers: int = 0
    init: str | None = None  # fine-tune from this checkpoint
    vision_weights: str | None = None
    tactile_weights: str | None = None
    connectors: tuple[str, ...] | None = None
    max_batches_per_epoch: int | None = None  # for quick runs
    policy_overrides: tuple[tuple[str, object], ...] = ()
    lr: float | None = None  # the optimizer's peak learning rate, if not the policy config's (e.g. to fine-tune)
    frozen: tuple[str, ...] = ()  # parameter-name prefixes kept at their initial values, e.g. "obs_encoder.wrist"
    # Train on failed episodes too: right for DAgger rollouts, whose every action is the expert's label.
    train_on_failures: bool = False


def split_episodes(manifest: dict, val_fraction: float, seed: int,
                   train_on_failures: bool = False) -> tuple[list[int], list[int]]:
    """Training and held-out validation episodes. Validation is drawn per seed from the successful ones:
    none from fewer than five, at least one from five on. Failed episodes train only if asked."""
    successes = [e["episode_index"] for e in manifest["episodes"] if e["outcome"] == "success"]
    failures = [e["episode_index"] for e in manifest["episodes"] if e["outcome"] != "success"]
    order = np.random.default_rng(seed).permutation(successes).tolist()
    n_val = max(1, round(val_fraction * len(order))) if val_fraction > 0 and len(order) >= 5 else 0
    return sorted(order[n_val:] + (failures if train_on_failures else [])), sorted(order[:n_val])


def policy_stats(manifest: dict) -> dict:
    stats = manifest["stats"]
    return {name: {k: stats[name][k] for k in ("min", "max", "mean", "std")} for name in stats}


def resolve_policy_config(cfg: TrainConfig, manifest: dict) -> PolicyConfig:
    features = manifest["features"]
    overrides: dict = {"modalities": frozenset(cfg.modalities), **dict(cfg.policy_overrides)}
    if "vision" in cfg.modalities:
        h, w = features[WRIST]["shape"][:2]
        wanted = overrides.get("wrist_crop_shape", PolicyConfig.preset(cfg.preset).wrist_crop_shape)
        crop = tuple(min(c, s) for c, s in zip(wanted, (h, w), strict=True))
        overrides |= {"wrist_image_shape": (h, w), "wrist_crop_shape": crop}
    if "tactile" in cfg.modalities:
        overrides["tactile_image_shape"] = tuple(features[TACTILE[0]]["shape"][:2])
    if "state" in cfg.modalities:
        overrides["state_dim"] = len(manifest["stats"]["observation.state"]["mean"])
    return PolicyConfig.preset(cfg.preset, **overrides)


def image_features(config: PolicyConfig) -> list[str]:
    return ([WRIST] if config.uses("vision") else []) + (list(TACTILE) if config.uses("tactile") else [])


def _feature_shapes(dataset: WindowDataset) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) for k, v in dataset[0].items()}


class _Distributed:
    """torchrun's environment, or a single process."""

    def __init__(self) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def mean(self, value: float) -> float:
        if self.world == 1:
            return value
        t = torch.tensor([value], dtype=torch.float64)
        dist.all_reduce(t)
        return float(t) / self.world

    def in_sync(self, module: torch.nn.Module) -> bool:
        """True when every rank holds the same weights (compared by a float64 checksum)."""
        if self.world == 1:
            return True
        checksum = torch.stack([p.detach().double().sum() for p in module.parameters()]).sum().reshape(1)
        lo, hi = checksum.clone(), checksum.clone()
        dist.all_reduce(lo, op=dist.ReduceOp.MIN)
        dist.all_reduce(hi, op=dist.ReduceOp.MAX)
        return bool(lo == hi)


def run_exists(out: Path | str) -> bool:
    """Whether `out` holds a training run (started, if not necessarily past its first epoch)."""
    return (Path(out) / TRAIN_CONFIG).is_file()


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise TrainingError(f"{path}: missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise TrainingError(f"{path}: not readable JSON ({_one_line(err)})") from None
    if not isinstance(data, dict):
        raise TrainingError(f"{path}: expected a JSON object")
    return data


def _write_atomically(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _save_train_state(path: Path, optimizer, schedule, ema, history: list[dict], dataset: str) -> None:
    path.mkdir(parents=True)
    torch.save({"optimizer": optimizer.state_dict(), "schedule": schedule.state_dict(),
                "ema_step": ema.optimization_step}, path / "state.pt")
    save_file({f"ema.{i}": p.detach().contiguous() for i, p in enumerate(ema.shadow_params)}
              | {"torch_rng": torch.get_rng_state()}, str(path / "ema_rng.safetensors"))
    progress = {"epoch": history[-1]["epoch"], "step": history[-1]["step"], "history": history, "dataset": dataset}
    (path / "progress.json").write_text(json.dumps(progress))


def _load_train_state(path: Path, optimizer, schedule, ema) -> dict:
    """Restore the optimizer, schedule, EMA and RNG saved in `path`; its progress.json, checked."""
    progress = _read_json(path / "progress.json")
    if not (isinstance(progress.get("epoch"), int) and isinstance(progress.get("step"), int)
            and isinstance(progress.get("history"), list) and len(progress["history"]) == progress["epoch"]):
        raise TrainingError(f"{path / 'progress.json'}: expected epoch, step and the history of every epoch")
    state_file = path / "state.pt"
    if not state_file.is_file():
        raise TrainingError(f"{state_file}: missing")
    try:
        with warnings.catch_warnings():  # about the pickle protocol of a foreign file: the error says enough
            warnings.simplefilter("ignore")
            state = torch.load(state_file, weights_only=True)  # tensors and plain containers only
    except Exception as err:  # torch raises UnpicklingError, RuntimeError, EOFError... for a damaged file
        reason = ("it holds more than tensors and plain containers, so it was not unpickled"
                  if isinstance(err, pickle.UnpicklingError) else _one_line(err).split(". ")[0])
        raise TrainingError(f"{state_file}: not a weights-only torch file ({reason})") from None
    tensors = read_tensors(path / "ema_rng.safetensors")
    try:
        optimizer.load_state_dict(state["optimizer"])
        schedule.load_state_dict(state["schedule"])
        ema.optimization_step = int(state["ema_step"])
        for group in optimizer.param_groups:
            for p in group["params"]:
                for value in optimizer.state.get(p, {}).values():
                    if isinstance(value, torch.Tensor) and value.dim() and value.shape != p.shape:
                        raise ValueError(f"optimizer state of shape {tuple(value.shape)} for a parameter of "
                                         f"shape {tuple(p.shape)}")
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise TrainingError(f"{state_file}: does not fit this run ({_one_line(err)})") from None
    try:
        for i, p in enumerate(ema.shadow_params):
            p.data.copy_(tensors[f"ema.{i}"])
        torch.set_rng_state(tensors["torch_rng"])
    except (KeyError, TypeError, RuntimeError) as err:
        raise TrainingError(f"{path / 'ema_rng.safetensors'}: does not fit this run ({_one_line(err)})") from None
    return progress


def _resume(out: Path, cfg: TrainConfig, dataset: str, model, optimizer, schedule, ema) -> tuple[int, int, list]:
    """The committed epoch's state restored into the model, optimizer, schedule and EMA: (epoch, step, history)."""
    # Through the run's links (or, in a run of an older cdp-train, its directories) unless the save that
    # turned those directories into links was cut short.
    linked = all((out / name).is_symlink() for name in ("checkpoint", "train_state"))
    committed = out / CURRENT if (out / CURRENT).exists() and not linked else out
    checkpoint_config = committed / "checkpoint" / "config.json"
    try:
        saved_epoch = json.loads(checkpoint_config.read_text())["extra"]["epoch"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise TrainingError(f"{checkpoint_config}: no epoch to resume from ({_one_line(err)})") from None
    progress = _load_train_state(committed / "train_state", optimizer, schedule, ema)
    if progress["epoch"] != saved_epoch:  # only in a run of an older cdp-train, whose save was not one unit
        raise TrainingError(f"{out}: its checkpoint is of epoch {saved_epoch} but its training state of epoch "
                            f"{progress['epoch']} (a save was cut short); it cannot be resumed exactly: train again "
                            f"into another --out")
    if progress.get("dataset", dataset) != dataset:
        raise TrainingError(f"{cfg.dataset}: changed since {out} trained on it (its manifest.json differs); a "
                            f"resume needs the same dataset: train into another --out")
    load_weights(committed / "checkpoint", model)
    return progress["epoch"], progress["step"], progress["history"]


def _write_losses(history: list[dict], directory: Path) -> None:
    with (directory / "losses.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(history[0]))
        writer.writeheader()
        writer.writerows(history)
    _plot_losses(history, directory / "losses.png")


def _plot_losses(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    epochs = [h["epoch"] for h in history]
    ax.plot(epochs, [h["train_loss"] for h in history], marker="o", label="train")
    if any(h["val_loss"] is not None for h in history):
        ax.plot(epochs, [h["val_loss"] for h in history], marker="s", label="validation (EMA)")
    ax.set(xlabel="epoch", ylabel="denoising MSE", yscale="log", title="training loss")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _evaluate(model: DiffusionPolicy, loader, seed: int) -> float | None:
    if loader is None:
        return None
    model.eval()
    generator_state = torch.get_rng_state()
    torch.manual_seed(seed)  # the same noise draws every epoch, so validation curves compare
    total, n = 0.0, 0
    with torch.no_grad():
        for batch in loader:
            total += float(model.compute_loss(batch)) * len(batch["action"])
            n += len(batch["action"])
    torch.set_rng_state(generator_state)
    return total / max(n, 1)


class BatchEta:
    """Seconds left in a run at the pace of the batches this process has trained: a resumed run's
    earlier batches took no time here, so they do not count. After the first batch, the pace is
    measured from its end, so loading the data and the model does not count either."""

    def __init__(self, clock=time.perf_counter) -> None:
        self.clock = clock
        self.mark = clock()  # construction, then the end of the first batch seen
        self.done_at_mark: int | None = None

    def __call__(self, done: int, total: int) -> float:
        now = self.clock()
        if self.done_at_mark is None:  # the first batch: all there is to go by, start-up included
            seconds_left = (now - self.mark) * (total - done)
            self.mark, self.done_at_mark = now, done
            return seconds_left
        return (now - self.mark) / (done - self.done_at_mark) * (total - done)


def train(cfg: TrainConfig, progress=None) -> dict:
    """Train (or resume) a run; returns its summary. ``progress(done, total, message)`` reports batches."""
    ddp = _Distributed()
    out = Path(cfg.out)
    if run_exists(out):
        if _read_json(out / TRAIN_CONFIG) != _jsonable(cfg):
            raise TrainingError(f"{out / TRAIN_CONFIG}: the run was started with other settings; "
                                f"use another --out or the same options")
    elif out.is_dir() and any(not p.name.startswith(f".{TRAIN_CONFIG}") for p in out.iterdir()):
        raise TrainingError(f"{out}: not empty and holds no training run; choose a new or empty --out")
    manifest = read_manifest(cfg.dataset)
    dataset_digest = manifest_digest(manifest)
    train_eps, val_eps = split_episodes(manifest, cfg.val_fraction, cfg.seed, cfg.train_on_failures)
    if cfg.init:
        policy_config = read_checkpoint_config(cfg.init)
        if set(policy_config.modalities) != set(cfg.modalities):
            raise TrainingError(f"{cfg.init}: trained with modalities {sorted(policy_config.modalities)}, "
                                f"not {sorted(cfg.modalities)}")
    else:
        policy_config = resolve_policy_config(cfg, manifest)
    datasets = [WindowDataset(cfg.dataset, policy_config.n_obs_steps, policy_config.horizon,
                              connectors=cfg.connectors, outcomes=None, image_features=image_features(policy_config),
                              episodes=eps) if eps else None for eps in (train_eps, val_eps)]
    train_set, val_set = datasets
    if train_set is None:
        raise TrainingError(f"{cfg.dataset}: no episode to train on"
                            + ("" if cfg.train_on_failures else " (failed episodes train only with train_on_failures)"))
    if policy_config.tactile_pose_loss_weight > 0 and not train_set.has_plug_in_hand:
        raise TrainingError(f"{cfg.dataset}: tactile_pose_loss_weight needs the simulator's {PLUG_IN_HAND} "
                            f"ground truth, which these episodes do not record")
    features = _feature_shapes(train_set)

    torch.manual_seed(cfg.seed)
    if cfg.init:
        model = load_policy(cfg.init, features=features, use_ema=True)  # keeps the checkpoint's normalization
        model.train()
    else:
        model = DiffusionPolicy(policy_config, policy_stats(manifest))
        load_backbone_weights(model, vision_path=cfg.vision_weights, tactile_path=cfg.tactile_weights)
    freeze(model, cfg.frozen)
    batches_per_epoch = -(-len(train_set) // (cfg.batch_size * ddp.world))
    if cfg.max_batches_per_epoch:
        batches_per_epoch = min(batches_per_epoch, cfg.max_batches_per_epoch)
    total_steps = batches_per_epoch * cfg.epochs
    # Warm-up is at most a tenth of the run: the preset's 500 steps would swallow a short fine-tune.
    warmup = min(policy_config.lr_warmup_steps, max(total_steps // 10, 1))
    optimizer_config = dataclasses.replace(policy_config, lr_warmup_steps=warmup, lr=cfg.lr or policy_config.lr)
    optimizer = make_optimizer(model, optimizer_config)
    schedule = make_lr_schedule(optimizer, optimizer_config, total_steps)
    ema = make_ema(model)
    loss_of = _LossModule(model)
    if ddp.world > 1:  # gradients are averaged across ranks during backward
        loss_of = torch.nn.parallel.DistributedDataParallel(loss_of)

    start_epoch, step, history = 0, 0, []
    if (out / CURRENT).exists() or (out / "train_state").exists():
        start_epoch, step, history = _resume(out, cfg, dataset_digest, model, optimizer, schedule, ema)
        if ddp.main and (out / CURRENT).exists():  # what a kill after the last commit may have left undone
            _link_committed(out)
            _remove_uncommitted(out)
    elif ddp.main:
        out.mkdir(parents=True, exist_ok=True)
        _write_atomically(out / TRAIN_CONFIG, json.dumps(_jsonable(cfg), indent=2))
        _write_atomically(out / "policy_config.json", policy_config.to_json())

    eval_model = DiffusionPolicy(model.config, model.stats) if val_set is not None else None
    val_loader = torch.utils.data.DataLoader(val_set, batch_size=cfg.batch_size, num_workers=cfg.num_workers) \
        if val_set is not None else None
    started = time.perf_counter()
    in_sync = True
    for epoch in range(start_epoch, cfg.epochs):
        torch.manual_seed(cfg.seed * 1000 + epoch)  # crops and noise per epoch: resume gives the same run
        order = torch.Generator().manual_seed(cfg.seed * 1000 + epoch)
        sampler = torch.utils.data.distributed.DistributedSampler(
            train_set, ddp.world, ddp.rank, shuffle=True, seed=cfg.seed * 1000 + epoch) if ddp.world > 1 else None
        loader = torch.utils.data.DataLoader(train_set, batch_size=cfg.batch_size, shuffle=sampler is None,
                                             sampler=sampler, generator=order, num_workers=cfg.num_workers,
                                             drop_last=False)
        model.train()
        losses = []
        for i, batch in enumerate(loader):
            if i >= batches_per_epoch:
                break
            loss = loss_of(batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            schedule.step()
            ema.step(model.parameters())
            step += 1
            losses.append(float(loss.detach()))
            if progress and ddp.main:
                progress(epoch * batches_per_epoch + i + 1, total_steps, f"epoch {epoch + 1}/{cfg.epochs}")
        val_loss = None
        if eval_model is not None:
            eval_model.load_state_dict(model.state_dict())
            ema.copy_to(eval_model.parameters())
            val_loss = _evaluate(eval_model, val_loader, cfg.seed)
        in_sync = in_sync and ddp.in_sync(model)
        history.append({"epoch": epoch + 1, "step": step, "train_loss": ddp.mean(float(np.mean(losses))),
                        "val_loss": val_loss, "lr": schedule.get_last_lr()[0],
                        "wall_s": round(time.perf_counter() - started, 2)})
        if ddp.main:
            _commit_epoch(out, model, ema, optimizer, schedule, history, dataset_digest)
    summary = {"epochs": cfg.epochs, "steps": step, "train_episodes": len(train_eps), "val_episodes": len(val_eps),
               "windows": len(train_set), "final_train_loss": history[-1]["train_loss"] if history else None,
               "final_val_loss": history[-1]["val_loss"] if history else None, "ranks": ddp.world,
               "ranks_in_sync": in_sync, "policy_config_hash": policy_config.config_hash(),
               "modalities": policy_config.modality_label}
    if ddp.main:
        _write_atomically(out / "summary.json", json.dumps(summary, indent=2))
    if ddp.world > 1:
        dist.barrier()
    return summary


class _LossModule(torch.nn.Module):
    """The policy's training loss as a module's forward, which is what DistributedDataParallel wraps."""

    def __init__(self, policy: DiffusionPolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict) -> torch.Tensor:
        return self.policy.compute_loss(batch)


def _link_files(source: Path, target: Path) -> None:
    """`target` as a directory of hard links to `source`'s files (saved files are never changed in place)."""
    target.mkdir()
    for path in source.iterdir():
        try:
            os.link(path, target / path.name)
        except OSError:  # a file system without hard links
            shutil.copy2(path, target / path.name)


def _replace_with_link(path: Path, target: Path) -> None:
    """Make `path` a symbolic link to `target`, by a rename."""
    tmp = path.with_name(f".{path.name}.link")
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(target)
    os.replace(tmp, path)


def _commit_epoch(out: Path, model, ema, optimizer, schedule, history: list[dict], dataset: str) -> None:
    """Write everything of the epoch just trained into a new directory, then commit it by pointing
    ``current`` at it; the previous epoch's directory goes after the commit."""
    epoch, step, val_loss = history[-1]["epoch"], history[-1]["step"], history[-1]["val_loss"]
    new = out / EPOCHS / f"epoch-{epoch:04d}"
    if new.exists():
        shutil.rmtree(new)  # a save cut short before its commit
    new.mkdir(parents=True)
    save_checkpoint(new / "checkpoint", model, ema, extra={"epoch": epoch, "step": step, "val_loss": val_loss})
    val_losses = [h["val_loss"] for h in history if h["val_loss"] is not None]
    if val_losses and val_loss == min(val_losses):
        _link_files(new / "checkpoint", new / BEST_CHECKPOINT)
    elif (out / BEST_CHECKPOINT).is_dir():
        _link_files(out / BEST_CHECKPOINT, new / BEST_CHECKPOINT)
    _save_train_state(new / "train_state", optimizer, schedule, ema, history, dataset)
    _write_losses(history, new)
    _replace_with_link(out / CURRENT, new.relative_to(out))
    _link_committed(out)
    _remove_uncommitted(out)


def _link_committed(out: Path) -> None:
    """The run's checkpoint, best_checkpoint, train_state and losses as links through ``current``. In a run
    of an older cdp-train they are directories and files: a directory is moved aside, then removed."""
    for name in COMMITTED:
        path, aside = out / name, out / f".{name}.replaced"
        if (out / CURRENT / name).exists() and not path.is_symlink():
            if path.is_dir():
                if aside.exists():
                    shutil.rmtree(aside)
                os.replace(path, aside)
            _replace_with_link(path, Path(CURRENT) / name)
        if aside.exists():
            shutil.rmtree(aside)


def _remove_uncommitted(out: Path) -> None:
    """The epoch directories other than the committed one: the last epoch's, or a save cut short."""
    committed = (out / CURRENT).resolve()
    for stale in (out / EPOCHS).glob("epoch-*"):
        if stale.resolve() != committed:
            shutil.rmtree(stale)


def _jsonable(cfg: TrainConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def freeze(model: torch.nn.Module, prefixes: tuple[str, ...]) -> None:
    """Exclude the parameters named by `prefixes` from training; a prefix that names none is an error."""
    for prefix in prefixes:
        matched = [p for name, p in model.named_parameters() if name == prefix or name.startswith(prefix + ".")]
        if not matched:
            raise TrainingError(f"cannot freeze {prefix!r}: no parameter of the policy is named so")
        for parameter in matched:
            parameter.requires_grad_(False)
