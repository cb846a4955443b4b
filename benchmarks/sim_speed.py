"""How fast the simulator makes scripted demonstrations, and where an episode's wall time goes.

Goal: at least 3 scripted demos per second per core, with all sensors on (wrist camera, both
tactile pads, F/T), so that collecting a data set is bounded by the number of cores, not by days; and, for
settings whose episodes last as long as real insertions (v2), an all-sensor real-time factor of at least 10.

Run from the repository root::

    python benchmarks/sim_speed.py                      # 20 episodes of te_mini_umnl_6, a table
    python benchmarks/sim_speed.py --episodes 5 --json  # one JSON object of the figures
    python benchmarks/sim_speed.py --profile default --profile v2 --seed 500000  # v1 and v2 in one run

Each ``--profile`` (``default``: today's ``SimConfig()``; otherwise a settings profile or file, whose
``[scripted]`` table also configures the demonstrator) is measured in turn in the same process.

Episodes run one after another in this process (one core), after one untimed warm-up episode. The
env's internals are wrapped on the instance with timers: physics is ``_advance_tick`` (the physics
steps of a controller tick with the F/T), rendering is the wrist camera's ``read``, tactile is both
pads' ``read``; "other" is the rest of the episode (controller, noise, bookkeeping). The baseline,
measured in the same run, is bare ``mujoco.mj_step`` on the same model and data for as many steps as
each episode took, from that episode's reset state: no sensors, no Python loop, and the reset's
actuator targets held, so the plug hovers and meets fewer contacts than in the episode.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import dataclass

from _table import format_table

from cdp_sim.config import SimConfig, load_sim_config
from cdp_sim.demonstrator import ScriptedDemonstrator, make_scripted_driver
from cdp_sim.env import InsertionEnv
from cdp_sim.rollout import run_episode

GOAL_DEMOS_PER_S_PER_CORE = 3.0
GOAL_REALTIME_FACTOR = 10.0  # sim s per wall s with all sensors, per core (issue #26: v2 keeps it)
PARTS = ("physics", "render", "tactile")


@dataclass
class Timer:
    """Wall time and call count accumulated by the wrappers installed with ``wrap``."""

    seconds: float = 0.0
    calls: int = 0

    def wrap(self, fn: Callable) -> Callable:
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - start
                self.calls += 1

        return timed


def instrument(env: InsertionEnv) -> dict[str, Timer]:
    """Replace the env's physics, camera and tactile entry points on the instance with timed ones."""
    timers = {part: Timer() for part in PARTS}
    env._advance_tick = timers["physics"].wrap(env._advance_tick)
    env.camera.read = timers["render"].wrap(env.camera.read)
    for pad in env.pads.values():
        pad.read = timers["tactile"].wrap(pad.read)
    return timers


def bare_physics_s(env: InsertionEnv, seed: int, nstep: int) -> float:
    """Wall seconds of ``nstep`` bare physics steps from the reset state of episode ``seed``."""
    import mujoco  # imported after cdp_sim, which picks the offscreen GL backend mujoco reads at import

    env.reset(seed=seed)
    start = time.perf_counter()
    mujoco.mj_step(env.model, env.data, nstep=nstep)
    return time.perf_counter() - start


def measure(connector: str, episodes: int, seed: int, profile: str = "default") -> dict:
    cfg = SimConfig() if profile == "default" else load_sim_config(profile)
    env = InsertionEnv(connector, cfg)
    demonstrator = ScriptedDemonstrator(cfg.controller) if profile == "default" else make_scripted_driver(env, profile)
    try:
        run_episode(env, demonstrator, seed + episodes)  # untimed warm-up: first renders, allocations
        timers = instrument(env)
        results, ticks = [], []
        start = time.perf_counter()
        for i in range(episodes):
            before = timers["physics"].calls
            results.append(run_episode(env, demonstrator, seed + i))
            ticks.append(timers["physics"].calls - before)
        wall = time.perf_counter() - start
        spent_s = {part: timer.seconds for part, timer in timers.items()}  # before the baseline's resets
        steps = [n * cfg.substeps_per_tick for n in ticks]
        bare_wall = sum(bare_physics_s(env, seed + i, n) for i, n in enumerate(steps))
    finally:
        env.close()

    sim_s = sum(steps) * cfg.physics.dt_s  # settle at reset included, as the physics timer sees it
    episode_ms = {part: 1e3 * spent_s[part] / episodes for part in PARTS}
    episode_ms["other"] = 1e3 * wall / episodes - sum(episode_ms.values())
    episode_ms["total"] = 1e3 * wall / episodes
    demos_per_s = episodes / wall
    return {
        "profile": profile,
        "connector": connector,
        "episodes": episodes,
        "seed": seed,
        "success_rate": sum(r.success for r in results) / episodes,
        "sim_s_per_episode": sim_s / episodes,
        "realtime_factor": sim_s / spent_s["physics"],
        "episode_sim_rate": sim_s / wall,
        "demos_per_s_per_core": demos_per_s,
        "goal_demos_per_s_per_core": GOAL_DEMOS_PER_S_PER_CORE,
        "meets_goal": demos_per_s >= GOAL_DEMOS_PER_S_PER_CORE,
        "episode_ms": episode_ms,
        "episode_pct": {part: 100.0 * episode_ms[part] / episode_ms["total"] for part in (*PARTS, "other")},
        "bare_physics_ms_per_episode": 1e3 * bare_wall / episodes,
        "bare_physics_realtime_factor": sim_s / bare_wall,
        "ratio_vs_bare": bare_wall / wall,  # full episode sim rate / bare physics rate
    }


def table(f: dict) -> str:
    """The figures as text; the last column is each figure over its bare-physics counterpart."""
    bare_rtf, bare_ms = f["bare_physics_realtime_factor"], f["bare_physics_ms_per_episode"]
    rows = [
        ("bare physics real-time factor (baseline)", f"{bare_rtf:.1f}", "sim s / wall s", 1.0),
        ("physics real-time factor (in env, with F/T)", f"{f['realtime_factor']:.1f}", "sim s / wall s",
         f["realtime_factor"] / bare_rtf),
        ("full episode sim rate (all sensors)", f"{f['episode_sim_rate']:.1f}", "sim s / wall s",
         f["ratio_vs_bare"]),
        ("scripted demos per second per core", f"{f['demos_per_s_per_core']:.2f}",
         f"demos/s (goal >= {f['goal_demos_per_s_per_core']:g})", f["ratio_vs_bare"]),
    ]
    labels = {"physics": "physics + F/T", "render": "rendering (wrist camera)",
              "tactile": "tactile (both pads)", "other": "other (controller, noise, ...)", "total": "total"}
    for part, ms in f["episode_ms"].items():
        pct = f["episode_pct"].get(part, 100.0)
        rows.append((f"episode: {labels[part]}", f"{ms:.1f}", f"ms ({pct:4.1f} %)", ms / bare_ms))
    rows.append(("episode: bare physics (baseline)", f"{bare_ms:.1f}", "ms", 1.0))
    lines = format_table([(a, b, c, f"{r:.2f}x") for a, b, c, r in rows], ("figure", "value", "unit", "vs bare"))
    lines.append("")
    lines.append(f"{f['profile']} settings, {f['connector']}, {f['episodes']} episodes from seed {f['seed']}: "
                 f"success rate {f['success_rate']:.0%}, {f['sim_s_per_episode']:.2f} sim s per episode; goal "
                 f"{'met' if f['meets_goal'] else 'NOT met'}; all-sensor real-time factor "
                 f"{'>=' if f['episode_sim_rate'] >= GOAL_REALTIME_FACTOR else '<'} {GOAL_REALTIME_FACTOR:g}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20, help="timed episodes (default 20)")
    parser.add_argument("--connector", default="te_mini_umnl_6", help="connector name or spec path")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first timed episode")
    parser.add_argument("--profile", action="append", default=None,
                        help="'default' (SimConfig()) or a settings profile/file; repeat to compare in one run")
    parser.add_argument("--json", action="store_true", help="print one JSON object per profile instead of a table")
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error("--episodes must be at least 1")
    for profile in args.profile or ["default"]:
        figures = measure(args.connector, args.episodes, args.seed, profile)
        print(json.dumps(figures) if args.json else table(figures) + "\n", flush=True)


if __name__ == "__main__":
    main()
