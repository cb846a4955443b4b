"""cdp_sim — MuJoCo simulation of tight-tolerance connector insertion."""

import os

# Offscreen rendering on a headless CPU machine; must be chosen before mujoco creates a context.
os.environ.setdefault("MUJOCO_GL", "egl")

from cdp_sim.registration import register_envs  # noqa: E402  (after MUJOCO_GL)

register_envs()  # gymnasium.make("contactdp/Insertion-v0") once cdp_sim is imported
