"""The ContactDP diffusion policy: observation encoders, FiLM-conditioned 1-D U-Net, DDPM/DDIM schedulers.

Reads only `PolicyConfig`. Batch keys follow LeRobot (`observation.images.wrist`, `observation.wrench`,
`action`, ...; see `PolicyConfig.input_features`); keys of modalities that are off are never read.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from diffusers.optimization import get_cosine_schedule_with_warmup
from diffusers.training_utils import EMAModel
from torch import Tensor, nn
from torchvision.models.resnet import BasicBlock, ResNet
from torchvision.models.vision_transformer import VisionTransformer

from cdp_train.batch_invariance import samples_apart
from cdp_train.configuration import WRENCH_DIM, PolicyConfig

Batch = Mapping[str, Tensor]
PLUG_IN_HAND = "privileged.plug_in_hand"  # cdp_data.shards.PLUG_IN_HAND: the plug tip in the gripper (m), sim truth
PLUG_POSE_DIM = 3
Stats = Mapping[str, Mapping[str, Any]]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class NormalizationStatsError(ValueError):
    """The normalisation stats lack a key/field the config needs, or have the wrong length."""


class BatchError(KeyError):
    """A batch lacks a key the config's modalities need, or a tensor has the wrong shape."""

    def __str__(self) -> str:
        return str(self.args[0])


def _require(batch: Batch, key: str, shape: tuple[int, ...]) -> Tensor:
    if key not in batch:
        raise BatchError(f"batch has no {key!r} (needed by the config's modalities); keys: {sorted(batch)}")
    x = batch[key]
    if tuple(x.shape[1:]) != shape:
        raise BatchError(f"{key!r} has per-sample shape {tuple(x.shape[1:])}, expected {shape}")
    return x


# ---- normalisation -------------------------------------------------------------------------------------------


class Normalizer(nn.Module):
    """Affine normalisation per feature from dataset stats, kept as buffers so checkpoints carry it.

    Actions are min-max scaled to [-1, 1] (the DDIM sampler clips predictions to that range); wrench and
    state use mean/std or min-max as configured.
    """

    def __init__(self, config: PolicyConfig, stats: Stats) -> None:
        super().__init__()
        modes = {"action": ("min_max", config.action_dim)}
        if config.uses("force"):
            modes["observation.wrench"] = (config.wrench_normalization, WRENCH_DIM)
        if config.uses("state"):
            modes["observation.state"] = (config.state_normalization, config.state_dim)
        for key, (mode, dim) in modes.items():
            scale, offset = self._affine(key, mode, dim, stats)
            self.register_buffer(self._name(key, "scale"), scale)
            self.register_buffer(self._name(key, "offset"), offset)

    @staticmethod
    def _name(key: str, what: str) -> str:
        return f"{key.replace('.', '_')}_{what}"

    @staticmethod
    def _affine(key: str, mode: str, dim: int, stats: Stats) -> tuple[Tensor, Tensor]:
        """(scale, offset) with normalised = (x - offset) / scale."""
        names = ("min", "max") if mode == "min_max" else ("mean", "std")
        if key not in stats or any(n not in stats[key] for n in names):
            raise NormalizationStatsError(f"stats need {key!r} with fields {names} ({mode} normalisation)")
        a, b = (torch.as_tensor(stats[key][n], dtype=torch.float32).reshape(-1) for n in names)
        if a.numel() != dim or b.numel() != dim:
            raise NormalizationStatsError(f"stats[{key!r}] have {a.numel()}/{b.numel()} values, expected {dim}")
        if mode == "min_max":
            # A constant dimension (range 0) maps to -1 and back to its value.
            return ((b - a) / 2).clamp_min(1e-12), (a + b) / 2
        return b.clamp_min(1e-6), a

    def normalize(self, key: str, x: Tensor) -> Tensor:
        return (x - getattr(self, self._name(key, "offset"))) / getattr(self, self._name(key, "scale"))

    def unnormalize(self, key: str, x: Tensor) -> Tensor:
        return x * getattr(self, self._name(key, "scale")) + getattr(self, self._name(key, "offset"))


# ---- observation encoders ----------------------------------------------------------------------------------


def crop_images(images: Tensor, crop_hw: tuple[int, int], random: bool) -> Tensor:
    """Centre crop, or an independent uniformly random crop per image. images: (N, C, H, W)."""
    n, _, h, w = images.shape
    ch, cw = crop_hw
    if (ch, cw) == (h, w):
        return images
    if not random:
        top, left = (h - ch) // 2, (w - cw) // 2
        return images[:, :, top:top + ch, left:left + cw]
    top = torch.randint(0, h - ch + 1, (n, 1, 1), device=images.device)
    left = torch.randint(0, w - cw + 1, (n, 1, 1), device=images.device)
    rows = top + torch.arange(ch, device=images.device).view(1, ch, 1)
    cols = left + torch.arange(cw, device=images.device).view(1, 1, cw)
    batch = torch.arange(n, device=images.device).view(n, 1, 1)
    return images.permute(0, 2, 3, 1)[batch, rows, cols].permute(0, 3, 1, 2)


class WristImageEncoder(nn.Module):
    """Wrist RGB in [0, 1] -> crop -> resize to the ViT input -> ImageNet normalisation -> ViT class token."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.crop_hw = config.wrist_crop_shape
        self.size = config.vit_image_size
        self.vit = VisionTransformer(
            image_size=config.vit_image_size, patch_size=config.vit_patch_size, num_layers=config.vit_num_layers,
            num_heads=config.vit_num_heads, hidden_dim=config.vit_hidden_dim, mlp_dim=config.vit_mlp_dim,
        )
        self.vit.heads = nn.Identity()
        self.out_dim = config.vit_hidden_dim
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor, augment: bool) -> Tensor:
        x = crop_images(images, self.crop_hw, random=augment)
        if x.shape[-2:] != (self.size, self.size):
            x = F.interpolate(x, size=(self.size, self.size), mode="bilinear", align_corners=False, antialias=True)
        return self.vit((x - self.mean) / self.std)


class ResNet18GN(ResNet):
    """torchvision's ResNet-18 with GroupNorm and a chosen stage width (64 = torchvision's resnet18).

    torchvision hard-codes widths 64/128/256/512 in `ResNet.__init__` and `BasicBlock` rejects
    `width_per_group != 64`, so a narrow ResNet-18 cannot be had from its constructor. This subclass
    re-does only the constructor and builds every stage with torchvision's own `_make_layer` and
    `BasicBlock`; forward, blocks and parameter names are torchvision's (a width-64 instance takes a
    torchvision resnet18 state dict, minus BatchNorm running stats and `fc`). The classifier is dropped.
    """

    def __init__(self, width: int = 64, group_channels: int = 16) -> None:
        nn.Module.__init__(self)

        def group_norm(channels: int) -> nn.GroupNorm:
            return nn.GroupNorm(channels // group_channels, channels)

        self._norm_layer = group_norm
        self.inplanes, self.dilation, self.groups, self.base_width = width, 1, 1, 64
        self.conv1 = nn.Conv2d(3, width, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = group_norm(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._make_layer(BasicBlock, width, 2)
        self.layer2 = self._make_layer(BasicBlock, 2 * width, 2, stride=2)
        self.layer3 = self._make_layer(BasicBlock, 4 * width, 2, stride=2)
        self.layer4 = self._make_layer(BasicBlock, 8 * width, 2, stride=2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Identity()
        self.out_dim = 8 * width
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")


class TactileEncoder(nn.Module):
    """Per finger: tactile frame minus the episode's first frame -> ResNet-18-GN, shared or per finger."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.fingers = config.tactile_fingers
        self.shared = config.tactile_shared

        def make() -> ResNet18GN:
            return ResNet18GN(config.tactile_width, config.tactile_group_channels)

        self.backbones = nn.ModuleDict({"shared": make()} if self.shared else {f: make() for f in self.fingers})
        self.out_dim = len(self.fingers) * 8 * config.tactile_width

    def forward(self, frames: Sequence[Tensor]) -> Tensor:
        """frames: per finger, (N, 3, h, w) differences. Returns (N, fingers * features)."""
        # Channels-last: oneDNN's CPU convolutions take it without reordering (measured in docs/throughput.md).
        if self.shared:
            n = frames[0].shape[0]
            feats = self.backbones["shared"](torch.cat(list(frames)).contiguous(memory_format=torch.channels_last))
            return feats.view(len(frames), n, -1).transpose(0, 1).reshape(n, -1)
        return torch.cat([self.backbones[f](x.contiguous(memory_format=torch.channels_last))
                          for f, x in zip(self.fingers, frames, strict=True)], dim=-1)


def mlp(in_dim: int, dims: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, d in enumerate(dims):
        layers.append(nn.Linear(in_dim if i == 0 else dims[i - 1], d))
        if i < len(dims) - 1:
            layers.append(nn.Mish())
    return nn.Sequential(*layers)


def _jitter(x: Tensor, std: float, augment: bool) -> Tensor:
    return x + std * torch.randn_like(x) if augment and std > 0 else x


class ObservationEncoder(nn.Module):
    """All enabled modalities -> one global conditioning vector (B, out_dim). Wrench/state come normalised."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.k = config.image_obs_steps
        self.out_dim = 0
        self.wrist = self.tactile = self.force = self.state = None
        if config.uses("vision"):
            self.wrist = WristImageEncoder(config)
            self.out_dim += self.k * self.wrist.out_dim
        if config.uses("tactile"):
            self.tactile = TactileEncoder(config)
            self.out_dim += self.k * self.tactile.out_dim
        if config.uses("force"):
            self.force = mlp(config.n_obs_steps * WRENCH_DIM, config.force_mlp_dims)
            self.out_dim += config.force_mlp_dims[-1]
        if config.uses("state"):
            self.state = mlp(config.n_obs_steps * config.state_dim, config.state_mlp_dims)
            self.out_dim += config.state_mlp_dims[-1]

    def forward(self, batch: Batch, augment: bool = False) -> Tensor:
        feats, _ = self.modality_features(batch, augment)
        return torch.cat(list(feats.values()), dim=-1)

    def modality_features(self, batch: Batch, augment: bool = False) -> tuple[dict[str, Tensor], Tensor | None]:
        """Each enabled modality's features (B, D_m), in the order `forward` joins them, and which samples kept
        their tactile input under tactile dropout (B,), or None where nothing was dropped."""
        cfg, k = self.config, self.k
        feats: dict[str, Tensor] = {}
        tactile_kept = None
        feature_shapes = cfg.input_features()
        if self.wrist is not None:
            key = "observation.images.wrist"
            images = _require(batch, key, feature_shapes[key])[:, -k:]
            b = images.shape[0]
            feats["vision"] = self.wrist(images.flatten(0, 1), augment).reshape(b, -1)
        if self.tactile is not None:
            diffs = []
            for finger in cfg.tactile_fingers:
                key = f"observation.images.tactile_{finger}"
                frames = _require(batch, key, feature_shapes[key])[:, -k:]
                ref = _require(batch, f"{key}_reference", feature_shapes[f"{key}_reference"])
                diffs.append(_jitter((frames - ref.unsqueeze(1)).flatten(0, 1), cfg.tactile_augment_std, augment))
            b = diffs[0].shape[0] // k
            if augment and cfg.tactile_dropout > 0:
                tactile_kept = torch.rand(b, device=diffs[0].device) >= cfg.tactile_dropout
                kept = tactile_kept.to(diffs[0].dtype).repeat_interleave(k).view(-1, 1, 1, 1)  # frames go together
                diffs = [d * kept for d in diffs]
            feats["tactile"] = self.tactile(diffs).reshape(b, -1)
        if self.force is not None:
            key = "observation.wrench"
            wrench = _require(batch, key, feature_shapes[key])
            feats["force"] = self.force(_jitter(wrench.flatten(1), cfg.wrench_augment_std, augment))
        if self.state is not None:
            key = "observation.state"
            feats["state"] = self.state(_require(batch, key, feature_shapes[key]).flatten(1))
        return feats, tactile_kept


# ---- denoiser: conditional 1-D U-Net (after Chi et al.'s ConditionalUnet1D) -------------------------------


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        half = dim // 2
        self.register_buffer("freqs", torch.exp(-math.log(10000) * torch.arange(half) / (half - 1)), persistent=False)

    def forward(self, t: Tensor) -> Tensor:
        arg = t.float()[:, None] * self.freqs.float()[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1).to(self.freqs.dtype)


class Conv1d(nn.Conv1d):
    """`nn.Conv1d` that runs as im2col + one GEMM for small batches without autograd (acting, not training).

    At batch 1 PyTorch routes 1-D convs to its native im2col conv rather than oneDNN; on 2 CPU cores that
    costs 270 us for 256 channels x 4 steps (kernel 5) against 59 us for the same product as `F.linear`,
    most of the U-Net's time per chunk. Same parameters and state dict as `nn.Conv1d`.
    """

    def forward(self, x: Tensor) -> Tensor:
        if torch.is_grad_enabled() or x.shape[0] > 4 or self.groups != 1 or self.dilation != (1,) or isinstance(
                self.padding, str) or self.padding_mode != "zeros":
            return super().forward(x)
        (k,), (stride,), (pad,) = self.kernel_size, self.stride, self.padding
        cols = F.pad(x, (pad, pad)).unfold(2, k, stride)  # (B, C, T_out, k)
        cols = cols.permute(0, 2, 1, 3).reshape(x.shape[0], cols.shape[2], -1)
        return F.linear(cols, self.weight.reshape(self.out_channels, -1), self.bias).transpose(1, 2)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(Conv1d(in_ch, out_ch, kernel_size, padding=kernel_size // 2),
                         nn.GroupNorm(n_groups, out_ch), nn.Mish())


class FiLMResidualBlock1D(nn.Module):
    """Two conv blocks; the condition sets a per-channel scale and bias (FiLM) between them."""

    def __init__(self, in_ch: int, out_ch: int, cond_dim: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(in_ch, out_ch, kernel_size, n_groups)
        self.block2 = Conv1dBlock(out_ch, out_ch, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_ch))
        self.residual = Conv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.block1(x) * scale + bias
        return self.block2(h) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Denoiser over an action sequence (B, T, A), FiLM-conditioned on diffusion step and a global vector."""

    def __init__(self, action_dim: int, global_cond_dim: int, down_dims: Sequence[int], kernel_size: int = 5,
                 n_groups: int = 8, step_embed_dim: int = 256) -> None:
        super().__init__()
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(step_embed_dim), nn.Linear(step_embed_dim, 4 * step_embed_dim), nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        cond_dim = step_embed_dim + global_cond_dim

        def res(i: int, o: int) -> FiLMResidualBlock1D:
            return FiLMResidualBlock1D(i, o, cond_dim, kernel_size, n_groups)

        dims = [action_dim, *down_dims]
        levels = list(zip(dims[:-1], dims[1:], strict=True))
        self.down = nn.ModuleList()
        for i, (d_in, d_out) in enumerate(levels):
            last = i == len(levels) - 1
            resample = nn.Identity() if last else Conv1d(d_out, d_out, 3, stride=2, padding=1)
            self.down.append(nn.ModuleList([res(d_in, d_out), res(d_out, d_out), resample]))
        self.mid = nn.ModuleList([res(down_dims[-1], down_dims[-1]), res(down_dims[-1], down_dims[-1])])
        self.up = nn.ModuleList()
        for d_in, d_out in reversed(levels[1:]):
            upsample = nn.ConvTranspose1d(d_in, d_in, 4, stride=2, padding=1)
            self.up.append(nn.ModuleList([res(2 * d_out, d_in), res(d_in, d_in), upsample]))
        self.head = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
                                  Conv1d(down_dims[0], action_dim, 1))

    def forward(self, sample: Tensor, timestep: Tensor | int, global_cond: Tensor) -> Tensor:
        x = sample.transpose(1, 2)
        t = torch.as_tensor(timestep, device=sample.device).expand(sample.shape[0])
        cond = torch.cat([self.step_encoder(t), global_cond], dim=-1)
        skips = []
        for block1, block2, downsample in self.down:
            x = block2(block1(x, cond), cond)
            skips.append(x)
            x = downsample(x)
        for block in self.mid:
            x = block(x, cond)
        # As in Chi et al., the finest level's skip is not concatenated back (the head follows directly).
        for block1, block2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(block2(block1(x, cond), cond))
        return self.head(x).transpose(1, 2)


# ---- schedulers, EMA, optimizer -------------------------------------------------------------------------


def _scheduler_kwargs(config: PolicyConfig) -> dict[str, Any]:
    return dict(num_train_timesteps=config.num_train_timesteps, beta_schedule=config.beta_schedule,
                beta_start=config.beta_start, beta_end=config.beta_end, clip_sample=config.clip_sample,
                clip_sample_range=config.clip_sample_range, prediction_type=config.prediction_type)


def make_noise_scheduler(config: PolicyConfig) -> DDPMScheduler:
    """Training-time forward process (adds noise at a random step)."""
    return DDPMScheduler(**_scheduler_kwargs(config))


def make_sampler(config: PolicyConfig) -> DDIMScheduler:
    """Inference-time DDIM sampler with its timesteps set (e.g. 99, 49 for 2 'trailing' steps of 100)."""
    sampler = DDIMScheduler(**_scheduler_kwargs(config), timestep_spacing=config.timestep_spacing,
                            set_alpha_to_one=True, steps_offset=0)
    sampler.set_timesteps(config.num_inference_steps)
    return sampler


class LerpEMA(EMAModel):
    """diffusers' EMAModel, its update one in-place lerp over all shadow tensors: shadow += (1 - decay) *
    (param - shadow), the same average; EMAModel's loop allocates two temporaries per parameter."""

    @torch.no_grad()
    def step(self, parameters: Iterable[nn.Parameter]) -> None:
        parameters = list(parameters)
        self.optimization_step += 1
        self.cur_decay_value = self.get_decay(self.optimization_step)
        trained = [(s, p) for s, p in zip(self.shadow_params, parameters, strict=True) if p.requires_grad]
        if trained:
            shadows, params = zip(*trained, strict=True)
            torch._foreach_lerp_(list(shadows), list(params), 1 - self.cur_decay_value)
        for s, p in zip(self.shadow_params, parameters, strict=True):
            if not p.requires_grad:
                s.copy_(p)


def make_ema(policy: DiffusionPolicy) -> LerpEMA:
    cfg = policy.config
    return LerpEMA(policy.parameters(), decay=cfg.ema_max_decay, use_ema_warmup=True, inv_gamma=cfg.ema_inv_gamma,
                   power=cfg.ema_power, update_after_step=cfg.ema_update_after_step)


def make_optimizer(policy: nn.Module, config: PolicyConfig) -> torch.optim.AdamW:
    """AdamW, fused: one C++ call a step updates every parameter (on a CPU, PyTorch's default loops in Python)."""
    return torch.optim.AdamW(policy.parameters(), lr=config.lr, betas=config.adam_betas, eps=config.adam_eps,
                             weight_decay=config.weight_decay, fused=True)


def make_lr_schedule(optimizer: torch.optim.Optimizer, config: PolicyConfig,
                     total_steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up over `lr_warmup_steps`, then cosine decay to 0 at `total_steps`."""
    return get_cosine_schedule_with_warmup(optimizer, config.lr_warmup_steps, total_steps)


# ---- the policy ----------------------------------------------------------------------------------------


def _jsonable_stats(stats: Stats) -> dict[str, dict[str, list[float]]]:
    return {k: {n: torch.as_tensor(v, dtype=torch.float32).reshape(-1).tolist() for n, v in d.items()}
            for k, d in stats.items()}


class DiffusionPolicy(nn.Module):
    """Observation encoders + conditional U-Net; `compute_loss` for training, `predict_action_chunk` to act."""

    def __init__(self, config: PolicyConfig, stats: Stats) -> None:
        super().__init__()
        self.config = config
        needed = {"action"} | ({"observation.wrench"} if config.uses("force") else set()) | (
            {"observation.state"} if config.uses("state") else set())
        self.stats = _jsonable_stats({k: v for k, v in stats.items() if k in needed})
        self.normalizer = Normalizer(config, stats)
        self.obs_encoder = ObservationEncoder(config)
        self.unet = ConditionalUnet1D(config.action_dim, self.obs_encoder.out_dim, config.unet_down_dims,
                                      config.unet_kernel_size, config.unet_n_groups, config.diffusion_step_embed_dim)
        if config.tactile_pose_loss_weight > 0:
            self.tactile_pose_head = nn.Linear(self.obs_encoder.k * self.obs_encoder.tactile.out_dim, PLUG_POSE_DIM)
        self.noise_scheduler = make_noise_scheduler(config)
        self.sampler = make_sampler(config)
        self._inference = _InferenceSetup()

    def sample_with(self, inference_steps: int) -> None:
        """Sample with `inference_steps` DDIM steps from now on; the config says so, so the rollouts recorded with
        it carry the change (PolicyConfigError outside 1..num_train_timesteps)."""
        self.config = replace(self.config, num_inference_steps=inference_steps)
        self.sampler = make_sampler(self.config)

    def _normalized_inputs(self, batch: Batch) -> dict[str, Tensor]:
        """The batch with wrench and state normalised; other keys as they are."""
        normalized = dict(batch)
        for key in ("observation.wrench", "observation.state"):
            if key in batch and key in self.stats:
                normalized[key] = self.normalizer.normalize(key, batch[key])
        return normalized

    def encode_observations(self, batch: Batch, augment: bool = False) -> Tensor:
        """Global condition (B, D) for the U-Net."""
        return self.obs_encoder(self._normalized_inputs(batch), augment)

    def compute_loss(self, batch: Batch) -> Tensor:
        """Denoising MSE at a random diffusion step (on the noise or the clean actions, as configured), over the
        steps that ``action_is_pad`` does not mark as padding where the batch has it; in train mode with random
        crops, plus the weighted tactile pose loss where configured."""
        cfg = self.config
        actions = _require(batch, "action", (cfg.horizon, cfg.action_dim))
        target = self.normalizer.normalize("action", actions)
        feats, tactile_kept = self.obs_encoder.modality_features(self._normalized_inputs(batch), augment=self.training)
        cond = torch.cat(list(feats.values()), dim=-1)
        noise = torch.randn_like(target)
        t = torch.randint(0, cfg.num_train_timesteps, (target.shape[0],), device=target.device)
        noisy = self.noise_scheduler.add_noise(target, noise, t)
        squared = F.mse_loss(self.unet(noisy, t, cond), noise if cfg.prediction_type == "epsilon" else target,
                             reduction="none")
        if "action_is_pad" in batch:
            # A padded step repeats an episode's first or last action, never taken there. LeRobot zeroes such
            # steps; the mean over the real ones keeps the loss the MSE it is on a batch without padding.
            real = ~_require(batch, "action_is_pad", (cfg.horizon,)).unsqueeze(-1)
            loss = (squared * real).sum() / (real.sum() * cfg.action_dim).clamp_min(1)
        else:
            loss = squared.mean()
        if cfg.tactile_pose_loss_weight > 0 and self.training:
            loss = loss + cfg.tactile_pose_loss_weight * self.tactile_pose_loss(batch, feats["tactile"], tactile_kept)
        return loss

    def tactile_pose_loss(self, batch: Batch, tactile_feats: Tensor, tactile_kept: Tensor | None) -> Tensor:
        """MSE (mm²) of the head's estimate of the plug tip's in-hand motion since the first frame, over the
        samples that kept their tactile input and have the simulator's ground truth."""
        pose = _require(batch, PLUG_IN_HAND, (self.config.n_obs_steps, PLUG_POSE_DIM))[:, -1]
        reference = _require(batch, f"{PLUG_IN_HAND}_reference", (PLUG_POSE_DIM,))
        moved_mm = (pose - reference) * 1e3
        valid = torch.isfinite(moved_mm).all(dim=1)
        if tactile_kept is not None:
            valid &= tactile_kept
        estimate = self.tactile_pose_head(tactile_feats)
        if not valid.any():  # still a graph through the head, so that DDP sees its gradients
            return estimate.sum() * 0.0
        return F.mse_loss(estimate[valid], moved_mm[valid])

    def denoise(self, global_cond: Tensor, noise: Tensor, unet: Callable[..., Tensor] | None = None) -> Tensor:
        """DDIM from `noise` (B, H, A) to normalised actions, the condition encoded once for all steps."""
        unet = self.unet if unet is None else unet
        x = noise
        for t in self.sampler.timesteps:
            x = self.sampler.step(unet(x, t, global_cond), int(t), x).prev_sample
        return x

    def prepare_inference(self, example_obs: Batch | None = None, *, bf16: bool = False,
                          compile: bool = False) -> float:
        """Choose how `predict_action_chunk` runs; returns the seconds spent compiling (0 in eager).

        bf16: networks under bfloat16 autocast. compile: encoders and U-Net compiled by inductor with the
        weights frozen in as constants, for the batch size and shapes of `example_obs`; this is what pays at
        batch 1 on a CPU, whose 1-D convs and GEMMs stream ~26 MB of U-Net weights per evaluation. Frozen
        graphs keep the weights they were compiled with: call this after the final (e.g. EMA) weights are in,
        and again (compile=False resets to eager) after changing them.
        """
        self._inference = _InferenceSetup(bf16=bf16)
        if not compile:
            return 0.0
        if example_obs is None:
            raise ValueError("compile=True needs example_obs (shapes to compile for)")
        import torch._inductor.config as inductor_config

        self.eval()
        setup = _InferenceSetup(bf16, torch.compile(self.obs_encoder, dynamic=False),
                                torch.compile(self.unet, dynamic=False))
        start = time.perf_counter()
        try:
            with inductor_config.patch(freezing=True):
                self._inference = setup
                self.predict_action_chunk(example_obs)
        except Exception:
            self._inference = _InferenceSetup(bf16=bf16)
            raise
        return time.perf_counter() - start

    @torch.inference_mode()
    def predict_action_chunk(self, obs: Batch,
                             generator: torch.Generator | Sequence[torch.Generator] | None = None) -> Tensor:
        """(B, horizon, action_dim) actions in dataset units (m): centre-cropped images, no autograd,
        observations encoded once for all DDIM steps; precision/compilation as set by `prepare_inference`.

        `generator` draws the noise of the whole batch, or is a sequence of one generator per sample: then each
        sample's chunk is bit for bit the one it gets in a batch of its own with its generator, the modules whose
        rounding depends on the batch running per sample (`cdp_train.batch_invariance`; eager only)."""
        cfg, setup = self.config, self._inference
        device = self.normalizer.action_scale.device
        generators = list(generator) if isinstance(generator, Sequence) else None
        batch = next(iter(obs.values())).shape[0]
        if generators is not None and len(generators) != batch:
            raise ValueError(f"{len(generators)} generators for a batch of {batch}: give one per sample")
        samples = 1 if generators is None else batch
        if samples > 1 and (setup.encoder is not None or setup.unet is not None):
            raise ValueError("one generator per sample needs eager inference: prepare_inference(compile=False)")
        shape = (cfg.horizon, cfg.action_dim)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=setup.bf16), samples_apart(self, samples):
            encoder = self.obs_encoder if setup.encoder is None else setup.encoder
            cond = encoder(self._normalized_inputs(obs), False)
            if generators is None:
                noise = torch.randn((cond.shape[0], *shape), generator=generator, device=device)
            else:
                noise = torch.cat([torch.randn((1, *shape), generator=g, device=device) for g in generators])
            x = self.denoise(cond, noise, setup.unet)
        return self.normalizer.unnormalize("action", x.float())


@dataclass(frozen=True)
class _InferenceSetup:
    bf16: bool = False
    encoder: Callable[..., Tensor] | None = None
    unet: Callable[..., Tensor] | None = None
