"""The three disjoint seed ranges every episode seed belongs to — the one place they are written.

- training: episodes a policy learns from (scripted demos, fine-tune demos, DAgger rollouts);
- development: every choice and probe (settings, recipes, side runs, the main job's evaluation);
- test: the final study's evaluation only, never used to decide anything.

The studies published before these ranges existed (v6–v10) evaluated on seeds from 100 000, inside
today's training range; no policy trained on those seeds (see docs/study_history.md).
"""

from __future__ import annotations

TRAINING = range(0, 500_000)
DEVELOPMENT = range(500_000, 900_000)
TEST = range(900_000, 1_000_000)
RANGES = {"training": TRAINING, "development": DEVELOPMENT, "test": TEST}


def seed_range(seed: int) -> str:
    """The name of the range ``seed`` belongs to."""
    for name, seeds in RANGES.items():
        if seed in seeds:
            return name
    raise ValueError(f"seed {seed} is outside every range (0 to {TEST.stop - 1})")
