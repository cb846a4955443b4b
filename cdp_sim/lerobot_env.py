"""The insertion task as LeRobot reads an environment: observation layout, task text, episode length, success.

``LeRobotObservation`` (what ``gymnasium.make("contactdp/Insertion-v0", obs_type="lerobot")`` returns) gives the
layout LeRobot's env loop turns into policy features (``lerobot.envs.utils.preprocess_observation``), the same
features our LeRobot export (``cdp-segment --format lerobot``) writes, so a policy trained on that export reads
the env as it is:

=========================  ==================================  =================================================
env observation            LeRobot feature                     in the env
=========================  ==================================  =================================================
``pixels["wrist"]``        ``observation.images.wrist``        (H, W, 3) uint8 RGB, the wrist camera (96 x 96)
``pixels["tactile_left"]`` ``observation.images.tactile_left`` (H, W, 3) uint8, the left gel resized to the
                                                               wrist's size as the export does
``pixels["tactile_right"]`` ``observation.images.tactile_right`` likewise
``agent_pos``              ``observation.state``               (12,) float32: ``STATE_NAMES``
``wrench``                 ``observation.wrench``              (6,) float32: Fx Fy Fz (N), Tx Ty Tz (N m), tared
=========================  ==================================  =================================================

The action is the native one, the (dx, dy, dz) increment of the virtual target in metres. The wrapper also has
what LeRobot's evaluation asks a sub-env for: ``task`` and ``task_description`` (one text per connector, the
export's), ``_max_episode_steps`` and ``info["is_success"]``. ``policy_batch`` gives, in numpy, the batch LeRobot's
loop hands the policy; ``LeRobotPolicy`` runs a LeRobot policy in our evaluator; ``make_env`` is the EnvHub entry.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Callable, Sequence

import cv2
import gymnasium as gym
import numpy as np

from cdp_sim.connectors import ConnectorSpec, load_connector
from cdp_sim.errors import ConfigError

STATE_NAMES = ["tcp_x", "tcp_y", "tcp_z", "target_x", "target_y", "target_z", "fx", "fy", "fz", "tx", "ty", "tz"]
CAMERAS = ("wrist", "tactile_left", "tactile_right")
_NATIVE_IMAGE = {"wrist": "wrist_rgb", "tactile_left": "tactile_left", "tactile_right": "tactile_right"}


def task_description(connector: str | ConnectorSpec) -> str:
    """The task text of a connector (a spec or a name), the same in the env and the LeRobot export: its display name
    in a sentence. A name that is no shipped connector (a robot's own, or a display name) stands for itself."""
    name = connector.display_name if isinstance(connector, ConnectorSpec) else _display_name(connector)
    return f"insert the {name} plug into its socket"


@functools.cache
def _display_name(connector: str) -> str:
    with contextlib.suppress(ConfigError):
        return load_connector(connector).display_name
    return connector


def lerobot_observation(obs: dict) -> dict:
    """A native observation in LeRobot's env layout (the module's table)."""
    height, width = obs["wrist_rgb"].shape[:2]
    pixels = {}
    for camera in CAMERAS:
        image = obs[_NATIVE_IMAGE[camera]]
        if image.shape[:2] != (height, width):
            image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
        pixels[camera] = image
    state = np.concatenate([obs["tcp_pos"], obs["target_pos"], obs["wrench"]]).astype(np.float32)
    return {"pixels": pixels, "agent_pos": state, "wrench": np.asarray(obs["wrench"], dtype=np.float32)}


def policy_batch(observation: dict, task: str | Sequence[str]) -> dict:
    """What LeRobot's env loop hands a policy for ``observation`` (LeRobot's layout, one env's or a vector env's):
    images as (B, 3, H, W) float32 in [0, 1], vectors as (B, n) float32, ``task`` one text per env."""
    batch = {}
    for camera, image in observation["pixels"].items():
        images = image[None] if image.ndim == 3 else image
        batch[f"observation.images.{camera}"] = np.ascontiguousarray(images.transpose(0, 3, 1, 2),
                                                                     dtype=np.float32) / 255.0
    for key, feature in (("agent_pos", "observation.state"), ("wrench", "observation.wrench")):
        vector = np.asarray(observation[key], dtype=np.float32)
        batch[feature] = vector[None] if vector.ndim == 1 else vector
    rows = len(batch["observation.state"])
    batch["task"] = [task] * rows if isinstance(task, str) else list(task)
    return batch


class LeRobotObservation(gym.Wrapper):
    """The insertion env with LeRobot's observation layout and the attributes LeRobot's evaluation reads."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        base = env.unwrapped
        height, width, _ = base.observation_space["wrist_rgb"].shape
        image = gym.spaces.Box(0, 255, (height, width, 3), np.uint8)
        vector = lambda n: gym.spaces.Box(-np.inf, np.inf, (n,), np.float32)  # noqa: E731
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Dict({camera: image for camera in CAMERAS}),
            "agent_pos": vector(len(STATE_NAMES)),
            "wrench": vector(6),
        })
        self.task = task_description(base.spec_connector)
        self.task_description = self.task
        task = base.cfg.task
        self._max_episode_steps = math.ceil(task.t_max_s * base.cfg.controller.policy_rate_hz - 1e-9)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        return lerobot_observation(obs), {**info, "is_success": False}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return lerobot_observation(obs), reward, terminated, truncated, {**info, "is_success": info["success"]}


class LeRobotPolicy:
    """A LeRobot policy (a torch module with ``select_action(batch)`` and ``reset()``) as a policy for our evaluator
    (``cdp-eval``): called with a native observation, it hands the policy the batch LeRobot's env loop would, as
    tensors on the policy's device, and returns the increment. ``preprocessor`` and ``postprocessor`` are the
    policy's processor pipelines, where it has them."""

    def __init__(self, policy, connector: str, preprocessor: Callable | None = None,
                 postprocessor: Callable | None = None):
        self.policy = policy
        self.task = task_description(connector)
        self.preprocessor = preprocessor
        self.postprocessor = postprocessor

    def describe(self) -> dict:
        return {"policy": f"{type(self.policy).__module__}.{type(self.policy).__qualname__}", "task": self.task}

    def reset(self, obs: dict, info: dict) -> None:
        self.policy.reset()

    def __call__(self, obs: dict, info: dict) -> np.ndarray:
        # Tensors made like the policy's own weights (device, dtype): this module never imports torch itself.
        weights = next(self.policy.parameters())
        batch = {key: weights.new_tensor(value) if isinstance(value, np.ndarray) else value
                 for key, value in policy_batch(lerobot_observation(obs), self.task).items()}
        if self.preprocessor is not None:
            batch = self.preprocessor(batch)
        action = self.policy.select_action(batch)  # LeRobot's select_action runs without gradients
        if self.postprocessor is not None:
            action = self.postprocessor(action)
        return action.reshape(-1, 3)[0].detach().cpu().numpy()


def make_env(n_envs: int = 1, use_async_envs: bool = False,
             connectors: Sequence[str] | None = None) -> dict[str, dict[int, gym.vector.VectorEnv]]:
    """LeRobot's EnvHub entry (``make_env(n_envs, use_async_envs)``): ``{"contactdp": {i: vector env}}`` with one
    task per connector (all shipped ones unless given), each of ``n_envs`` envs in LeRobot's layout."""
    from cdp_sim.connectors import shipped_connector_names
    from cdp_sim.registration import ENV_ID

    mode = "async" if use_async_envs and n_envs > 1 else "sync"
    vector_kwargs = {"context": "spawn"} if mode == "async" else {}  # each worker makes its own EGL context
    return {"contactdp": {i: gym.make_vec(ENV_ID, num_envs=n_envs, vectorization_mode=mode, vector_kwargs=vector_kwargs,
                                          connector=connector, obs_type="lerobot")
                          for i, connector in enumerate(connectors or shipped_connector_names())}}
