"""Policy checkpoints (safetensors + JSON, never pickle) and local pretrained backbone weights.

A checkpoint is a directory:

    config.json        format tag, PolicyConfig, its hash, the input schema it was trained on, EMA step
    stats.json         normalisation stats (also inside model.safetensors as buffers)
    model.safetensors  the policy's state dict (weights + normalisation buffers)
    ema.safetensors    EMA shadow weights keyed by parameter name (when an EMA was saved)
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from diffusers.training_utils import EMAModel
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor, nn
from torchvision.models.vision_transformer import interpolate_embeddings

from cdp_train.configuration import PolicyConfig, PolicyConfigError
from cdp_train.modeling import DiffusionPolicy, make_ema

FORMAT = "contactdp.policy"
FORMAT_VERSION = 1
CONFIG_FILE, STATS_FILE, MODEL_FILE, EMA_FILE = "config.json", "stats.json", "model.safetensors", "ema.safetensors"


class CheckpointError(Exception):
    """A checkpoint file is missing, unreadable or does not fit; the message names the file."""

    def __init__(self, path: Path | str, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = Path(path)
        self.problem = problem


class CheckpointConfigMismatch(CheckpointError):
    """The checkpoint was trained with another PolicyConfig than the one asked for."""


class CheckpointSchemaMismatch(CheckpointError):
    """The checkpoint's input features (keys/shapes) differ from the dataset's."""


class BackboneWeightsError(CheckpointError):
    """A pretrained backbone file does not fit the encoder it is loaded into."""


# ---- save ----------------------------------------------------------------------------------------------


def save_checkpoint(directory: Path | str, policy: DiffusionPolicy, ema: EMAModel | None = None,
                    extra: Mapping[str, Any] | None = None) -> Path:
    """Write the checkpoint directory; `extra` (JSON-able, e.g. epoch) goes into config.json."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    cfg = policy.config
    meta: dict[str, Any] = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "config": cfg.to_dict(), "config_hash": cfg.config_hash(),
        "input_features": {k: list(v) for k, v in cfg.input_features().items()},
        "ema_optimization_step": ema.optimization_step if ema is not None else None, "extra": dict(extra or {}),
    }
    save_file({k: v.detach().contiguous().cpu() for k, v in policy.state_dict().items()}, str(out / MODEL_FILE))
    if ema is not None:
        names = [name for name, _ in policy.named_parameters()]
        if len(names) != len(ema.shadow_params):
            raise CheckpointError(out / EMA_FILE, f"EMA tracks {len(ema.shadow_params)} tensors, policy has "
                                                  f"{len(names)} parameters")
        save_file({n: p.detach().contiguous().cpu() for n, p in zip(names, ema.shadow_params, strict=True)},
                  str(out / EMA_FILE))
    (out / STATS_FILE).write_text(json.dumps(policy.stats, indent=2, sort_keys=True))
    (out / CONFIG_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True))
    return out


# ---- load ----------------------------------------------------------------------------------------------


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(path, "missing") from None
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(path, f"unreadable JSON ({e})") from None
    if not isinstance(data, dict):
        raise CheckpointError(path, "expected a JSON object")
    return data


def read_tensors(path: Path | str) -> dict[str, Tensor]:
    """The tensors of a safetensors file; CheckpointError when it is missing or damaged."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "missing")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError) as e:
        raise CheckpointError(path, f"not a readable safetensors file ({e})") from None


def read_checkpoint_config(directory: Path | str) -> PolicyConfig:
    """The PolicyConfig a checkpoint was trained with (checks the format tag and version)."""
    path = Path(directory) / CONFIG_FILE
    meta = _read_json(path)
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(path, f"format {meta.get('format')!r} v{meta.get('format_version')}, "
                                    f"expected {FORMAT!r} v{FORMAT_VERSION}")
    try:
        return PolicyConfig.from_dict(meta["config"])
    except (KeyError, TypeError, PolicyConfigError) as e:
        raise CheckpointError(path, f"invalid policy config ({e})") from None


def _describe_diff(diff: Mapping[str, tuple[Any, Any]]) -> str:
    return "; ".join(f"{k}: checkpoint {a!r} vs requested {b!r}" for k, (a, b) in sorted(diff.items()))


def _check_state_dict(path: Path, got: Mapping[str, Tensor], want: Mapping[str, Tensor],
                      error: type[CheckpointError] = CheckpointError) -> None:
    missing = sorted(set(want) - set(got))
    unexpected = sorted(set(got) - set(want))
    shapes = sorted(k for k in set(got) & set(want) if got[k].shape != want[k].shape)
    problems = []
    if missing:
        problems.append(f"missing tensors {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    if unexpected:
        problems.append(f"unexpected tensors {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}")
    if shapes:
        problems.append("shape mismatch " + ", ".join(
            f"{k} {tuple(got[k].shape)} vs {tuple(want[k].shape)}" for k in shapes[:5]))
    if problems:
        raise error(path, "; ".join(problems))


def load_policy(directory: Path | str, *, config: PolicyConfig | None = None,
                features: Mapping[str, Sequence[int]] | None = None, use_ema: bool = True,
                device: torch.device | str = "cpu") -> DiffusionPolicy:
    """Rebuild the policy from a checkpoint, in eval mode; with `use_ema` the EMA weights when saved.

    `config`: the config the caller expects; any difference raises CheckpointConfigMismatch.
    `features`: the dataset's feature table (key -> per-sample shape); a key the checkpoint needs that is
    missing or shaped differently raises CheckpointSchemaMismatch.
    """
    root = Path(directory)
    ckpt_config = read_checkpoint_config(root)
    if config is not None and config != ckpt_config:
        raise CheckpointConfigMismatch(root / CONFIG_FILE, _describe_diff(ckpt_config.diff(config)))
    if features is not None:
        check_features(root / CONFIG_FILE, ckpt_config, features)
    stats = _read_json(root / STATS_FILE)
    try:
        policy = DiffusionPolicy(ckpt_config, stats)
    except (ValueError, TypeError, KeyError) as e:  # stats of the wrong shape or kind
        raise CheckpointError(root / STATS_FILE, str(e)) from None
    model_path = root / MODEL_FILE
    state = read_tensors(model_path)
    _check_state_dict(model_path, state, policy.state_dict())
    policy.load_state_dict(state)
    if use_ema and (root / EMA_FILE).is_file():
        ema_path = root / EMA_FILE
        ema_state = read_tensors(ema_path)
        _check_state_dict(ema_path, ema_state, dict(policy.named_parameters()))
        policy.load_state_dict(ema_state, strict=False)
    return policy.to(device).eval()


def weights_digest(directory: Path | str) -> str:
    """16 hex digits of SHA-256 over the checkpoint's weight files: another digest means other weights."""
    digest = hashlib.sha256()
    for name in (MODEL_FILE, EMA_FILE):
        path = Path(directory) / name
        if path.is_file():
            with path.open("rb") as f:
                digest.update(name.encode() + hashlib.file_digest(f, "sha256").digest())
    return digest.hexdigest()[:16]


def load_weights(directory: Path | str, policy: DiffusionPolicy) -> None:
    """Load a checkpoint's (non-EMA) weights into `policy`, which must have the same tensors (for resuming)."""
    path = Path(directory) / MODEL_FILE
    state = read_tensors(path)
    _check_state_dict(path, state, policy.state_dict())
    policy.load_state_dict(state)


def load_ema(directory: Path | str, policy: DiffusionPolicy) -> EMAModel:
    """An EMAModel over `policy`'s parameters with the saved shadow weights and step (for resuming)."""
    root = Path(directory)
    ckpt_config = read_checkpoint_config(root)
    if ckpt_config != policy.config:
        raise CheckpointConfigMismatch(root / CONFIG_FILE, _describe_diff(ckpt_config.diff(policy.config)))
    path = root / EMA_FILE
    state = read_tensors(path)
    params = dict(policy.named_parameters())
    _check_state_dict(path, state, params)
    ema = make_ema(policy)
    device = next(policy.parameters()).device
    ema.shadow_params = [state[name].to(device) for name in params]
    ema.optimization_step = int(_read_json(root / CONFIG_FILE).get("ema_optimization_step") or 0)
    return ema


def check_features(path: Path, config: PolicyConfig, features: Mapping[str, Sequence[int]]) -> None:
    """Raise CheckpointSchemaMismatch unless `features` provides every input of `config` with its shape."""
    problems = []
    for key, shape in config.input_features().items():
        if key not in features:
            problems.append(f"dataset lacks {key!r}")
        elif tuple(features[key]) != shape:
            problems.append(f"{key!r}: checkpoint {shape} vs dataset {tuple(features[key])}")
    if problems:
        raise CheckpointSchemaMismatch(path, "; ".join(problems))


# ---- pretrained backbones -------------------------------------------------------------------------------

_BN_STATS = ("running_mean", "running_var", "num_batches_tracked")


def read_state_dict(path: Path | str) -> dict[str, Tensor]:
    """A flat tensor dict from a .safetensors file or a torch.save'd state dict (loaded with weights_only)."""
    path = Path(path)
    if not path.is_file():
        raise BackboneWeightsError(path, "missing")
    if path.suffix == ".safetensors":
        return read_tensors(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises UnpicklingError, RuntimeError, EOFError... for foreign files
        raise BackboneWeightsError(path, f"not a weights-only torch state dict ({type(e).__name__}: {e})") from None
    if isinstance(state, Mapping) and isinstance(state.get("state_dict"), Mapping):
        state = state["state_dict"]
    if not isinstance(state, Mapping) or not all(isinstance(v, Tensor) for v in state.values()):
        raise BackboneWeightsError(path, "expected a mapping of parameter names to tensors")
    return dict(state)


def _load_into(path: Path, module: nn.Module, state: Mapping[str, Tensor]) -> None:
    _check_state_dict(path, state, module.state_dict(), BackboneWeightsError)
    module.load_state_dict(state)


def _vision_state(path: Path, state: Mapping[str, Tensor], vit: nn.Module) -> dict[str, Tensor]:
    state = {k.removeprefix("vit."): v for k, v in state.items() if not k.startswith(("heads.", "vit.heads."))}
    key = "encoder.pos_embedding"
    want = vit.state_dict()
    if key in state and key in want and state[key].shape != want[key].shape:
        # Another input size (e.g. ImageNet 224 weights on a 64-pixel ViT): resample the position grid.
        if state[key].shape[-1] != want[key].shape[-1]:
            raise BackboneWeightsError(path, f"{key} width {state[key].shape[-1]} vs model {want[key].shape[-1]}")
        state = interpolate_embeddings(vit.image_size, vit.patch_size, dict(state))
    return dict(state)


def load_backbone_weights(policy: DiffusionPolicy, vision_path: Path | str | None = None,
                          tactile_path: Path | str | None = None) -> None:
    """Load pretrained encoder weights from local files into `policy` (nothing is downloaded).

    vision: a torchvision VisionTransformer state dict of the configured size (the classifier `heads.*`
    is ignored; the position embedding is resampled when the image size differs). tactile: a torchvision
    resnet18 state dict at the configured width, loaded into every tactile backbone; `fc.*` and BatchNorm
    running statistics are dropped, BatchNorm's affine weight/bias become GroupNorm's.
    Create an EMA only after this, so that it starts from the pretrained weights.
    """
    encoder = policy.obs_encoder
    if vision_path is not None:
        path = Path(vision_path)
        if encoder.wrist is None:
            raise BackboneWeightsError(path, "the policy's modalities have no 'vision' encoder")
        vit = encoder.wrist.vit
        _load_into(path, vit, _vision_state(path, read_state_dict(path), vit))
    if tactile_path is not None:
        path = Path(tactile_path)
        if encoder.tactile is None:
            raise BackboneWeightsError(path, "the policy's modalities have no 'tactile' encoder")
        state = {k: v for k, v in read_state_dict(path).items()
                 if not k.startswith("fc.") and not k.endswith(_BN_STATS)}
        for backbone in encoder.tactile.backbones.values():
            _load_into(path, backbone, state)
