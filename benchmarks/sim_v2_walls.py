"""How far the plug sinks into the socket's walls under policy-level lateral loads: a shove probe.

Run from the repository root (development seeds only, cdp_sim/seeds.py)::

    python benchmarks/sim_v2_walls.py                      # v2 against v2 with v1's physics step, a table
    python benchmarks/sim_v2_walls.py --episodes 4 --json out.json

Each probe runs the scripted v2 demonstrator until the plug's tip is 0.3 mm (even seeds: just past the chamfer)
or 1.2 mm (odd seeds) into the socket, then moves the controller's target sideways, in a direction drawn from
the seed, by 1, 2, 4 or 6 mm at the profile's step limit and holds it there: the wrist's lateral force rises to
what a policy pushing against a wall reaches (up to and past the 15 N guard, which the probe lifts, as it does
the safety box). Recorded per probe: the deepest plug-socket contact whose normal is within 60° of horizontal
(over every physics step, as rollouts record it, and at the end of each policy step, where impacts have
settled) and the peak lateral force at the wrist. The baseline is the same profile with v1's physics step and
contact time constant (0.5 ms / 1 ms), so the table shows what the finer step buys; ratio = baseline / profile.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
from _table import format_table

from cdp_sim.config import PhysicsConfig, SimConfig, load_sim_config
from cdp_sim.demonstrator import make_scripted_driver
from cdp_sim.env import InsertionEnv
from cdp_sim.seeds import DEVELOPMENT

CONNECTOR = "te_mini_umnl_6"
DEPTHS_M = (0.0003, 0.0012)
SHOVES_M = (0.001, 0.002, 0.004, 0.006)
HOLD_STEPS = 12
SEED_OFFSET = 250_000  # clear of the other v2 measurements' seeds


def probe_config(cfg: SimConfig) -> SimConfig:
    return dataclasses.replace(cfg, task=dataclasses.replace(cfg.task, lateral_force_limit_n=float("inf"),
                                                             safety_xy_m=0.02))


def v1_step(cfg: SimConfig) -> SimConfig:
    v1 = PhysicsConfig()
    return dataclasses.replace(cfg, physics=dataclasses.replace(cfg.physics, dt_s=v1.dt_s,
                                                                solref_timeconst_s=v1.solref_timeconst_s))


def _wall_depth_now(env: InsertionEnv) -> float:
    contacts, n = env.data.contact, env.data.ncon
    lateral = [-contacts[i].dist for i in range(n) if abs(contacts[i].frame[2]) < 0.5]
    return max(lateral, default=0.0)


def shove(env: InsertionEnv, seed: int, depth_m: float, shove_m: float) -> dict | None:
    """One probe; None where the demonstrator's episode ended before the tip reached ``depth_m``."""
    obs, info = env.reset(seed=seed)
    demonstrator = make_scripted_driver(env, "v2")
    demonstrator.reset(obs, info)
    while -info["privileged"]["plug_tip_m"][2] < depth_m:
        obs, _, terminated, truncated, info = env.step(demonstrator.act(obs, info).action)
        if terminated or truncated:
            return None
    env._max_wall_penetration_m = 0.0  # from the shove on
    angle = np.random.default_rng([seed, 27]).uniform(0.0, 2 * np.pi)
    direction = np.array([np.cos(angle), np.sin(angle), 0.0])
    limit, moved, settled_m, peak_n = env.cfg.controller.max_increment_m, 0.0, 0.0, 0.0
    for _ in range(HOLD_STEPS):
        increment = min(limit, shove_m - moved)
        moved += increment
        obs, _, terminated, truncated, info = env.step(increment * direction)
        peak_n = max(peak_n, float(np.hypot(*info["wrench_samples"][:, :2].T).max()))
        settled_m = max(settled_m, _wall_depth_now(env))
        if terminated or truncated:
            break
    return {"seed": seed, "depth_mm": 1e3 * depth_m, "shove_mm": 1e3 * shove_m, "peak_lateral_n": peak_n,
            "wall_um": 1e6 * env._max_wall_penetration_m, "wall_settled_um": 1e6 * settled_m}


def measure(cfg: SimConfig, episodes: int, seed: int) -> dict:
    """The probes' figures under ``cfg`` (its guard and safety box lifted for the probes)."""
    env = InsertionEnv(CONNECTOR, probe_config(cfg))
    try:
        probes = [p for i in range(episodes) for s in SHOVES_M
                  if (p := shove(env, seed + i, DEPTHS_M[(seed + i) % 2], s)) is not None]
        limit_um = 0.2 * env.spec_connector.clearance_mm * 1e3
    finally:
        env.close()
    force = np.array([p["peak_lateral_n"] for p in probes])
    wall = np.array([p["wall_um"] for p in probes])
    settled = np.array([p["wall_settled_um"] for p in probes])
    # A rollout ends at the lateral-force guard, so what counts is the penetration of probes that stayed under it.
    guarded = force <= cfg.task.lateral_force_limit_n
    return {"probes": len(probes), "limit_um": limit_um, "guard_n": cfg.task.lateral_force_limit_n,
            "probes_under_guard": int(guarded.sum()), "wall_um_median": float(np.median(wall)),
            "wall_um_max_under_guard": float(wall[guarded].max()), "wall_um_max": float(wall.max()),
            "wall_settled_um_max": float(settled.max()),
            # Least squares through the origin: µm of wall penetration per newton at the wrist.
            "um_per_n": float(force @ wall / (force @ force)), "peak_lateral_n_max": float(force.max()),
            "over_limit_under_guard": int((wall[guarded] > limit_um).sum()), "rows": probes}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default="v2", help="a settings profile or file (default v2)")
    parser.add_argument("--episodes", type=int, default=12, help="seeds; each is shoved four times")
    parser.add_argument("--seed", type=int, default=DEVELOPMENT.start + SEED_OFFSET)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this file")
    args = parser.parse_args()
    if args.seed not in DEVELOPMENT or args.seed + args.episodes - 1 not in DEVELOPMENT:
        parser.error("--seed: probes run on development seeds only (cdp_sim/seeds.py)")
    cfg = load_sim_config(args.profile)
    figures = {"profile": args.profile, "connector": CONNECTOR, "episodes": args.episodes, "seed": args.seed,
               "dt_s": cfg.physics.dt_s, "solref_timeconst_s": cfg.physics.solref_timeconst_s,
               "profile_figures": measure(cfg, args.episodes, args.seed),
               "baseline_figures": measure(v1_step(cfg), args.episodes, args.seed)}
    new, old = figures["profile_figures"], figures["baseline_figures"]

    def row(label: str, key: str, unit: str, fmt: str = ".1f") -> tuple[str, str, str, str]:
        ratio = f"{old[key] / new[key]:.2f}x" if new[key] else "-"
        return label, f"{new[key]:{fmt}} (baseline {old[key]:{fmt}})", unit, ratio

    guard = f"{new['guard_n']:g} N"
    rows = [row("wall penetration, median", "wall_um_median", "µm"),
            row(f"max, probes under the {guard} guard", "wall_um_max_under_guard", "µm"),
            row("max, all probes", "wall_um_max", "µm"),
            row("settled at a step's end, max", "wall_settled_um_max", "µm"),
            row("per newton of lateral load", "um_per_n", "µm/N", ".2f"),
            row("peak lateral force, max", "peak_lateral_n_max", "N"),
            ("under the guard, over 0.2 x clearance",
             f"{new['over_limit_under_guard']}/{new['probes_under_guard']} "
             f"(baseline {old['over_limit_under_guard']}/{old['probes_under_guard']})",
             f"> {new['limit_um']:.0f} µm", "")]
    print("\n".join(format_table(rows)))
    print(f"{args.profile} ({cfg.physics.dt_s * 1e3:g} ms step, {cfg.physics.solref_timeconst_s * 1e3:g} ms contacts) "
          f"against the baseline with v1's 0.5 / 1 ms, {CONNECTOR}, {args.episodes} seeds from {args.seed}")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
