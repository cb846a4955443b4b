"""The policy runner: a trained policy in closed loop, on a robot and in the simulator alike.

`PolicyRunner` is what a robot-side process calls (docs/robot_policy.md): one observation in the
project's conventions (docs/topics.md) per policy step in, the next (dx, dy, dz) increment of the
virtual target, in metres, out. It keeps the observation queue and the tactile reference (the episode's
first frame), predicts ``horizon`` increments from the last ``n_obs_steps`` observations, executes the
``n_action_steps`` that start at the current step, then re-plans. Observations go through the same codecs
as the training data (JPEG for the wrist camera, lossless for the pads), so the policy sees what it was
trained on.

The simulator's rollouts run the same runner: `PolicyDriver` (``cdp-collect --driver policy:RUN``) and
`DaggerDriver` (``dagger:RUN``) drive an episode through the interface the scripted demonstrator has,
``reset(obs, info)`` then ``act(obs, info)`` once per policy step, and hand the env's observation, whose
keys are the runner's, to `PolicyRunner.next_increment`. Episodes stepped together (``cdp-collect --batch``)
go through ``act_together`` to `next_increments`, which plans all the chunks due at a step in one forward and
gives every runner the increments it gets alone, bit for bit.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from cdp_data.drivers import DriverSpec, input_path
from cdp_data.recorder import JPEG_QUALITY
from cdp_sim.demonstrator import DemonstratorStep, ScriptedDemonstrator, make_scripted_driver
from cdp_train.checkpoint import (
    CONFIG_FILE,
    EMA_FILE,
    MODEL_FILE,
    STATS_FILE,
    CheckpointError,
    load_policy,
    weights_digest,
)
from cdp_train.configuration import WRENCH_DIM, PolicyConfig, PolicyConfigError
from cdp_train.modeling import DiffusionPolicy

WRIST_RGB, WRENCH, TCP_POS, TARGET_POS = "wrist_rgb", "wrench", "tcp_pos", "target_pos"


def tactile_key(finger: str) -> str:
    """The observation key of a tactile pad's RGB image."""
    return f"tactile_{finger}"


class ObservationError(ValueError):
    """An observation lacks a key the policy reads, or a value has the wrong shape, type or a non-finite number."""


@dataclass(frozen=True)
class ObservationField:
    """One value of an observation: its key, shape and what it holds (for error messages and the docs)."""

    key: str
    shape: tuple[int, ...]
    what: str

    @property
    def is_image(self) -> bool:
        return len(self.shape) == 3

    def describe(self) -> str:
        if self.is_image:
            return f"the {self.what} as a {'x'.join(map(str, self.shape))} uint8 array"
        return f"the {self.what} as {self.shape[0]} finite numbers"


def observation_fields(config: PolicyConfig) -> dict[str, ObservationField]:
    """The observation values a policy of `config` reads, by key: those of its modalities."""
    fields = []
    if config.uses("vision"):
        fields.append(ObservationField(WRIST_RGB, (*config.wrist_image_shape, 3), "wrist camera's RGB image"))
    if config.uses("tactile"):
        fields += [ObservationField(tactile_key(finger), (*config.tactile_image_shape, 3),
                                    f"{finger} tactile pad's RGB image") for finger in config.tactile_fingers]
    if config.uses("force"):
        fields.append(ObservationField(WRENCH, (WRENCH_DIM,), "wrist wrench (Fx, Fy, Fz in N; Tx, Ty, Tz in N·m)"))
    if config.uses("state"):
        fields += [ObservationField(TCP_POS, (3,), "measured TCP position (x, y, z in m)"),
                   ObservationField(TARGET_POS, (3,), "virtual target's position (x, y, z in m)")]
    return {f.key: f for f in fields}


def _checked(field: ObservationField, value: object) -> np.ndarray:
    """`value` as the array the policy reads (uint8 images, float32 vectors); ObservationError where it is not one."""
    try:
        array = np.asarray(value)
    except (ValueError, TypeError):
        raise ObservationError(f"observation '{field.key}': expected {field.describe()}, got a "
                               f"{type(value).__name__} that numpy cannot read as one array") from None
    wrong = array.dtype != np.uint8 if field.is_image else array.dtype.kind not in "fiu"
    if wrong or array.shape != field.shape:
        raise ObservationError(f"observation '{field.key}': expected {field.describe()}, got shape {array.shape} "
                               f"{array.dtype}")
    if field.is_image:
        return array
    if not np.isfinite(array).all():
        raise ObservationError(f"observation '{field.key}': expected {field.describe()}, got {array.tolist()}")
    return array.astype(np.float32)


def _chw(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1), dtype=np.float32) / 255.0)


def _as_recorded_jpeg(rgb: np.ndarray) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]


def _usable_device(device: torch.device | str) -> torch.device:
    try:
        chosen = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device {str(device)!r} is not a torch device (such as 'cpu', 'cuda' or 'cuda:1')") from None
    if chosen.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device '{chosen}': torch finds no CUDA device here")
    try:
        torch.empty(0, device=chosen)
    except (RuntimeError, AssertionError) as err:
        raise ValueError(f"device '{chosen}' is not usable here ({str(err).splitlines()[0].split('. ')[0]})") from None
    return chosen


class PolicyRunner:
    """A trained policy in closed loop: `reset()` at each episode's start, then `next_increment(observation)`
    once per policy step. An observation maps the keys of `observation_fields` (those of the policy's modalities,
    docs/robot_policy.md) to their values; other keys are ignored."""

    def __init__(self, policy: DiffusionPolicy, *, seed: int = 0, zeroed: frozenset[str] = frozenset(),
                 action_steps: int | None = None, checkpoint: str = "", weights: str = ""):
        self.policy = policy.eval()
        self.config = policy.config
        self.device = policy.normalizer.action_scale.device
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
        self.observation_fields = observation_fields(self.config)
        self._generator = torch.Generator(device=self.device).manual_seed(seed)
        self._observations: deque = deque(maxlen=self.config.n_obs_steps)
        self._actions: deque = deque()
        self._references: dict[str, torch.Tensor] = {}

    @classmethod
    def load(cls, path: Path | str, *, device: torch.device | str = "cpu", seed: int = 0,
             action_steps: int | None = None) -> PolicyRunner:
        """The runner of a run directory's last checkpoint, or of a checkpoint directory (``RUN/best_checkpoint``),
        its EMA weights on `device`; CheckpointError naming the file that is missing or does not fit."""
        path = Path(path)
        directory = path / "checkpoint" if (path / "checkpoint").is_dir() else path
        chosen = _usable_device(device)
        return cls(load_policy(directory, device=chosen), seed=seed, action_steps=action_steps,
                   checkpoint=str(path), weights=weights_digest(directory))

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: the next observation is its first (the tactile reference). A `seed` draws the same
        diffusion noise as the same seed did before; without one the noise goes on from the last episode's."""
        self._observations.clear()
        self._actions.clear()
        self._references = {}
        if seed is not None:
            self._generator.manual_seed(int(seed))

    @property
    def queued_increments(self) -> int:
        """How many calls of `next_increment` return a planned increment before one plans a chunk again."""
        return len(self._actions)

    def next_increment(self, observation: Mapping[str, object]) -> np.ndarray:
        """The (dx, dy, dz) increment of the virtual target, in metres (float64), to execute after `observation`;
        ObservationError naming the key of a value the policy reads that is missing or wrong."""
        return next_increments([self], [observation])[0]

    def _plan(self, chunk: torch.Tensor) -> None:
        start = self.config.n_obs_steps - 1
        self._actions.extend(chunk[start:start + self.action_steps].cpu().numpy())

    def _values(self, observation: Mapping[str, object]) -> dict[str, np.ndarray]:
        if not isinstance(observation, Mapping):
            raise ObservationError(f"an observation is a mapping of keys to arrays, got {type(observation).__name__}")
        missing = [field for key, field in self.observation_fields.items() if key not in observation]
        if missing:
            raise ObservationError(
                f"observation has no {', '.join(repr(field.key) for field in missing)}: the policy (modalities "
                f"{self.config.modality_label}) reads {', '.join(field.describe() for field in missing)}; "
                f"the observation has {', '.join(map(repr, observation)) or 'no keys'}")
        return {key: _checked(field, observation[key]) for key, field in self.observation_fields.items()}

    def _frame(self, observation: Mapping[str, object]) -> dict[str, torch.Tensor]:
        values = self._values(observation)
        frame = {}
        if self.config.uses("vision"):
            frame["observation.images.wrist"] = _chw(_as_recorded_jpeg(values[WRIST_RGB]))
        if self.config.uses("force"):
            frame["observation.wrench"] = torch.zeros(WRENCH_DIM) if "force" in self.zeroed else torch.from_numpy(
                values[WRENCH])
        if self.config.uses("state"):
            frame["observation.state"] = torch.from_numpy(np.concatenate([values[TCP_POS], values[TARGET_POS]]))
        for finger in self.config.tactile_fingers if self.config.uses("tactile") else ():
            key = f"observation.images.tactile_{finger}"
            image = _chw(values[tactile_key(finger)])
            reference = self._references.setdefault(f"{key}_reference", image)
            # Zeroed, the same as the first frame: o(t) - o(0) = 0.
            frame[key] = reference if "tactile" in self.zeroed else image
        return frame

    def observation_batch(self) -> dict[str, torch.Tensor]:
        """The queued observations as a batch of one on the policy's device; the queue is padded with its oldest
        frame."""
        frames = list(self._observations)
        frames = [frames[0]] * (self.config.n_obs_steps - len(frames)) + frames
        batch = {key: torch.stack([f[key] for f in frames])[None] for key in frames[0]}
        batch |= {key: ref[None] for key, ref in self._references.items()}
        return {key: value.to(self.device) for key, value in batch.items()}


def next_increments(runners: Sequence[PolicyRunner], observations: Sequence[Mapping[str, object]]) -> list[np.ndarray]:
    """Each runner's `next_increment` of its observation, the chunks due at this step planned in one forward per
    policy: each runner's increments are bit for bit those it returns alone (one generator per sample)."""
    frames = [runner._frame(observation) for runner, observation in zip(runners, observations, strict=True)]
    planning: dict[DiffusionPolicy, list[PolicyRunner]] = {}
    for runner, frame in zip(runners, frames, strict=True):
        runner._observations.append(frame)
        if not runner._actions:
            planning.setdefault(runner.policy, []).append(runner)
    for policy, group in planning.items():
        batches = [runner.observation_batch() for runner in group]
        chunks = policy.predict_action_chunk({key: torch.cat([b[key] for b in batches]) for key in batches[0]},
                                             generator=[runner._generator for runner in group])
        for runner, chunk in zip(group, chunks, strict=True):
            runner._plan(chunk)
    return [np.asarray(runner._actions.popleft(), dtype=np.float64) for runner in runners]


class PolicyDriver:
    """Drives a simulated episode with a `PolicyRunner`, which records its increments as the actions."""

    name = "policy"

    def __init__(self, runner: PolicyRunner):
        self.runner = runner

    def describe(self) -> dict:
        runner = self.runner
        return {"driver": self.name, "config_hash": runner.config.config_hash(), "thresholds": {},
                "checkpoint": runner.checkpoint, "config": {"action_steps": runner.action_steps,
                                                            "zeroed": sorted(runner.zeroed), "weights": runner.weights}}

    def reset(self, obs: dict, info: dict) -> None:
        self.runner.reset(seed=info.get("seed"))  # the same episode seed draws the same diffusion noise

    def act(self, obs: dict, info: dict) -> DemonstratorStep:
        return self.act_together([self], [obs], [info])[0]

    @staticmethod
    def act_together(drivers: Sequence[PolicyDriver], observations: Sequence[dict],
                     infos: Sequence[dict]) -> list[DemonstratorStep]:
        """Each driver's `act`, the chunks due planned in one forward (`next_increments`)."""
        return [DemonstratorStep(increment, "policy")
                for increment in next_increments([d.runner for d in drivers], observations)]


def make_policy_driver(env, argument: str | None) -> PolicyDriver:
    """Factory registered as ``policy``: ``--driver policy:RUN_OR_CHECKPOINT_DIR``, with options after a ``?``,
    joined by ``&``: ``zero=force`` (or ``zero=force,tactile``) runs it with those inputs zeroed,
    ``action_steps=N`` executes N steps of each chunk instead of the config's, ``inference_steps=N`` samples
    each chunk with N DDIM steps instead of the config's (a probe: the recorded config says so)."""
    spec = DriverSpec.of("policy", argument)
    if not spec.argument:
        raise ValueError("give the checkpoint directory: policy:CHECKPOINT_DIR")
    zeroed, action_steps, inference_steps = frozenset(), None, None
    for key, value in spec.options:
        inputs = frozenset(v for v in value.split(",") if v)
        if key == "zero" and inputs <= {"force", "tactile"}:
            zeroed = inputs
        elif key == "action_steps" and value.isdigit():
            action_steps = int(value)
        elif key == "inference_steps" and value.isdigit():
            inference_steps = int(value)
        else:
            raise ValueError(f"unknown option '{key}={value}' (use zero=force, zero=tactile, zero=force,tactile, "
                             f"action_steps=N or inference_steps=N)")
    path = Path(spec.argument)
    policy, weights = _loaded_policy(input_path(spec.argument), inference_steps)
    return PolicyDriver(PolicyRunner(policy, checkpoint=str(path), zeroed=zeroed, action_steps=action_steps,
                                     weights=weights))


def _checkpoint_directory(path: Path) -> Path:
    """The checkpoint of a run directory (``RUN/checkpoint``), or ``path`` itself where it is one."""
    return path / "checkpoint" if (path / "checkpoint").is_dir() else path


def checkpoint_inputs(path: Path) -> list[Path]:
    """The files a policy's rollout reads from ``path``, relative to it (``cdp_data.drivers.driver_inputs``)."""
    directory = _checkpoint_directory(path)
    return [(directory / name).relative_to(path) for name in (CONFIG_FILE, STATS_FILE, MODEL_FILE, EMA_FILE)
            if (directory / name).is_file()]


make_policy_driver.inputs = checkpoint_inputs


def _loaded_policy(path: Path, inference_steps: int | None = None) -> tuple[DiffusionPolicy, str]:
    """The policy of a run or checkpoint directory (sampling with `inference_steps` DDIM steps where given) and
    its weights' digest, loaded again only when its files change: a worker records many episodes with one policy,
    and a study retrains one under the same path."""
    directory = _checkpoint_directory(path)
    version = tuple(_file_version(directory / name) for name in (CONFIG_FILE, STATS_FILE, MODEL_FILE, EMA_FILE))
    key = (str(path), inference_steps)
    loaded = _LOADED.get(key)
    if loaded is None or loaded[0] != version:
        try:
            policy = load_policy(directory)
        except CheckpointError as err:
            raise ValueError(str(err)) from None
        if inference_steps is not None:
            try:
                policy.sample_with(inference_steps)
            except PolicyConfigError as err:
                raise ValueError(f"inference_steps={inference_steps}: {err}") from None
        loaded = _LOADED[key] = (version, policy, weights_digest(directory))
    return loaded[1], loaded[2]


def _file_version(path: Path) -> tuple[int, int, int] | None:
    try:
        stat = path.stat()
    except FileNotFoundError:
        return None
    return stat.st_ino, stat.st_size, stat.st_mtime_ns


_LOADED: dict[tuple[str, int | None], tuple[tuple, DiffusionPolicy, str]] = {}


class DaggerDriver:
    """DAgger (Ross et al., 2011): the policy drives and the scripted expert labels every state it visits.

    The episode records the expert's action and phase, as a demo does, while the robot executes the
    policy's. Training on such rollouts (``TrainConfig.train_on_failures``: their failures are labelled
    too) teaches the corrections from the states the policy itself drifts into, such as a plug jammed
    half-way in, which the expert's own demos never reach.
    """

    name = "dagger"

    def __init__(self, policy: PolicyDriver, expert: ScriptedDemonstrator):
        if expert.cfg.perturbation_std_m > 0:
            raise ValueError("the policy drives a DAgger rollout, so the expert's perturbation_std_m has no effect")
        self.policy = policy
        self.expert = expert

    def describe(self) -> dict:
        expert = self.expert.describe()
        return {**expert, "driver": self.name, "config": {"expert": expert["config"],
                                                               "policy": self.policy.describe()}}

    def reset(self, obs: dict, info: dict) -> None:
        self.policy.reset(obs, info)
        self.expert.reset(obs, info)

    def act(self, obs: dict, info: dict) -> DemonstratorStep:
        return self.act_together([self], [obs], [info])[0]

    @staticmethod
    def act_together(drivers: Sequence[DaggerDriver], observations: Sequence[dict],
                     infos: Sequence[dict]) -> list[DemonstratorStep]:
        labels = [d.expert.act(obs, info) for d, obs, info in zip(drivers, observations, infos, strict=True)]
        executed = PolicyDriver.act_together([d.policy for d in drivers], observations, infos)
        return [DemonstratorStep(label.action, label.phase, executed=step.action)
                for label, step in zip(labels, executed, strict=True)]


def make_dagger_driver(env, argument: str | None) -> DaggerDriver:
    """Factory registered as ``dagger``: ``--driver 'dagger:RUN_DIR?expert=FIELD=VALUE,…'``. ``expert=``
    takes the scripted demonstrator's overrides (e.g. ``expert=align_actual_tip=true``); the other options are
    the ``policy`` factory's."""
    spec = DriverSpec.of("dagger", argument)
    if not spec.argument:
        raise ValueError("give the checkpoint directory: dagger:CHECKPOINT_DIR[?expert=FIELD=VALUE,…]")
    policy = DriverSpec("policy", spec.argument, tuple(o for o in spec.options if o[0] != "expert"))
    return DaggerDriver(make_policy_driver(env, policy.factory_argument),
                        make_scripted_driver(env, ",".join(spec.values("expert"))))


make_dagger_driver.inputs = checkpoint_inputs
