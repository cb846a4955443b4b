"""The study's pipeline, each stage skipped when already done and itself resumable:

  demos      scripted demonstrations on the in-domain connectors
  dataset    force-threshold segmentation into shards
  train      one shared policy per modality set: vision, vision+force, vision+force+tactile
  eval       closed-loop episodes per connector and policy, seeds disjoint from training
  zero_shot  vision and ContactDP on the out-of-domain connectors
  finetune   ContactDP fine-tuned on a few demos of one unseen connector, evaluated again
  force_ablation  the vision+force policy with its force input zeroed: do its actions and success change?
  tactile_ablation  ContactDP with its tactile input zeroed (o(t) - o(0) = 0), the same questions
  replanning  every policy executing the paper's 8 steps of each chunk before re-planning (1 where the study
             executes 8), against the study's
  dagger     rounds of DAgger: V+F and ContactDP drive, the scripted expert labels, they train on
  results    the paper's tables with our numbers beside theirs, plots, summary.json
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from cdp_data.drivers import DriverSpec
from cdp_sim.config import POLICY_RATE_HZ
from cdp_train.study.action_change import action_change_when_zeroed
from cdp_train.study.config import RUN_SETTINGS, StudyConfig, settings_record
from cdp_train.study.lock import TestRangeLock
from cdp_train.study.protocol import (
    ABLATIONS,
    CONTACTDP,
    DAGGER_POLICIES,
    FINETUNE_SEED,
    POLICIES,
    SEEDED_STAGES,
    STAGES,
    VISION_DP,
    dagger_seed,
    dagger_work,
    for_training_seed,
    training_seed_root,
)
from cdp_train.study.tables import write_results

# Settings that only some stages read: changing one reruns those stages from scratch (their directories
# replaced) instead of refusing to resume the study.
STAGE_SETTINGS = {"finetune": ("finetune_demos", "finetune_epochs", "finetune_connector", "finetune_lr",
                               "finetune_replay_demos", "finetune_frozen"),
                  "zero_shot": ("out_of_domain",),
                  "dagger": ("dagger_rollouts", "dagger_epochs", "dagger_lr", "dagger_expert_overrides"),
                  **{stage: ("probe_episodes",) for stage in ("force_ablation", "tactile_ablation", "replanning")}}
# Settings a stage takes up without redoing its finished work (rounds to add, episodes to evaluate): changing
# one reruns the stage, keeping its finished rounds and episodes.
STAGE_EXTENDABLE = {"dagger": ("dagger_rounds", "dagger_interim_eval_episodes")}
RESULTS_NEED = ("eval",)  # the tables of the other stages are written where those stages are done
STUDY_LOCK = ".study.lock"
TRAINING_STAGES = ("demos", "dataset", "train")  # they evaluate nothing, so the test-range lock lets them be


class Study:
    """A study run in its directory ``cfg.out``; ``test_lock``: the study file's test-range lock, which cdp-study
    holds it to."""

    def __init__(self, cfg: StudyConfig, log: Callable[[str], None] = print, test_lock: TestRangeLock | None = None):
        if test_lock is not None:
            test_lock.check(cfg)  # before anything is written
        self.cfg = cfg
        self.test_lock = test_lock
        self.sim = cfg.sim_config()
        self.in_domain, self.out_of_domain = cfg.in_domain_connectors, cfg.out_of_domain_connectors
        self.root = Path(cfg.out)
        self.log = log
        self.root.mkdir(parents=True, exist_ok=True)
        self._state_path = self.root / "stages.json"
        with self._held():
            self._read_state()

    @contextmanager
    def _held(self) -> Iterator[None]:
        """Held while this invocation reads or writes stages.json: two at once (e.g. two training seeds run into the
        same directory) would each overwrite what the other recorded."""
        import fcntl

        with (self.root / STUDY_LOCK).open("a") as lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise ValueError(f"{self.root}: another cdp-study is running in this directory; wait for it to "
                                 "finish") from None
            yield

    def _read_state(self) -> None:
        try:
            self.state = json.loads(self._state_path.read_text()) if self._state_path.is_file() else {}
        except json.JSONDecodeError as err:
            raise ValueError(f"{self._state_path}: not valid JSON ({err})") from None
        self._take_up_settings()

    def _take_up_settings(self) -> None:
        """Resume under this config: refuse a changed setting that every stage reads; rerun the stages that
        read only changed settings (from scratch, or keeping their finished work where they can)."""
        settings = settings_record(self.cfg)
        # A setting added since the study was started takes its default.
        saved = {**settings_record(StudyConfig()), **self.state["config"]} if "config" in self.state else settings
        if "config" in self.state and "training_seeds" not in self.state["config"] and saved["seed"] != 0:
            raise ValueError(f"{self._state_path}: this study was started before training seeds, when its policies "
                             f"trained with the demo seed ({saved['seed']}) where they now train with training seed 0; "
                             "use another --out")
        changed = {field for field, value in settings.items() if saved[field] != value} - set(RUN_SETTINGS)
        stale = [stage for stage, fields in STAGE_SETTINGS.items() if changed & set(fields)]
        regrown = [stage for stage, fields in STAGE_EXTENDABLE.items() if changed & set(fields) and stage not in stale]
        if changed - {field for stage in stale for field in STAGE_SETTINGS[stage]} - {
                field for fields in STAGE_EXTENDABLE.values() for field in fields}:
            raise ValueError(f"{self._state_path}: this study was started with other settings "
                             f"({', '.join(sorted(changed))}); use another --out")
        # Every training seed an invocation has run in this directory (before training seeds: seed 0).
        started = self.state.get("training_seeds", [0] if "config" in self.state else [])
        self.state["config"] = settings
        self.state["training_seeds"] = sorted({*started, *self.cfg.training_seeds})
        for stage in stale:
            self.log(f"[{stage}] its settings changed, so it runs again")
            for path in {self.root / stage, *(training_seed_root(self.root, seed) / stage for seed in started)}:
                shutil.rmtree(path, ignore_errors=True)  # the study's own fine-tune demos too
            for seed in started:
                self.state.get("stages", {}).pop(for_training_seed(stage, seed), None)
        for stage in regrown:
            self.log(f"[{stage}] its rounds changed, so it runs again; finished rounds and episodes are kept")
            for seed in started:
                self.state.get("stages", {}).pop(for_training_seed(stage, seed), None)
        if stale or regrown or started != self.state["training_seeds"]:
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
        """Run these stages, each seeded one once per training seed."""
        with self._held():
            self._read_state()  # with what another invocation may have done since
            self._run(stages)
        return self.state

    def _run(self, stages: tuple[str, ...]) -> None:
        for stage in stages:
            for seed in self.cfg.training_seeds if stage in SEEDED_STAGES else (None,):
                name = stage if seed is None else for_training_seed(stage, seed)
                if self._done(name) and stage != "results":  # results are cheap and always rewritten
                    self.log(f"[{name}] done already ({self.state['stages'][name]['wall_s']} s), skipped")
                    continue
                if self.test_lock is not None and stage not in TRAINING_STAGES:
                    self.test_lock.record(self.cfg)
                self.log(f"[{name}] running")
                start = time.perf_counter()
                facts = getattr(self, f"stage_{stage}")(*(() if seed is None else (seed,))) or {}
                self._mark(name, time.perf_counter() - start, **facts)
                self.log(f"[{name}] finished in {time.perf_counter() - start:.0f} s")

    # ---------------------------------------------------------------- stages
    def _collect(self, out: Path, connectors, episodes: int, seed: int, driver: DriverSpec | str) -> dict:
        """Record the plan's episodes into ``out`` as cdp-collect does (resuming, under its run lock); the count of
        them and of their successes, leaving out other episodes the directory holds."""
        from cdp_data.collect import RunIndex, pending_jobs, plan_jobs, run_jobs, run_lock

        out.mkdir(parents=True, exist_ok=True)
        jobs = plan_jobs(list(connectors), episodes, seed, str(driver))
        with run_lock(out):
            index = RunIndex(out)
            todo, _ = pending_jobs(jobs, out, index, self.sim)
            start = time.perf_counter()
            for n, _row in enumerate(run_jobs(todo, out, self.sim, self.cfg.workers, index.add, self.cfg.backend,
                                              self.cfg.ray_address), 1):
                if n % 10 == 0 or n == len(todo):
                    eta = (time.perf_counter() - start) / n * (len(todo) - n)
                    self.log(f"  {out.relative_to(self.root)}: {n}/{len(todo)} episodes, ETA {eta:.0f} s")
        rows = [index.rows[job.filename] for job in jobs if job.filename in index.rows]
        return {"episodes": len(rows), "successes": sum(r["success"] for r in rows)}

    def stage_demos(self) -> dict:
        return self._collect(self.root / "demos", self.in_domain, self.cfg.demos_per_connector, self.cfg.seed,
                             self.cfg.demonstrator)

    def _segment(self, files: list[Path], dataset: Path) -> dict:
        from cdp_data.robot import RobotSettings
        from cdp_data.segment_cli import segment_into
        from cdp_data.shards import TACTILE, WRIST, ShardWriter

        summary = segment_into(ShardWriter(dataset, POLICY_RATE_HZ, [WRIST, *TACTILE]), files,
                               RobotSettings(segmentation=self.cfg.demo_segmentation), check=True)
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

    def _train(self, name: str, modalities, dataset: Path, out: Path, epochs: int, training_seed: int,
               init: str | None = None, lr: float | None = None, frozen: tuple[str, ...] = (),
               train_on_failures: bool = False) -> dict:
        from cdp_train.train import BatchEta, TrainConfig, train

        start, eta = time.perf_counter(), BatchEta()

        def progress(done: int, total: int, message: str) -> None:
            seconds_left = eta(done, total)
            if done % 50 == 0 or done == total:
                self.log(f"  {name}: {message}, batch {done}/{total}, ETA {seconds_left:.0f} s")

        cfg = TrainConfig(dataset=str(dataset), out=str(out), modalities=tuple(modalities),
                          preset=self.cfg.policy_preset, epochs=epochs, batch_size=self.cfg.batch_size,
                          seed=training_seed, init=init, max_batches_per_epoch=self.cfg.max_batches_per_epoch,
                          policy_overrides=() if init else self.cfg.policy_overrides_for(modalities), lr=lr,
                          frozen=frozen, train_on_failures=train_on_failures)
        summary = train(cfg, progress)
        return {"final_train_loss": summary["final_train_loss"], "final_val_loss": summary["final_val_loss"],
                "steps": summary["steps"], "wall_s": round(time.perf_counter() - start, 1)}

    @staticmethod
    def _named(name: str, training_seed: int) -> str:
        """A training's name in the log: with its training seed, but for seed 0."""
        return name if training_seed == 0 else f"{name}, training seed {training_seed}"

    def stage_train(self, seed: int) -> dict:
        policies = training_seed_root(self.root, seed) / "policies"
        return {name: self._train(self._named(name, seed), modalities, self.root / "dataset", policies / name,
                                  self.cfg.epochs, seed) for name, modalities in POLICIES.items()}

    def _weights(self, run: Path) -> Path:
        """The checkpoint of a training run that the study evaluates and fine-tunes from."""
        from cdp_train.train import BEST_CHECKPOINT

        if self.cfg.checkpoint == "best":
            if (run / BEST_CHECKPOINT).is_dir():
                return run / BEST_CHECKPOINT
            self.log(f"  {run}: no validation split, so no best checkpoint; using the last epoch's")
        return run / "checkpoint"

    def _evaluate(self, run: Path, out: Path, connectors, episodes: int | None = None,
                  options: tuple[tuple[str, str], ...] = ()) -> dict:
        """Closed-loop episodes of a training run's policy on the evaluation seeds (``options``: the policy
        driver's, e.g. (("zero", "force"),))."""
        return self._collect(out, connectors, episodes or self.cfg.eval_episodes, self.cfg.eval_seed,
                             DriverSpec("policy", str(self._weights(run)), options))

    def stage_eval(self, seed: int) -> dict:
        at = training_seed_root(self.root, seed)
        return {name: self._evaluate(at / "policies" / name, at / "eval" / name, self.in_domain) for name in POLICIES}

    def stage_zero_shot(self, seed: int) -> dict:
        at = training_seed_root(self.root, seed)
        return {name: self._evaluate(at / "policies" / name, at / "zero_shot" / name, self.out_of_domain)
                for name in (VISION_DP, CONTACTDP)}

    def stage_finetune(self, seed: int) -> dict:
        """Each training seed's ContactDP fine-tuned with that seed on the study's fine-tune demos (collected and
        segmented once, in finetune/)."""
        connector, at = self.cfg.finetune_connector, training_seed_root(self.root, seed)
        demos = self.root / "finetune" / "demos"
        self._collect(demos, (connector,), self.cfg.finetune_demos, FINETUNE_SEED, self.cfg.demonstrator)
        replayed = [path for c in self.in_domain
                    for path in sorted((self.root / "demos").glob(f"{c}_s*.mcap"))[:self.cfg.finetune_replay_demos]]
        self._segment(sorted(demos.glob("*.mcap")) + replayed, self.root / "finetune" / "dataset")
        trained = self._train(self._named("finetune", seed), POLICIES[CONTACTDP], self.root / "finetune" / "dataset",
                              at / "finetune" / "policy", self.cfg.finetune_epochs, seed,
                              init=str(self._weights(at / "policies" / CONTACTDP)),
                              lr=self.cfg.finetune_lr, frozen=self.cfg.finetune_frozen)
        evaluated = self._evaluate(at / "finetune" / "policy", at / "finetune" / "eval", (connector,))
        return {"train": trained, "eval": evaluated}

    def _input_ablation(self, stage: str, seed: int) -> dict:
        name, zeroed = ABLATIONS[stage]
        at = training_seed_root(self.root, seed)
        run = at / "policies" / name
        evaluated = self._evaluate(run, at / "ablation" / f"{name}_zero_{zeroed}", self.in_domain,
                                   self.cfg.episodes_per_probe, (("zero", zeroed),))
        return {"eval": evaluated,
                "action_change": action_change_when_zeroed(self._weights(run), self.root / "dataset", zeroed)}

    def stage_force_ablation(self, seed: int) -> dict:
        return self._input_ablation("force_ablation", seed)

    def stage_tactile_ablation(self, seed: int) -> dict:
        return self._input_ablation("tactile_ablation", seed)

    def stage_replanning(self, seed: int) -> dict:
        at = training_seed_root(self.root, seed)
        steps = (("action_steps", str(self.cfg.compared_action_steps)),)
        return {name: self._evaluate(at / "policies" / name, at / "replanning" / name,
                                     self.in_domain, self.cfg.episodes_per_probe, steps)
                for name in POLICIES}

    def stage_dagger(self, seed: int) -> dict:
        if not self.cfg.dagger_rollouts:
            self.log("  dagger_rollouts is 0: no DAgger round")
            return {}
        expert = tuple(("expert", option) for option in [*self.cfg.expert_options, *self.cfg.dagger_expert_overrides])
        at, facts = training_seed_root(self.root, seed), {}
        for name in DAGGER_POLICIES:
            weights, dataset, rounds = self._weights(at / "policies" / name), self.root / "dataset", []
            for round_ in range(1, self.cfg.dagger_rounds + 1):
                work = dagger_work(at, name, round_)
                rollouts = self._collect(work / "rollouts", self.in_domain, self.cfg.dagger_rollouts,
                                         dagger_seed(round_), DriverSpec("dagger", str(weights), expert))
                self._extend_dataset(dataset, sorted((work / "rollouts").glob("*.mcap")), work / "dataset")
                trained = self._train(self._named(f"dagger {name} round {round_}", seed), POLICIES[name],
                                      work / "dataset", work / "policy", self.cfg.dagger_epochs, seed,
                                      init=str(weights), lr=self.cfg.dagger_lr, train_on_failures=True)
                evaluated = self._evaluate(work / "policy", work / "eval", self.in_domain,
                                           self.cfg.dagger_eval_episodes(round_))
                rounds.append({"rollouts": rollouts, "train": trained, "eval": evaluated})
                weights, dataset = self._weights(work / "policy"), work / "dataset"
            facts[name] = {"rounds": rounds}
        return facts

    def stage_results(self) -> dict:
        """The tables of every stage done, each pooling the training seeds that have finished it (this
        invocation's and earlier ones')."""
        done = self.state.get("stages", {})
        missing = [for_training_seed(stage, seed) for stage in RESULTS_NEED for seed in self.cfg.training_seeds
                   if not self._done(for_training_seed(stage, seed))]
        if missing:
            raise ValueError(f"{self.root}: the results need the {', '.join(missing)} stage(s) done first")
        finished = {stage: [seed for seed in self.state["training_seeds"] if self._done(for_training_seed(stage, seed))]
                    for stage in SEEDED_STAGES}
        wall = {name: facts["wall_s"] for name, facts in done.items() if name != "results"}  # in the order run
        write_results(self.root, Path(self.cfg.results), self.cfg, wall, _environment(), self.log, state_facts=done,
                      finished=finished, test_set=self.test_lock.summary(self.cfg) if self.test_lock else None)
        return {}


def _environment() -> dict:
    import mujoco
    import torch

    import cdp_data

    return {"command": " ".join(["cdp-study", *sys.argv[1:]]) if sys.argv else "cdp-study",
            "python": platform.python_version(), "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores",
            "platform": platform.platform(), "contactdp": cdp_data.__version__, "torch": torch.__version__,
            "mujoco": mujoco.__version__}
