"""Training a diffusion policy on a shard dataset: epochs of AdamW + EMA, validation on held-out
episodes, a checkpoint per epoch, exact resume, and data-parallel ranks through ``torchrun``.

A run directory holds ``train_config.json`` (the resolved settings), ``policy_config.json``,
``losses.csv`` / ``losses.png``, ``checkpoint/`` (the latest policy, loadable by the runner),
``best_checkpoint/`` (the epoch of lowest validation loss, when there is a validation split) and
``train_state/`` (optimizer, LR schedule, EMA, RNG, epoch) for ``--resume``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import load_file, save_file

from cdp_data.dataset import WindowDataset
from cdp_data.shards import PLUG_IN_HAND, TACTILE, WRIST, load_manifest
from cdp_train.checkpoint import load_backbone_weights, load_policy, read_checkpoint_config, save_checkpoint
from cdp_train.configuration import PolicyConfig
from cdp_train.modeling import DiffusionPolicy, make_ema, make_lr_schedule, make_optimizer

BEST_CHECKPOINT = "best_checkpoint"  # the epoch with the lowest validation loss (EMA weights), beside the last


class TrainingError(ValueError):
    """A training run cannot start or continue; ``str`` names the file and the problem."""


@dataclass(frozen=True)
class TrainConfig:
    dataset: str
    out: str
    modalities: tuple[str, ...] = ("vision", "force", "tactile")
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


def _save_train_state(path: Path, epoch: int, step: int, optimizer, schedule, ema, history: list[dict]) -> None:
    path.mkdir(parents=True, exist_ok=True)
    tmp = path / "state.pt.tmp"
    torch.save({"optimizer": optimizer.state_dict(), "schedule": schedule.state_dict(),
                "ema_step": ema.optimization_step}, tmp)
    os.replace(tmp, path / "state.pt")
    save_file({f"ema.{i}": p.detach().contiguous() for i, p in enumerate(ema.shadow_params)}
              | {"torch_rng": torch.get_rng_state()}, str(path / "ema_rng.safetensors"))
    (path / "progress.json").write_text(json.dumps({"epoch": epoch, "step": step, "history": history}))


def _load_train_state(path: Path, optimizer, schedule, ema) -> tuple[int, int, list[dict]]:
    try:
        state = torch.load(path / "state.pt", weights_only=True)  # tensors and plain containers only
        tensors = load_file(str(path / "ema_rng.safetensors"))
        progress = json.loads((path / "progress.json").read_text())
    except (OSError, RuntimeError, json.JSONDecodeError) as err:
        raise TrainingError(f"{path}: cannot resume ({err})") from None
    optimizer.load_state_dict(state["optimizer"])
    schedule.load_state_dict(state["schedule"])
    ema.optimization_step = int(state["ema_step"])
    for i, p in enumerate(ema.shadow_params):
        p.data.copy_(tensors[f"ema.{i}"])
    torch.set_rng_state(tensors["torch_rng"])
    return progress["epoch"], progress["step"], progress["history"]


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
    manifest = load_manifest(Path(cfg.dataset))
    if manifest is None:
        raise TrainingError(f"{cfg.dataset}: no manifest.json (make the dataset with cdp-segment)")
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
    state_dir = out / "train_state"
    if (state_dir / "progress.json").is_file():
        saved = json.loads((out / "train_config.json").read_text())
        if saved != _jsonable(cfg):
            raise TrainingError(f"{out / 'train_config.json'}: the run was started with other settings; "
                                f"use another --out or the same options")
        model.load_state_dict(load_file(str(out / "checkpoint" / "model.safetensors")))
        start_epoch, step, history = _load_train_state(state_dir, optimizer, schedule, ema)
    elif ddp.main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "train_config.json").write_text(json.dumps(_jsonable(cfg), indent=2))
        (out / "policy_config.json").write_text(policy_config.to_json())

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
            _write_epoch(out, model, ema, epoch + 1, step, optimizer, schedule, history)
    summary = {"epochs": cfg.epochs, "steps": step, "train_episodes": len(train_eps), "val_episodes": len(val_eps),
               "windows": len(train_set), "final_train_loss": history[-1]["train_loss"] if history else None,
               "final_val_loss": history[-1]["val_loss"] if history else None, "ranks": ddp.world,
               "ranks_in_sync": in_sync, "policy_config_hash": policy_config.config_hash(),
               "modalities": policy_config.modality_label}
    if ddp.main:
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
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


def _replace_checkpoint(checkpoint: Path, model, ema, extra: dict) -> None:
    """Write a checkpoint directory beside the old one, then swap: a crash leaves one of them whole."""
    tmp, old = checkpoint.with_name(f".{checkpoint.name}.tmp"), checkpoint.with_name(f".{checkpoint.name}.old")
    save_checkpoint(tmp, model, ema, extra=extra)
    if checkpoint.exists():
        os.replace(checkpoint, old)
    os.replace(tmp, checkpoint)
    if old.exists():
        shutil.rmtree(old)


def _write_epoch(out: Path, model, ema, epoch: int, step: int, optimizer, schedule, history: list[dict]) -> None:
    extra = {"epoch": epoch, "step": step, "val_loss": history[-1]["val_loss"]}
    _replace_checkpoint(out / "checkpoint", model, ema, extra)
    val_losses = [h["val_loss"] for h in history if h["val_loss"] is not None]
    if val_losses and history[-1]["val_loss"] == min(val_losses):
        _replace_checkpoint(out / BEST_CHECKPOINT, model, ema, extra)
    _save_train_state(out / "train_state", epoch, step, optimizer, schedule, ema, history)
    with (out / "losses.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(history[0]))
        writer.writeheader()
        writer.writerows(history)
    _plot_losses(history, out / "losses.png")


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
