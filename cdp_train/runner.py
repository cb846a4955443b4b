"""The closed-loop policy runner: observation queue → action chunk → receding-horizon execution.

Plugs into the simulator (and ``cdp-collect --controller policy:CHECKPOINT``) through the same
interface as the scripted demonstrator: ``reset(obs, info)`` then ``act(obs, info)`` once per policy
step. It predicts ``horizon`` increments from the last ``n_obs_steps`` observations, executes the
``n_action_steps`` that start at the current step, then re-plans; the hybrid controller tracks the
resulting virtual target at its own rate in between. Observations go through the same codecs as the
training data (JPEG for the wrist camera, lossless for the pads), so the policy sees what it was
trained on.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path

import cv2
import numpy as np
import torch

from cdp_data.controllers import ControllerSpec
from cdp_data.recorder import JPEG_QUALITY
from cdp_sim.demonstrator import DemonstratorStep, ScriptedDemonstrator, make_scripted_controller
from cdp_train.checkpoint import (
    CONFIG_FILE,
    EMA_FILE,
    MODEL_FILE,
    STATS_FILE,
    CheckpointError,
    load_policy,
    weights_digest,
)
from cdp_train.modeling import DiffusionPolicy


def _chw(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1), dtype=np.float32) / 255.0)


def _as_recorded_jpeg(rgb: np.ndarray) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]


class PolicyController:
    name = "policy"

    def __init__(self, policy: DiffusionPolicy, checkpoint: str = "", seed: int = 0,
                 zeroed: frozenset[str] = frozenset(), action_steps: int | None = None, weights: str = ""):
        self.policy = policy.eval()
        self.config = policy.config
        # Inputs replaced by zeros, for ablations: "force" (no wrench), "tactile" (no pad change).
        unread = sorted(zeroed - self.config.modalities)
        if unread:
            which = f"the policy in {checkpoint}" if checkpoint else "the policy"
            raise ValueError(f"zero={','.join(unread)}: {which} was trained without {' and '.join(unread)} "
                             f"(modalities {self.config.modality_label}), so zeroing it would change nothing")
        self.zeroed = zeroed
        # Steps executed per chunk before re-planning; fewer reacts sooner to contact.
        self.action_steps = self.config.n_action_steps if action_steps is None else action_steps
        if not 1 <= self.action_steps <= self.config.max_action_steps:
            raise ValueError(f"action_steps must be in 1..{self.config.max_action_steps}, got {self.action_steps}")
        self.checkpoint = checkpoint
        # The digest of the checkpoint's weight files: a policy retrained under the same path describes itself
        # otherwise, so a resumed collection does not take it for the one that recorded its episodes.
        self.weights = weights
        self._generator = torch.Generator().manual_seed(seed)
        self._observations: deque = deque(maxlen=self.config.n_obs_steps)
        self._actions: deque = deque()
        self._references: dict[str, torch.Tensor] = {}

    def describe(self) -> dict:
        return {"controller": self.name, "config_hash": self.config.config_hash(), "thresholds": {},
                "checkpoint": self.checkpoint, "config": {"action_steps": self.action_steps,
                                                          "zeroed": sorted(self.zeroed), "weights": self.weights}}

    def reset(self, obs: dict, info: dict) -> None:
        self._observations.clear()
        self._actions.clear()
        self._references = {f"observation.images.tactile_{finger}_reference": _chw(obs[f"tactile_{finger}"])
                            for finger in self.config.tactile_fingers}
        if info.get("seed") is not None:  # the same episode seed draws the same diffusion noise
            self._generator.manual_seed(int(info["seed"]))

    def _frame(self, obs: dict) -> dict[str, torch.Tensor]:
        frame = {
            "observation.images.wrist": _chw(_as_recorded_jpeg(obs["wrist_rgb"])),
            "observation.wrench": torch.from_numpy(np.asarray(obs["wrench"], dtype=np.float32)),
            "observation.state": torch.from_numpy(np.concatenate([obs["tcp_pos"], obs["target_pos"]])
                                                  .astype(np.float32)),
        }
        for finger in self.config.tactile_fingers:
            key = f"observation.images.tactile_{finger}"
            # Zeroed, the same as the first frame: o(t) - o(0) = 0.
            frame[key] = self._references[f"{key}_reference"] if "tactile" in self.zeroed else _chw(
                obs[f"tactile_{finger}"])
        if "force" in self.zeroed:
            frame["observation.wrench"] = torch.zeros(6)
        return frame

    def observation_batch(self) -> dict[str, torch.Tensor]:
        """The queued observations as a batch of one; the queue is padded with its oldest frame."""
        frames = list(self._observations)
        frames = [frames[0]] * (self.config.n_obs_steps - len(frames)) + frames
        batch = {key: torch.stack([f[key] for f in frames])[None] for key in frames[0]}
        batch |= {key: ref[None] for key, ref in self._references.items()}
        return batch

    def act(self, obs: dict, info: dict) -> DemonstratorStep:
        self._observations.append(self._frame(obs))
        if not self._actions:
            chunk = self.policy.predict_action_chunk(self.observation_batch(), generator=self._generator)[0]
            start = self.config.n_obs_steps - 1
            self._actions.extend(chunk[start:start + self.action_steps].numpy())
        return DemonstratorStep(np.asarray(self._actions.popleft(), dtype=np.float64), "policy")


def make_policy_controller(env, argument: str | None) -> PolicyController:
    """Controller factory registered as ``policy``: ``--controller policy:RUN_OR_CHECKPOINT_DIR``, with
    options after a ``?``, joined by ``&``: ``zero=force`` (or ``zero=force,tactile``) runs it with those
    inputs zeroed, ``action_steps=N`` executes N steps of each chunk instead of the config's."""
    spec = ControllerSpec.of("policy", argument)
    if not spec.argument:
        raise ValueError("give the checkpoint directory: policy:CHECKPOINT_DIR")
    zeroed, action_steps = frozenset(), None
    for key, value in spec.options:
        inputs = frozenset(v for v in value.split(",") if v)
        if key == "zero" and inputs <= {"force", "tactile"}:
            zeroed = inputs
        elif key == "action_steps" and value.isdigit():
            action_steps = int(value)
        else:
            raise ValueError(f"unknown option '{key}={value}' (use zero=force, zero=tactile, zero=force,tactile "
                             f"or action_steps=N)")
    path = Path(spec.argument)
    policy, weights = _loaded_policy(path)
    return PolicyController(policy, checkpoint=str(path), zeroed=zeroed, action_steps=action_steps, weights=weights)


def _loaded_policy(path: Path) -> tuple[DiffusionPolicy, str]:
    """The policy of a run or checkpoint directory and its weights' digest, loaded again only when its files
    change: a worker records many episodes with one policy, and a study retrains one under the same path."""
    directory = path / "checkpoint" if (path / "checkpoint").is_dir() else path
    version = tuple(_file_version(directory / name) for name in (CONFIG_FILE, STATS_FILE, MODEL_FILE, EMA_FILE))
    loaded = _LOADED.get(str(path))
    if loaded is None or loaded[0] != version:
        try:
            loaded = _LOADED[str(path)] = (version, load_policy(directory), weights_digest(directory))
        except CheckpointError as err:
            raise ValueError(str(err)) from None
    return loaded[1], loaded[2]


def _file_version(path: Path) -> tuple[int, int, int] | None:
    try:
        stat = path.stat()
    except FileNotFoundError:
        return None
    return stat.st_ino, stat.st_size, stat.st_mtime_ns


_LOADED: dict[str, tuple[tuple, DiffusionPolicy, str]] = {}


class ExpertLabelledController:
    """DAgger (Ross et al., 2011): the policy drives and the scripted expert labels every state it visits.

    The episode records the expert's action and phase, as a demo does, while the robot executes the
    policy's. Training on such rollouts (``TrainConfig.train_on_failures``: their failures are labelled
    too) teaches the corrections from the states the policy itself drifts into, such as a plug jammed
    half-way in, which the expert's own demos never reach.
    """

    name = "dagger"

    def __init__(self, policy: PolicyController, expert: ScriptedDemonstrator):
        if expert.cfg.perturbation_std_m > 0:
            raise ValueError("the policy drives a DAgger rollout, so the expert's perturbation_std_m has no effect")
        self.policy = policy
        self.expert = expert

    def describe(self) -> dict:
        expert = self.expert.describe()
        return {**expert, "controller": self.name, "config": {"expert": expert["config"],
                                                               "policy": self.policy.describe()}}

    def reset(self, obs: dict, info: dict) -> None:
        self.policy.reset(obs, info)
        self.expert.reset(obs, info)

    def act(self, obs: dict, info: dict) -> DemonstratorStep:
        label = self.expert.act(obs, info)
        return DemonstratorStep(label.action, label.phase, executed=self.policy.act(obs, info).action)


def make_dagger_controller(env, argument: str | None) -> ExpertLabelledController:
    """Controller factory registered as ``dagger``: ``--controller 'dagger:RUN_DIR?expert=FIELD=VALUE,…'``.
    ``expert=`` takes the scripted controller's overrides (e.g. ``expert=align_actual_tip=true``); the
    other options are the ``policy`` controller's."""
    spec = ControllerSpec.of("dagger", argument)
    if not spec.argument:
        raise ValueError("give the checkpoint directory: dagger:CHECKPOINT_DIR[?expert=FIELD=VALUE,…]")
    policy = ControllerSpec("policy", spec.argument, tuple(o for o in spec.options if o[0] != "expert"))
    return ExpertLabelledController(make_policy_controller(env, policy.factory_argument),
                                    make_scripted_controller(env, ",".join(spec.values("expert"))))
