"""The insertion task as gymnasium registers it: ``gymnasium.make("contactdp/Insertion-v0", connector=...)``.

Importing ``cdp_sim`` registers ``contactdp/Insertion-v0`` (any connector, by the ``connector`` keyword: a shipped
name, a connector TOML path or a ``ConnectorSpec``) and one id per shipped connector,
``contactdp/Insertion-<connector>-v0``. The other keywords: ``config`` (a ``SimConfig`` or the path of a simulator
settings TOML), ``render_mode="rgb_array"`` (``render()`` returns the wrist image) and ``obs_type``: ``"native"``
(the env's own observation keys) or ``"lerobot"`` (the layout LeRobot's env loop reads, ``cdp_sim.lerobot_env``).

The env ends its episodes itself (success, a safety stop, or ``task.t_max_s``), so no TimeLimit is added.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

from cdp_sim.connectors import ConnectorSpec, shipped_connector_names

ENV_ID = "contactdp/Insertion-v0"
ENTRY_POINT = "cdp_sim.registration:make_insertion_env"
OBS_TYPES = ("native", "lerobot")


def connector_env_id(connector: str) -> str:
    """The id registered for one shipped connector."""
    return f"contactdp/Insertion-{connector}-v0"


class WholeStepSamples(gym.Wrapper):
    """Pads a step's per-tick samples (``sample_times_s`` and the ``*_samples`` arrays of ``info``) to a whole
    policy step of controller ticks, with NaN after the tick at which the episode ended; ``info["sample_count"]``
    is the number of real ticks. A vector env stacks every env's info into one array, which needs one shape."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self._ticks = env.unwrapped.cfg.ticks_per_action

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        count = len(info["sample_times_s"])
        info = {**info, "sample_count": count}
        for key, samples in info.items():
            if (key == "sample_times_s" or key.endswith("_samples")) and len(samples) < self._ticks:
                padded = np.full((self._ticks, *samples.shape[1:]), np.nan, dtype=samples.dtype)
                padded[:count] = samples
                info[key] = padded
        return obs, reward, terminated, truncated, info


def make_insertion_env(connector: str | Path | ConnectorSpec = "te_mini_umnl_6", config=None,
                       render_mode: str | None = None, obs_type: str = "native") -> gym.Env:
    """The registered envs' entry point (see the module's docstring for the keywords)."""
    from cdp_sim.config import SimConfig, load_sim_config
    from cdp_sim.env import InsertionEnv

    if obs_type not in OBS_TYPES:
        raise ValueError(f"obs_type must be one of {', '.join(OBS_TYPES)}, got {obs_type!r}")
    if config is not None and not isinstance(config, SimConfig):
        config = load_sim_config(config)
    env = WholeStepSamples(InsertionEnv(connector, config, render_mode))
    if obs_type == "lerobot":
        from cdp_sim.lerobot_env import LeRobotObservation

        return LeRobotObservation(env)
    return env


def register_envs() -> None:
    """Register the generic id and one per shipped connector (idempotent)."""
    ids = {ENV_ID: {}} | {connector_env_id(name): {"connector": name} for name in shipped_connector_names()}
    for env_id, kwargs in ids.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=ENTRY_POINT, kwargs=kwargs)
