"""What touch and the wrench tell about the plug's in-hand pose change: linear probes on held-out episodes.

Run from the repository root (development seeds only, cdp_sim/seeds.py)::

    python benchmarks/sim_v2_probes.py                         # v2 settings, 60 probe episodes, a table
    python benchmarks/sim_v2_probes.py --profile default --json out.json

Each probe episode presses the grasped plug onto the socket and lets go again: down at 1 mm per step until the
F/T reads contact, then a random press (2-14 N on the compliant z axis, as far as the controller lets the
target lead) with a random lateral shove, then up and clear of the socket. At every step the in-hand pose
change since the grasp (the plug's position, in mm, and rotation vector, in degrees, in the gripper frame: the
simulator's truth) is regressed by ridge regression on (a) the tactile images' change since the first frame
(both pads, 8 x 8 x 3 mean pools each) and (b) the tared wrench. Probes are fitted on the first 2/3 of the
episodes and scored (R², over all six pose components, variance-weighted) on the rest, separately for steps in
contact and steps after contact has ended (the JSON also has each component's R²: dx, dy, dz, rx, ry, rz; none
where it barely varies). Features are standardized on the training steps; the ridge weight is fixed (1.0).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from cdp_sim.config import SimConfig, load_sim_config
from cdp_sim.env import InsertionEnv
from cdp_sim.seeds import DEVELOPMENT

POOL = 8
RIDGE = 1.0
MIN_COMPONENT_STD = 0.01  # mm or degrees: a component that varies less has no R² of its own
PRESS_STEPS = 16  # long enough for v2's target to reach a 14 N press at 1 mm per step
CLEAR_STEPS = 10  # steps after contact has ended
SEED_OFFSET = 200_000  # probe episodes keep clear of the demo measurements' seeds


def _quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def in_hand_change(reset: dict, now: dict) -> np.ndarray:
    """(dx, dy, dz) in mm and the rotation vector in degrees of the plug in the gripper since ``reset``."""
    dpos = 1e3 * (np.array(now["plug_in_gripper_m"]) - reset["plug_in_gripper_m"])
    rel = _quat_mul(_quat_conj(np.array(reset["plug_in_gripper_quat_wxyz"])),
                    np.array(now["plug_in_gripper_quat_wxyz"]))
    rel *= np.sign(rel[0]) or 1.0
    return np.concatenate([dpos, np.degrees(2 * rel[1:])])


def tactile_features(obs: dict, first: dict) -> np.ndarray:
    parts = []
    for side in ("left", "right"):
        diff = obs[f"tactile_{side}"].astype(np.float32) - first[f"tactile_{side}"].astype(np.float32)
        parts.append(cv2.resize(diff, (POOL, POOL), interpolation=cv2.INTER_AREA).ravel())
    return np.concatenate(parts)


def probe_episode(env: InsertionEnv, seed: int) -> list[dict]:
    """Steps of one press-and-lift episode: features, target and whether the plug touched the socket."""
    rng = np.random.default_rng([seed, 26])
    obs, info = env.reset(seed=seed)
    first, reset_truth = obs, info["privileged"]
    press_m = rng.uniform(2.0, 14.0) / env.cfg.controller.stiffness_z_n_per_m
    shove = rng.uniform(-0.0004, 0.0004, 2)
    steps, phase, held, clear = [], "down", 0, 0
    for _ in range(150):
        tcp = obs["tcp_pos"].astype(float)
        if phase == "down" and obs["wrench"][2] > 0.8:
            phase = "press"
        action = np.zeros(3)
        if phase == "down":
            action[2] = -0.001
        elif phase == "press":
            action[:2] = shove if held < 4 else 0.0
            action[2] = (tcp[2] - press_m) - obs["target_pos"][2]
            held += 1
            phase = "lift" if held >= PRESS_STEPS else phase
        else:  # up: the target first, then the hand, until it has been clear of the socket a while
            action[2] = tcp[2] + 0.002 - obs["target_pos"][2]
        limit = env.cfg.controller.max_increment_m
        obs, _, terminated, truncated, info = env.step(np.clip(action, -limit, limit))
        steps.append({"tactile": tactile_features(obs, first), "wrench": obs["wrench"].astype(float),
                      "target": in_hand_change(reset_truth, info["privileged"]),
                      "contact": bool(env.data.ncon), "after": phase == "lift" and not env.data.ncon})
        clear += steps[-1]["after"]
        if terminated or truncated or clear >= CLEAR_STEPS:
            break
    return steps


def _ridge(x: np.ndarray, y: np.ndarray):
    mean, std = x.mean(0), x.std(0) + 1e-6
    z = (x - mean) / std
    z1 = np.hstack([z, np.ones((len(z), 1))])
    reg = RIDGE * np.eye(z1.shape[1])
    reg[-1, -1] = 0.0
    w = np.linalg.solve(z1.T @ z1 + reg, z1.T @ y)
    return lambda q: np.hstack([(q - mean) / std, np.ones((len(q), 1))]) @ w


def r2(pred: np.ndarray, y: np.ndarray) -> float:
    return float(1.0 - ((pred - y) ** 2).sum() / max(((y - y.mean(0)) ** 2).sum(), 1e-12))


def measure(profile: str, episodes: int, seed: int) -> dict:
    cfg = SimConfig() if profile == "default" else load_sim_config(profile)
    env = InsertionEnv("te_mini_umnl_6", cfg)
    try:
        runs, penetration_um, wall_um = [], [], []
        for i in range(episodes):
            runs.append(probe_episode(env, seed + i))
            penetration_um.append(1e6 * env._max_penetration_m)
            wall_um.append(1e6 * env._max_wall_penetration_m)
        limit_um = 0.2 * env.spec_connector.clearance_mm * 1e3
    finally:
        env.close()
    split = (2 * episodes) // 3
    train = [s for run in runs[:split] for s in run]
    test = [s for run in runs[split:] for s in run]
    y_train = np.array([s["target"] for s in train])
    figures = {"profile": profile, "episodes": episodes, "seed": seed, "train_episodes": split,
               "test_steps_contact": sum(s["contact"] for s in test), "test_steps_after": sum(s["after"] for s in test),
               # The presses are policy-level forces on the socket: how deep contacts sank in under them.
               "penetration_um_median": float(np.median(penetration_um)), "penetration_um_max": max(penetration_um),
               "wall_penetration_um_max": max(wall_um), "penetration_limit_um": limit_um,
               "over_limit": sum(p > limit_um for p in penetration_um)}
    for subset in ("contact", "after"):
        rows = [s for s in test if s[subset]]
        y = np.array([s["target"] for s in rows])
        figures[f"target_std_{subset}"] = y.std(0).round(4).tolist()
        for features in ("tactile", "wrench"):
            predict = _ridge(np.array([s[features] for s in train]), y_train)
            pred = predict(np.array([s[features] for s in rows]))
            figures[f"r2_{features}_{subset}"] = r2(pred, y)
            figures[f"r2_{features}_{subset}_per_component"] = [
                round(r2(pred[:, [k]], y[:, [k]]), 3) if y[:, k].std() >= MIN_COMPONENT_STD else None
                for k in range(y.shape[1])]
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default="v2", help="'default' (SimConfig()) or a settings profile/file")
    parser.add_argument("--episodes", type=int, default=60)
    parser.add_argument("--seed", type=int, default=DEVELOPMENT.start + SEED_OFFSET)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if args.seed not in DEVELOPMENT or args.seed + args.episodes - 1 not in DEVELOPMENT:
        parser.error("--seed: probes run on development seeds only (cdp_sim/seeds.py)")
    figures = measure(args.profile, args.episodes, args.seed)
    for subset, label in (("contact", "during contact"), ("after", "after contact ends")):
        print(f"{label:>20}: R² tactile {figures[f'r2_tactile_{subset}']:6.3f}   R² wrench "
              f"{figures[f'r2_wrench_{subset}']:6.3f}   ({figures[f'test_steps_{subset}']} held-out steps; "
              f"pose-change std {figures[f'target_std_{subset}']})")
    print(f"{'penetration':>20}: median {figures['penetration_um_median']:.1f} µm, max "
          f"{figures['penetration_um_max']:.1f} µm (walls {figures['wall_penetration_um_max']:.1f} µm); "
          f"{figures['over_limit']} episodes over 0.2 x clearance ({figures['penetration_limit_um']:.0f} µm)")
    print(f"{args.profile} settings, te_mini_umnl_6, {args.episodes} episodes from seed {args.seed}")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
