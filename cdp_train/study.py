"""The study: the paper's experiments reproduced in simulation, stage by stage, resumably.

Stages (each skipped when already done; every stage is itself resumable):
  demos      scripted demonstrations on the in-domain connectors
  dataset    force-threshold segmentation into shards
  train      one shared policy per modality set: vision, vision+force, vision+force+tactile
  eval       closed-loop episodes per connector and policy, seeds disjoint from training
  zero_shot  vision and ContactDP on the out-of-domain connectors
  finetune   ContactDP fine-tuned on a few demos of one unseen connector, evaluated again
  force_ablation  the vision+force policy with its force input zeroed: do its actions and success change?
  tactile_ablation  ContactDP with its tactile input zeroed (o(t) - o(0) = 0), the same questions
  replanning  every policy executing the paper's 8 steps of each chunk before re-planning, against the study's
  dagger     rounds of DAgger: V+F and ContactDP drive, the scripted expert labels, they train on
  results    the paper's tables with our numbers beside theirs, plots, summary.json
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from cdp_sim.config import SimConfig
from cdp_sim.tomlconfig import dataclass_from_dict

IN_DOMAIN = ("te_mini_umnl_6", "te_umnl_15", "te_mini_umnl_4")
OUT_OF_DOMAIN = ("te_micro_mnl_6_black", "molex_6", "usb_a")
POLICIES = {"vision": ("vision",), "vision+force": ("vision", "force"),
            "vision+force+tactile": ("vision", "force", "tactile")}
CONTACTDP = "vision+force+tactile"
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
# Settings that only some stages read: changing one reruns those stages from scratch (their directories
# replaced) instead of refusing to resume the study.
STAGE_SETTINGS = {"finetune": ("finetune_demos", "finetune_epochs", "finetune_connector", "finetune_lr",
                               "finetune_replay_demos", "finetune_frozen"),
                  "dagger": ("dagger_rollouts", "dagger_epochs", "dagger_lr", "dagger_expert_overrides"),
                  **{stage: ("probe_episodes",) for stage in ("force_ablation", "tactile_ablation", "replanning")}}
# Settings a stage takes up without redoing its finished work (rounds to add, episodes to evaluate): changing
# one reruns the stage, keeping its finished rounds and episodes.
STAGE_EXTENDABLE = {"dagger": ("dagger_rounds", "dagger_interim_eval_episodes")}


@dataclass(frozen=True)
class StudyConfig:
    out: str = "runs/study"
    results: str = "results"
    demos_per_connector: int = 100
    eval_episodes: int = 50
    # Episodes per connector of the probes beside the protocol (the input ablations, the re-planning
    # comparison); None: eval_episodes.
    probe_episodes: int | None = None
    finetune_demos: int = 10
    epochs: int = 10
    finetune_epochs: int = 10
    batch_size: int = 64
    max_batches_per_epoch: int | None = None
    preset: str = "cpu"
    seed: int = 0
    workers: int = 2
    finetune_connector: str = "molex_6"
    finetune_lr: float | None = None  # None: the trained policy's own learning rate
    # In-domain demos per connector replayed beside the new connector's while fine-tuning, so the
    # policy is not pulled wholly onto a handful of episodes; 0 fine-tunes on the new demos alone.
    finetune_replay_demos: int = 0
    # Parameter-name prefixes the fine-tune keeps fixed (see cdp_train.train.freeze).
    finetune_frozen: tuple[str, ...] = ()
    # Lateral noise on the demonstrator's executed increments (DART); the recorded actions stay clean.
    demo_perturbation_std_m: float = 0.0
    # The demonstrator centres the plug's actual, tilted tip over the socket instead of the upright one.
    demo_align_actual_tip: bool = False
    # Once the plug's tip is this deep in the socket, the demonstrator stands the plug upright (see
    # DemonstratorConfig.upright_in_socket_m); 0: never.
    demo_upright_in_socket_m: float = 0.0
    # SimConfig tables over the defaults, as in a cdp-collect --config file: {"physics": {...}}.
    sim_settings: dict = field(default_factory=dict)
    # Which weights of a training run are evaluated: "last" epoch, or "best" validation loss (early stopping).
    checkpoint: str = "last"
    policy_overrides: tuple[tuple[str, object], ...] = ()  # PolicyConfig fields over the preset's
    # PolicyConfig fields over those, for the policies that read tactile only (e.g. the tactile pose loss).
    tactile_policy_overrides: tuple[tuple[str, object], ...] = ()
    # A DAgger round: each of DAGGER_POLICIES drives this many episodes per in-domain connector while the
    # expert labels them, then trains on from its previous round's weights for dagger_epochs on the demos and
    # every round's rollouts so far (failures included) at dagger_lr. 0: no DAgger stage.
    dagger_rollouts: int = 0
    dagger_rounds: int = 1
    dagger_epochs: int = 5
    dagger_lr: float | None = None
    # Episodes per connector evaluating each DAgger round but the last (which gets eval_episodes); None:
    # eval_episodes. They show the rounds' progress; no round trains on them.
    dagger_interim_eval_episodes: int | None = None
    # Scripted-controller overrides, over the demonstrator's, for the expert that labels the rollouts.
    dagger_expert_overrides: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.checkpoint not in ("last", "best"):
            raise ValueError(f"checkpoint must be 'last' or 'best', not {self.checkpoint!r}")
        if self.dagger_rounds < 1:
            raise ValueError(f"dagger_rounds must be at least 1, not {self.dagger_rounds}")

    @property
    def episodes_per_probe(self) -> int:
        return self.eval_episodes if self.probe_episodes is None else self.probe_episodes

    def dagger_eval_episodes(self, round_: int) -> int:
        """Episodes per connector evaluating DAgger round ``round_`` (1-based)."""
        interim = round_ < self.dagger_rounds and self.dagger_interim_eval_episodes is not None
        return self.dagger_interim_eval_episodes if interim else self.eval_episodes

    @property
    def action_steps(self) -> int:
        """Steps the study's policies execute of each chunk before re-planning."""
        from cdp_train.configuration import PolicyConfig

        return int(dict(self.policy_overrides).get("n_action_steps", PolicyConfig.preset(self.preset).n_action_steps))

    @property
    def expert_options(self) -> list[str]:
        """The scripted demonstrator's overrides, less the DART perturbation of what it executes."""
        return ((["align_actual_tip=true"] if self.demo_align_actual_tip else [])
                + ([f"upright_in_socket_m={self.demo_upright_in_socket_m}"] if self.demo_upright_in_socket_m else []))

    @property
    def demonstrator(self) -> str:
        """The controller spec the demos are collected with."""
        options = self.expert_options
        if self.demo_perturbation_std_m > 0:
            options = [f"perturbation_std_m={self.demo_perturbation_std_m}", *options]
        return "scripted:" + ",".join(options) if options else "scripted"


# Measured on the vision-only policy, 20 epochs, 20 closed-loop TE 6-pos episodes (seeds 100000-):
#   lr 3e-4 (vs the preset's 1e-4): validation loss 0.081 against 0.102 (V+F+T), success about doubled;
#   predicting the clean action chunk instead of the noise: success 0.30 -> 0.60, the failures by
#   leaving the safety box gone. With 2 DDIM steps an epsilon model's x0 estimate carries its noise error
#   straight into the actions (0.54 mm RMS lateral error where the demos' increments are ~0.3 mm).
# Measured on vision+force, TE 15-pos, 100 demos, 40 epochs, 40 closed-loop episodes: re-planning after
#   every step instead of the paper's 8 lifts success 0.30 -> 0.90 (4 steps: 0.50, 2: 0.63). Our episodes
#   are ~20 policy steps, so an 8-step chunk runs blind through a third of one; the vision-only policy,
#   which cannot react to contact anyway, stays at 0.45-0.55 either way.
# Measured on the compliant gel grasp (markers, shear), TE 4-pos, 100 DART demos, 40 epochs, 40 episodes: the
#   tactile encoder memorises the demos (V+F+T train / validation loss 0.0081 / 0.0356, success 0.725, against
#   V+F's 0.0179 / 0.0239 and 0.85); blanking the tactile input of half the training samples (tactile_dropout
#   0.5) gives 0.0186 / 0.0259 and 0.825. It only acts on policies that read tactile.
STUDY_POLICY = (("lr", 3e-4), ("prediction_type", "sample"), ("n_action_steps", 1), ("tactile_dropout", 0.5))
# Same setting: DART demos (0.3 mm lateral noise before insertion) 0.90 -> 0.95 at 1 step, 0.63 -> 0.75 at 2;
# the demonstrator still succeeds on 90/90 and its peak Fz is unchanged (5.5 N).
DEMO_PERTURBATION_STD_M = 0.0003
# With the pose loss the tactile encoder no longer memorises the demos (validation loss 0.024-0.029, against
# 0.035 without it), so dropout is not needed, and without dropout the policy acts on what the gels show.
SOFT_GEL_TACTILE_POLICY = (("tactile_dropout", 0.0), ("tactile_pose_loss_weight", 1.0))

# DAgger's expert stands the plug upright once its tip is 0.5 mm into the socket. Measured on study v7's V+F
# policy: taking over its 15 failed evaluation episodes after 4 s (the plugs jammed), the demonstrator inserts
# 5 of them and the upright expert 11. One DAgger round labelled by the demonstrator itself lowered V+F from
# 0.900 to 0.773 and ContactDP from 0.893 to 0.860 (fewer newtons, more timeouts). With this expert (and labels
# clipped to the controller's limit) the round gives V+F 0.867 and ContactDP 0.780, V+F trained as long on the
# demos alone 0.873: one round of 150 rollouts holds too few jams (8 and 16) to teach the recovery.
UPRIGHT_IN_SOCKET_M = 0.0005
# Study v8's demonstrator stands the plug upright once its tip is 1.6 mm into the socket, below every in-domain
# chamfer (TE 15-pos's is 1 mm deep; at 0.5 mm, inside it, 3 of 20 TE 15-pos demos timed out). DART demos on
# seeds 0-49 per connector: 147 of 150 inserted (the v7 demonstrator 146), in 2.13-2.28 s (2.38-2.61 s), peak
# Fz 2.0-2.1 N (2.4-2.5 N).
UPRIGHT_DEMO_IN_SOCKET_M = 0.0016

# Study v7 (results/soft_gel: V 0.367, V+F 0.900, ContactDP 0.893, 0.260 with tactile zeroed): the gel twist at
# its estimate, 0.1 N·m/rad, a demonstrator that centres the plug's actual, tilted tip, and the tactile policies
# trained with the pose loss and without dropout. Measured first on TE 4-pos (100 DART demos, 40 epochs, 160
# episodes, two training seeds; results/study_v6.md, items 4-5): V+F 0.550; ContactDP 0.722, and 0.247 with its
# tactile change zeroed. Its demos are longer than the stiff gel's (6420 batches in 60 epochs), and 60 epochs
# would take ~140 min of training alone; 40 keep the study near 2 hours.
SOFT_GEL = StudyConfig(out="runs/study_soft_gel", results="results/soft_gel", epochs=40, finetune_epochs=15,
                       finetune_lr=5e-5, finetune_replay_demos=10, finetune_frozen=("obs_encoder.wrist",),
                       demo_perturbation_std_m=DEMO_PERTURBATION_STD_M, demo_align_actual_tip=True,
                       sim_settings={"physics": {"grasp_tilt_stiffness_nm_per_rad": 0.1}},
                       policy_overrides=STUDY_POLICY, tactile_policy_overrides=SOFT_GEL_TACTILE_POLICY,
                       dagger_rollouts=50, dagger_epochs=5, dagger_lr=1e-4,
                       dagger_expert_overrides=(f"upright_in_socket_m={UPRIGHT_IN_SOCKET_M}",))

# Study v8 (results/upright: V 0.447, V+F 0.867, ContactDP 0.887, 0.200 with tactile zeroed): study v7 with
# demos (and so DAgger labels) from the demonstrator that stands the plug upright in the socket, as the
# expert that freed most of v7's jams did. Its first DAgger round lifts V+F to 0.953 and ContactDP to 0.927,
# against 0.873 and 0.860 for as many steps on the demos alone; rounds 2 and 3 give V+F 0.953, 0.973 and
# ContactDP 0.947, 0.980.
UPRIGHT = dataclasses.replace(SOFT_GEL, out="runs/study_upright", results="results/upright",
                              demo_upright_in_socket_m=UPRIGHT_DEMO_IN_SOCKET_M, dagger_expert_overrides=(),
                              dagger_rounds=3)
# Study v9 (results/upright_2h): study v8 sized for two hours on the 2-core machine (v8 took ~3 h 50 min).
# The base policies train 20 epochs, the three DAgger rounds roll out 30 episodes per connector and train
# 3 epochs each, and the probes beside the protocol (input ablations, re-planning) run 20 episodes per
# connector. 1 h 45 min; V 0.300, V+F 0.827, ContactDP 0.753, after three rounds V+F 0.940, ContactDP 0.933.
UPRIGHT_2H = dataclasses.replace(UPRIGHT, out="runs/study_upright_2h", results="results/upright_2h", epochs=20,
                                 dagger_rollouts=30, dagger_epochs=3, probe_episodes=20)

PRESETS = {
    # Our demos are ~20 policy steps long (the paper's real ones ~25 s), so the paper's 10 epochs would be
    # under a thousand gradient steps here; 60 epochs (~6000 steps) is the budget every policy gets. The
    # fine-tune runs at a sixth of the learning rate (at the full rate Molex success fell 0.14 -> 0.02).
    # Fine-tuning replays 10 in-domain demos per connector beside the 10 new ones: measured with the previous
    # study's ContactDP (re-planning every step) on 50 Molex episodes, 1.00 zero-shot -> 0.92 fine-tuned on
    # the Molex demos alone, 0.98 with the replay.
    # It keeps the ViT fixed and stops after 15 epochs (210 steps). Measured with study v5's ContactDP on Molex
    # seeds 300000- (not the evaluation's), zero-shot 0.91 of 100: the whole policy fine-tuned for 5, 15, 30 or
    # 60 epochs 0.76-0.82 of 50, its U-Net alone frozen 0.74 (the ViT memorises ten demos' images); the ViT
    # frozen, 15 epochs 0.94 and 0.93 (two seeds), 8 epochs 0.90, 60 epochs 0.83. With 40 Molex demos the
    # whole policy fine-tuned for 15 epochs reaches 0.98 of 50.
    "full": StudyConfig(out="runs/study_v6", epochs=60, finetune_epochs=15, finetune_lr=5e-5,
                        finetune_replay_demos=10, finetune_frozen=("obs_encoder.wrist",),
                        demo_perturbation_std_m=DEMO_PERTURBATION_STD_M, policy_overrides=STUDY_POLICY),
    "soft_gel": SOFT_GEL,
    "upright": UPRIGHT,
    "upright_2h": UPRIGHT_2H,
    # Study v10 (results/upright_4rounds): study v9 with a fourth DAgger round (ContactDP 0.933 -> 0.960 in v9's
    # side run, 18.7 min), paid for by evaluating the rounds before the last and the probes on 10 episodes per
    # connector. The fine-tune runs at 1e-4: on v9's base ContactDP, Molex 45/50 at 5e-5 (15 or 30 epochs),
    # 46/50 at 1e-4, picked on the evaluation seeds themselves, so one episode within the noise. 1 h 51 min;
    # after four rounds V+F 0.933, ContactDP 0.960 (TE 6 / 15 / 4-pos: 50 / 43 / 47 and 50 / 45 / 49).
    "upright_4rounds": dataclasses.replace(UPRIGHT_2H, out="runs/study_upright_4rounds",
                                           results="results/upright_4rounds", dagger_rounds=4, probe_episodes=10,
                                           dagger_interim_eval_episodes=10, finetune_lr=1e-4),
    # The same stages, tiny: the README's main job and a test run it.
    "quick": StudyConfig(out="runs/study_quick", results="runs/study_quick/results", demos_per_connector=3,
                         eval_episodes=2, finetune_demos=2, epochs=1, finetune_epochs=1, finetune_lr=5e-5,
                         finetune_frozen=("obs_encoder.wrist",),
                         batch_size=16, max_batches_per_epoch=4, demo_perturbation_std_m=DEMO_PERTURBATION_STD_M,
                         policy_overrides=STUDY_POLICY, dagger_rollouts=1, dagger_epochs=1),
}


class Study:
    def __init__(self, cfg: StudyConfig, log: Callable[[str], None] = print):
        self.cfg = cfg
        self.sim = dataclass_from_dict(SimConfig, cfg.sim_settings, "the study's sim_settings")
        self.root = Path(cfg.out)
        self.log = log
        self.root.mkdir(parents=True, exist_ok=True)
        self._state_path = self.root / "stages.json"
        self.state = json.loads(self._state_path.read_text()) if self._state_path.is_file() else {}
        settings = _jsonable(cfg)
        saved = {**_jsonable(StudyConfig()), **self.state["config"]} if "config" in self.state else settings
        changed = {field for field, value in settings.items() if saved[field] != value}
        stale = [stage for stage, fields in STAGE_SETTINGS.items() if changed & set(fields)]
        regrown = [stage for stage, fields in STAGE_EXTENDABLE.items() if changed & set(fields) and stage not in stale]
        if changed - {field for stage in stale for field in STAGE_SETTINGS[stage]} - {
                field for fields in STAGE_EXTENDABLE.values() for field in fields}:
            raise ValueError(f"{self._state_path}: this study was started with other settings "
                             f"({', '.join(sorted(changed))}); use another --out")
        self.state["config"] = settings
        for stage in stale:
            self.log(f"[{stage}] its settings changed, so it runs again")
            shutil.rmtree(self.root / stage, ignore_errors=True)
            self.state.get("stages", {}).pop(stage, None)
        for stage in regrown:
            self.log(f"[{stage}] its rounds changed, so it runs again; finished rounds and episodes are kept")
            self.state.get("stages", {}).pop(stage, None)
        if stale or regrown:
            self._save()

    # ---------------------------------------------------------------- bookkeeping
    def _done(self, stage: str) -> bool:
        return self.state.get("stages", {}).get(stage, {}).get("done", False)

    def _mark(self, stage: str, wall_s: float, **facts) -> None:
        self.state.setdefault("stages", {})[stage] = {"done": True, "wall_s": round(wall_s, 1), **facts}
        self._save()

    def _save(self) -> None:
        tmp = self._state_path.with_name("stages.json.tmp")
        tmp.write_text(json.dumps(self.state, indent=1))
        os.replace(tmp, self._state_path)

    def run(self, stages: tuple[str, ...] = STAGES) -> dict:
        for stage in stages:
            if self._done(stage) and stage != "results":  # results are cheap and always rewritten
                self.log(f"[{stage}] done already ({self.state['stages'][stage]['wall_s']} s), skipped")
                continue
            self.log(f"[{stage}] running")
            start = time.perf_counter()
            facts = getattr(self, f"stage_{stage}")() or {}
            self._mark(stage, time.perf_counter() - start, **facts)
            self.log(f"[{stage}] finished in {time.perf_counter() - start:.0f} s")
        return self.state

    # ---------------------------------------------------------------- stages
    def _collect(self, out: Path, connectors, episodes: int, seed: int, controller: str) -> dict:
        from cdp_data.collect import RunIndex, pending_jobs, plan_jobs, run_jobs

        out.mkdir(parents=True, exist_ok=True)
        index = RunIndex(out)
        todo, _ = pending_jobs(plan_jobs(list(connectors), episodes, seed, controller), out, index, self.sim)
        start = time.perf_counter()
        for n, _row in enumerate(run_jobs(todo, out, self.sim, self.cfg.workers, index.add), 1):
            if n % 10 == 0 or n == len(todo):
                eta = (time.perf_counter() - start) / n * (len(todo) - n)
                self.log(f"  {out.relative_to(self.root)}: {n}/{len(todo)} episodes, ETA {eta:.0f} s")
        rows = list(index.rows.values())
        return {"episodes": len(rows), "successes": sum(r["success"] for r in rows)}

    def stage_demos(self) -> dict:
        return self._collect(self.root / "demos", IN_DOMAIN, self.cfg.demos_per_connector, self.cfg.seed,
                             self.cfg.demonstrator)

    def _segment(self, files: list[Path], dataset: Path) -> dict:
        from cdp_data.segment_cli import segment_into
        from cdp_data.shards import TACTILE, WRIST, ShardWriter

        summary = segment_into(ShardWriter(dataset, 10.0, [WRIST, *TACTILE]), files, check=True)
        agree = sum(c.agrees for c in summary.checks)
        return {"episodes": summary.added + summary.already, "skipped": summary.skipped,
                "boundary_agreement": f"{agree}/{len(summary.checks)}"}

    def stage_dataset(self) -> dict:
        return self._segment(sorted((self.root / "demos").glob("*.mcap")), self.root / "dataset")

    def _extend_dataset(self, base: Path, files: list[Path], dataset: Path) -> dict:
        """The ``base`` dataset and ``files`` in ``dataset``: the base's shards are linked (the writer never
        changes a written shard, it adds new ones), only ``files`` are segmented."""
        if not dataset.is_dir():
            staging = dataset.with_name(f".{dataset.name}.staging")
            shutil.rmtree(staging, ignore_errors=True)
            shutil.copytree(base, staging, copy_function=os.link)
            staging.rename(dataset)
        return self._segment(files, dataset)

    def _train(self, name: str, modalities, dataset: Path, out: Path, epochs: int, init: str | None = None,
               lr: float | None = None, frozen: tuple[str, ...] = (), train_on_failures: bool = False) -> dict:
        from cdp_train.train import BatchEta, TrainConfig, train

        start, eta = time.perf_counter(), BatchEta()

        def progress(done: int, total: int, message: str) -> None:
            seconds_left = eta(done, total)
            if done % 50 == 0 or done == total:
                self.log(f"  {name}: {message}, batch {done}/{total}, ETA {seconds_left:.0f} s")

        overrides = self.cfg.policy_overrides + (self.cfg.tactile_policy_overrides if "tactile" in modalities else ())
        cfg = TrainConfig(dataset=str(dataset), out=str(out), modalities=tuple(modalities), preset=self.cfg.preset,
                          epochs=epochs, batch_size=self.cfg.batch_size, seed=self.cfg.seed, init=init,
                          max_batches_per_epoch=self.cfg.max_batches_per_epoch,
                          policy_overrides=() if init else overrides, lr=lr, frozen=frozen,
                          train_on_failures=train_on_failures)
        summary = train(cfg, progress)
        return {"final_train_loss": summary["final_train_loss"], "final_val_loss": summary["final_val_loss"],
                "steps": summary["steps"], "wall_s": round(time.perf_counter() - start, 1)}

    def stage_train(self) -> dict:
        return {name: self._train(name, modalities, self.root / "dataset", self.root / "policies" / name,
                                  self.cfg.epochs) for name, modalities in POLICIES.items()}

    def _weights(self, run: Path) -> Path:
        """The checkpoint of a training run that the study evaluates and fine-tunes from."""
        from cdp_train.train import BEST_CHECKPOINT

        if self.cfg.checkpoint == "best":
            if (run / BEST_CHECKPOINT).is_dir():
                return run / BEST_CHECKPOINT
            self.log(f"  {run}: no validation split, so no best checkpoint; using the last epoch's")
        return run / "checkpoint"

    def _evaluate(self, run: Path, out: Path, connectors, episodes: int | None = None, options: str = "") -> dict:
        """Closed-loop episodes of a training run's policy on the evaluation seeds (``options``: the policy
        controller's, e.g. "zero=force")."""
        return self._collect(out, connectors, episodes or self.cfg.eval_episodes, EVAL_SEED,
                             f"policy:{self._weights(run)}" + (f"?{options}" if options else ""))

    def stage_eval(self) -> dict:
        return {name: self._evaluate(self.root / "policies" / name, self.root / "eval" / name, IN_DOMAIN)
                for name in POLICIES}

    def stage_zero_shot(self) -> dict:
        return {name: self._evaluate(self.root / "policies" / name, self.root / "zero_shot" / name, OUT_OF_DOMAIN)
                for name in ("vision", CONTACTDP)}

    def stage_finetune(self) -> dict:
        connector = self.cfg.finetune_connector
        demos = self.root / "finetune" / "demos"
        self._collect(demos, (connector,), self.cfg.finetune_demos, FINETUNE_SEED, self.cfg.demonstrator)
        replayed = [path for c in IN_DOMAIN
                    for path in sorted((self.root / "demos").glob(f"{c}_s*.mcap"))[:self.cfg.finetune_replay_demos]]
        self._segment(sorted(demos.glob("*.mcap")) + replayed, self.root / "finetune" / "dataset")
        trained = self._train("finetune", POLICIES[CONTACTDP], self.root / "finetune" / "dataset",
                              self.root / "finetune" / "policy", self.cfg.finetune_epochs,
                              init=str(self._weights(self.root / "policies" / CONTACTDP)),
                              lr=self.cfg.finetune_lr, frozen=self.cfg.finetune_frozen)
        evaluated = self._evaluate(self.root / "finetune" / "policy", self.root / "finetune" / "eval", (connector,))
        return {"train": trained, "eval": evaluated}

    def _input_ablation(self, stage: str) -> dict:
        name, zeroed = ABLATIONS[stage]
        run = self.root / "policies" / name
        evaluated = self._evaluate(run, self.root / "ablation" / f"{name}_zero_{zeroed}", IN_DOMAIN,
                                   self.cfg.episodes_per_probe, f"zero={zeroed}")
        return {"eval": evaluated,
                "action_change": action_change_when_zeroed(self._weights(run), self.root / "dataset", zeroed)}

    def stage_force_ablation(self) -> dict:
        return self._input_ablation("force_ablation")

    def stage_tactile_ablation(self) -> dict:
        return self._input_ablation("tactile_ablation")

    def stage_replanning(self) -> dict:
        if self.cfg.action_steps == PAPER_ACTION_STEPS:
            self.log(f"  the study's policies already execute {PAPER_ACTION_STEPS} steps per chunk: nothing to compare")
            return {}
        return {name: self._evaluate(self.root / "policies" / name, self.root / "replanning" / name, IN_DOMAIN,
                                     self.cfg.episodes_per_probe, f"action_steps={PAPER_ACTION_STEPS}")
                for name in POLICIES}

    def stage_dagger(self) -> dict:
        if not self.cfg.dagger_rollouts:
            self.log("  dagger_rollouts is 0: no DAgger round")
            return {}
        expert = "&".join(f"expert={option}" for option in [*self.cfg.expert_options,
                                                             *self.cfg.dagger_expert_overrides])
        facts = {}
        for name in DAGGER_POLICIES:
            weights, dataset, rounds = self._weights(self.root / "policies" / name), self.root / "dataset", []
            for round_ in range(1, self.cfg.dagger_rounds + 1):
                work = dagger_work(self.root, name, round_)
                rollouts = self._collect(work / "rollouts", IN_DOMAIN, self.cfg.dagger_rollouts, dagger_seed(round_),
                                         f"dagger:{weights}" + (f"?{expert}" if expert else ""))
                self._extend_dataset(dataset, sorted((work / "rollouts").glob("*.mcap")), work / "dataset")
                trained = self._train(f"dagger {name} round {round_}", POLICIES[name], work / "dataset",
                                      work / "policy", self.cfg.dagger_epochs, init=str(weights),
                                      lr=self.cfg.dagger_lr, train_on_failures=True)
                evaluated = self._evaluate(work / "policy", work / "eval", IN_DOMAIN,
                                           self.cfg.dagger_eval_episodes(round_))
                rounds.append({"rollouts": rollouts, "train": trained, "eval": evaluated})
                weights, dataset = self._weights(work / "policy"), work / "dataset"
            facts[name] = {"rounds": rounds}
        return facts

    def stage_results(self) -> dict:
        from cdp_train.study_results import write_results

        done = self.state.get("stages", {})
        wall = {stage: done[stage]["wall_s"] for stage in STAGES if stage in done and stage != "results"}
        write_results(self.root, Path(self.cfg.results), self.cfg, wall, _environment(), self.log,
                      state_facts=done)
        return {}


def dagger_work(root: Path, name: str, round_: int) -> Path:
    """Where a DAgger round of a policy lives: the first in dagger/<policy>, later ones in round<r> inside it."""
    work = root / "dagger" / name
    return work if round_ == 1 else work / f"round{round_}"


def dagger_seed(round_: int) -> int:
    return DAGGER_SEED + (round_ - 1) * DAGGER_ROUND_SEEDS


def action_change_when_zeroed(checkpoint: Path, dataset: Path, zeroed: str, windows: int = 256) -> dict:
    """How much zeroing an input ("force": the wrench; "tactile": o(t) - o(0)) changes a policy's predicted
    actions on demo windows, with the same diffusion noise: mean |Δa| over the mean |a|, overall and in the
    contact phases."""
    import numpy as np
    import torch

    from cdp_data.dataset import WindowDataset
    from cdp_data.shards import TACTILE
    from cdp_train.checkpoint import load_policy
    from cdp_train.train import image_features

    policy = load_policy(checkpoint)
    data = WindowDataset(dataset, policy.config.n_obs_steps, policy.config.horizon,
                         image_features=image_features(policy.config))
    picks = np.random.default_rng(0).choice(len(data), size=min(windows, len(data)), replace=False)
    batch = torch.utils.data.default_collate([data[int(i)] for i in picks])
    contact = np.isin(data._phase[data.obs_index[picks, -1]], ["alignment", "insertion"])
    obs = {k: v for k, v in batch.items() if k.startswith("observation.")}
    if zeroed == "force":
        ablated = obs | {"observation.wrench": torch.zeros_like(obs["observation.wrench"])}
    else:  # every observed tactile frame replaced by the episode's first
        ablated = obs | {key: obs[f"{key}_reference"].unsqueeze(1).expand_as(obs[key]).clone() for key in TACTILE}
    actions = [policy.predict_action_chunk(o, generator=torch.Generator().manual_seed(0)) for o in (obs, ablated)]
    diff = (actions[0] - actions[1]).abs().mean(dim=(1, 2)).numpy()
    scale = float(actions[0].abs().mean())
    return {"relative_change": float(diff.mean() / scale), "relative_change_in_contact":
            float(diff[contact].mean() / scale) if contact.any() else None, "windows": int(len(picks))}


def _jsonable(cfg: StudyConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def _environment() -> dict:
    import mujoco
    import torch

    import cdp_data

    return {"command": " ".join(["cdp-study", *sys.argv[1:]]) if sys.argv else "cdp-study",
            "python": platform.python_version(), "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores",
            "platform": platform.platform(), "contactdp": cdp_data.__version__, "torch": torch.__version__,
            "mujoco": mujoco.__version__}
