"""Running one episode: an env, a driver (scripted demonstrator or policy) and optional observers.

Anything with ``reset(obs, info)`` and ``act(obs, info) -> step`` (``step.action``, ``step.phase`` and
``step.executed``, the increment sent instead of ``action`` where they differ) drives the env;
observers (a recorder) see every transition.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from cdp_sim.env import InsertionEnv


class EpisodeDriver(Protocol):
    name: str

    def reset(self, obs: dict, info: dict) -> None: ...

    def act(self, obs: dict, info: dict): ...


@dataclass
class EpisodeResult:
    connector: str
    seed: int
    success: bool
    termination_reason: str
    duration_s: float
    steps: int
    wall_s: float
    phases: list[str] = field(default_factory=list)
    max_penetration_m: float = 0.0
    max_wall_penetration_m: float = 0.0
    peak_fz_n: float = 0.0
    peak_lateral_force_n: float = 0.0  # |(Fx, Fy)| as the F/T read it
    latched: bool = False  # the connector's latch clicked in (only where the simulator models one)


@dataclass
class Transition:
    """One policy step: the observation the action was chosen from, and what followed."""

    obs: dict
    info: dict
    action: np.ndarray
    phase: str
    next_obs: dict
    next_info: dict


class EpisodeObserver(Protocol):
    """Sees an episode as it runs (a recorder, a viewer)."""

    def on_reset(self, obs: dict, info: dict) -> None: ...

    def on_step(self, step: Transition) -> None: ...


def run_episode(env: InsertionEnv, driver: EpisodeDriver, seed: int,
                observers: Sequence[EpisodeObserver] = ()) -> EpisodeResult:
    """Roll out one episode with ``driver``, showing every transition to ``observers``."""
    start = time.perf_counter()
    obs, info = env.reset(seed=seed)
    driver.reset(obs, info)
    for observer in observers:
        observer.on_reset(obs, info)
    phases, steps, peak, peak_lateral = [], 0, 0.0, 0.0
    next_info = info
    while True:
        decision = driver.act(obs, info)
        action = np.asarray(decision.action, dtype=np.float32)
        executed = action if decision.executed is None else np.asarray(decision.executed, dtype=np.float32)
        next_obs, _, terminated, truncated, next_info = env.step(executed)
        step = Transition(obs, info, action, decision.phase, next_obs, next_info)
        for observer in observers:
            observer.on_step(step)
        phases.append(decision.phase)
        samples = next_info["wrench_samples"]
        peak = max(peak, float(np.abs(samples[:, 2]).max()))
        peak_lateral = max(peak_lateral, float(np.hypot(samples[:, 0], samples[:, 1]).max()))
        steps += 1
        obs, info = next_obs, next_info
        if terminated or truncated:
            break
    return EpisodeResult(
        connector=env.spec_connector.name, seed=seed, success=bool(next_info["success"]),
        termination_reason=str(next_info["termination_reason"]), duration_s=float(next_info["time_s"]),
        steps=steps, wall_s=time.perf_counter() - start, phases=phases,
        max_penetration_m=float(next_info["privileged"]["max_penetration_m"]),
        max_wall_penetration_m=float(next_info["privileged"]["max_wall_penetration_m"]), peak_fz_n=peak,
        peak_lateral_force_n=peak_lateral, latched=bool(next_info.get("latched", False)))
