"""The study's protocol: the connectors and policies it compares, its seeds, its stages."""

from __future__ import annotations

from pathlib import Path

from cdp_data import modalities
from cdp_data.paper_reference import connectors_of

# As the connector files' domain says, in the paper's order.
IN_DOMAIN = connectors_of("in")
OUT_OF_DOMAIN = connectors_of("out")
POLICIES = {name: s.modalities for name, s in modalities.MODALITY_SETS.items()}
VISION_DP, VISION_FORCE, CONTACTDP = modalities.VISION_DP.name, modalities.VISION_FORCE.name, modalities.CONTACTDP.name
EVAL_SEED = 100_000  # evaluation and fine-tuning seeds never meet the training demos' (0, 1, ...)
FINETUNE_SEED = 200_000
DAGGER_SEED = 400_000  # DAgger rollouts: apart from the demos', the evaluation's and the fine-tune recipe's
DAGGER_ROUND_SEEDS = 10_000  # round r rolls out from DAGGER_SEED + (r - 1) * DAGGER_ROUND_SEEDS
# The policies whose failures DAgger targets: those that sense contact, and jam (V cannot tell it is wedged).
DAGGER_POLICIES = (VISION_FORCE, CONTACTDP)
STAGES = ("demos", "dataset", "train", "eval", "zero_shot", "finetune", "force_ablation", "tactile_ablation",
          "replanning", "dagger", "results")
# The stages run once per training seed: those that train a policy or evaluate one. The demos, their dataset and
# the results are the study's.
SEEDED_STAGES = ("train", "eval", "zero_shot", "finetune", "force_ablation", "tactile_ablation", "replanning",
                 "dagger")
# Input ablations: stage -> (policy, the input zeroed at test time).
ABLATIONS = {"force_ablation": (VISION_FORCE, "force"), "tactile_ablation": (CONTACTDP, "tactile")}
PAPER_ACTION_STEPS = 8


def training_seed_root(root: Path, training_seed: int) -> Path:
    """Where a training seed's policies and their evaluations live: seed 0's in the study's directory itself (the
    layout of a study before it had training seeds), seed k's in training_seed<k>/ inside it."""
    return root if training_seed == 0 else root / f"training_seed{training_seed}"


def for_training_seed(name: str, training_seed: int) -> str:
    """A stage's or an evaluation's name for one training seed: seed 0's is the name itself, seed k's has the
    training_seed<k>/ of its directory before it ("eval/vision", "training_seed1/eval/vision"). stages.json records
    a stage's run for a seed by it."""
    return training_seed_root(Path(), training_seed).joinpath(name).as_posix()


def dagger_work(root: Path, name: str, round_: int) -> Path:
    """Where a DAgger round of a policy lives: the first in dagger/<policy>, later ones in round<r> inside it."""
    work = root / "dagger" / name
    return work if round_ == 1 else work / f"round{round_}"


def dagger_seed(round_: int) -> int:
    return DAGGER_SEED + (round_ - 1) * DAGGER_ROUND_SEEDS
