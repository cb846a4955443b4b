"""cdp_sim — MuJoCo simulation of tight-tolerance connector insertion."""

import os

# Offscreen rendering on a headless CPU machine; must be chosen before mujoco creates a context.
os.environ.setdefault("MUJOCO_GL", "egl")
