"""The study's protocol: the connectors and policies it compares, its seeds, its stages."""

from __future__ import annotations

from pathlib import Path

IN_DOMAIN = ("te_mini_umnl_6", "te_umnl_15", "te_mini_umnl_4")
OUT_OF_DOMAIN = ("te_micro_mnl_6_black", "molex_6", "usb_a")
POLICIES = {"vision": ("vision",), "vision+force": ("vision", "force"),
            "vision+force+tactile": ("vision", "force", "tactile")}
CONTACTDP = "vision+force+tactile"
LABELS = {"vision": "V", "vision+force": "V+F", "vision+force+tactile": "V+F+T"}  # the paper's Table I rows
METHOD = {"vision": "Vision-based DP", "vision+force": "V+F", "vision+force+tactile": "ContactDP"}
EVAL_SEED = 100_000  # evaluation and fine-tuning seeds never meet the training demos' (0, 1, ...)
FINETUNE_SEED = 200_000
DAGGER_SEED = 400_000  # DAgger rollouts: apart from the demos', the evaluation's and the fine-tune recipe's
DAGGER_ROUND_SEEDS = 10_000  # round r rolls out from DAGGER_SEED + (r - 1) * DAGGER_ROUND_SEEDS
# The policies whose failures DAgger targets: those that sense contact, and jam (V cannot tell it is wedged).
DAGGER_POLICIES = ("vision+force", CONTACTDP)
STAGES = ("demos", "dataset", "train", "eval", "zero_shot", "finetune", "force_ablation", "tactile_ablation",
          "replanning", "dagger", "results")
# Input ablations: stage -> (policy, the input zeroed at test time).
ABLATIONS = {"force_ablation": ("vision+force", "force"), "tactile_ablation": (CONTACTDP, "tactile")}
PAPER_ACTION_STEPS = 8
SHARD_RATE_HZ = 10.0  # shard rows per second: the policies' step rate


def dagger_work(root: Path, name: str, round_: int) -> Path:
    """Where a DAgger round of a policy lives: the first in dagger/<policy>, later ones in round<r> inside it."""
    work = root / "dagger" / name
    return work if round_ == 1 else work / f"round{round_}"


def dagger_seed(round_: int) -> int:
    return DAGGER_SEED + (round_ - 1) * DAGGER_ROUND_SEEDS
