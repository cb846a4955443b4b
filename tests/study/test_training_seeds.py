import dataclasses
import json

import pytest
import torch
from safetensors.torch import load_file

from cdp_data.report import wilson_interval
from cdp_train.study.config import load_study
from cdp_train.study.intervals import success_interval
from cdp_train.study.protocol import POLICIES
from cdp_train.study.stages import Study
from tests.train.test_training import TINY


def _tiny_study(tmp_path, **changes):
    """One connector, two demos, one evaluation episode, one batch per training."""
    return dataclasses.replace(load_study("quick"), out=str(tmp_path / "study"), results=str(tmp_path / "results"),
                               in_domain=("te_mini_umnl_6",), demos_per_connector=2, eval_episodes=1, workers=1,
                               eval_seed=600_000, max_batches_per_epoch=1, batch_size=4,
                               policy_overrides=(*TINY, ("n_action_steps", 8)),
                               stages=("demos", "dataset", "train", "eval", "results"), **changes)


def _running(lines: list[str]) -> list[str]:
    return [line for line in lines if line.endswith("running")]


def _summary(tmp_path) -> dict:
    return json.loads((tmp_path / "results" / "summary.json").read_text())


def test_two_training_seeds_train_every_policy_twice_on_the_same_demos_and_the_results_pool_both(tmp_path):
    cfg = _tiny_study(tmp_path, training_seeds=(0, 1))
    lines = []
    Study(cfg, log=lines.append).run(cfg.study_stages)
    assert _running(lines) == ["[demos] running", "[dataset] running", "[train] running",
                               "[training_seed1/train] running", "[eval] running", "[training_seed1/eval] running",
                               "[results] running"]
    root = tmp_path / "study"
    for seed, at in ((0, root), (1, root / "training_seed1")):
        for name in POLICIES:
            trained = json.loads((at / "policies" / name / "train_config.json").read_text())
            assert (trained["seed"], trained["dataset"]) == (seed, str(root / "dataset"))
            evaluated = json.loads((at / "eval" / name / "index.json").read_text())["episodes"]
            assert [(r["connector"], r["seed"]) for r in evaluated] == [("te_mini_umnl_6", 600_000)]
    weights = [load_file(str(at / "policies" / "vision" / "checkpoint" / "model.safetensors"))
               for at in (root, root / "training_seed1")]
    assert not all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    summary = _summary(tmp_path)
    assert summary["training_seeds"] == {"train": [0, 1], "eval": [0, 1]}
    per_seed = summary["per_training_seed"]
    for name in POLICIES:
        seed_rates = [per_seed[seed]["in_domain"][name]["overall"] for seed in ("0", "1")]
        assert summary["in_domain"][name]["overall"] == pytest.approx(sum(seed_rates) / 2)
        low, high = summary["intervals"]["in_domain"][name]["overall"]
        assert low <= summary["in_domain"][name]["overall"] <= high
    assert all("/2) [" in row for row in (tmp_path / "results" / "table2_overall.csv").read_text().splitlines()
               if row.startswith("ours"))  # one episode of each seed's policy
    per_seed_table = (tmp_path / "results" / "training_seeds.csv").read_text().splitlines()
    assert per_seed_table[0] == "evaluation,connector,all training seeds,training seed 0,training seed 1"
    assert "training seeds: train 0, 1; eval 0, 1" in (tmp_path / "results" / "tables.md").read_text()
    assert set(summary["wall_time_s"]) == {"demos", "dataset", "train", "training_seed1/train", "eval",
                                           "training_seed1/eval"}


def test_a_study_run_before_training_seeds_resumes_and_a_seed_run_later_joins_its_results(tmp_path):
    cfg = _tiny_study(tmp_path)
    Study(cfg, log=lambda line: None).run(cfg.study_stages)
    single = _summary(tmp_path)
    assert "per_training_seed" not in single and single["training_seeds"] == {"train": [0], "eval": [0]}
    assert set(single["intervals"]["in_domain"]["vision"]) == set(single["in_domain"]["vision"])
    assert not (tmp_path / "results" / "training_seeds.csv").exists()
    # Its directory as a study left it before training seeds: the same layout, no training seed recorded.
    state_path = tmp_path / "study" / "stages.json"
    state = json.loads(state_path.read_text())
    del state["training_seeds"], state["config"]["training_seeds"]
    state_path.write_text(json.dumps(state))
    resumed = []
    Study(cfg, log=resumed.append).run(cfg.study_stages)
    assert _running(resumed) == ["[results] running"]
    assert _summary(tmp_path) == single
    # Another invocation trains and evaluates training seed 1 alone (cdp-study --set training_seeds=[1]); the
    # results pool it with seed 0's.
    later = []
    Study(dataclasses.replace(cfg, training_seeds=(1,)), log=later.append).run(cfg.study_stages)
    assert _running(later) == ["[training_seed1/train] running", "[training_seed1/eval] running",
                               "[results] running"]
    pooled = _summary(tmp_path)
    assert pooled["training_seeds"]["eval"] == [0, 1]
    assert pooled["per_training_seed"]["0"]["in_domain"] == single["in_domain"]
    assert json.loads(state_path.read_text())["training_seeds"] == [0, 1]


def test_a_study_whose_policies_trained_with_another_demo_seed_before_training_seeds_is_refused(tmp_path):
    cfg = dataclasses.replace(load_study("quick"), out=str(tmp_path / "study"), seed=5)
    (tmp_path / "study").mkdir()
    config = {k: v for k, v in json.loads(json.dumps(dataclasses.asdict(cfg))).items() if k != "training_seeds"}
    (tmp_path / "study" / "stages.json").write_text(json.dumps({"config": config, "stages": {}}))
    with pytest.raises(ValueError, match=r"started before training seeds, when its policies trained with the demo "
                                         r"seed \(5\)"):
        Study(cfg)


def test_an_invocation_into_a_study_directory_another_is_running_in_is_refused(tmp_path):
    import fcntl

    cfg = dataclasses.replace(load_study("quick"), out=str(tmp_path / "study"), training_seeds=(1,))
    study = Study(cfg)
    with (tmp_path / "study" / ".study.lock").open("a") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as another training seed's invocation holds it
        for start in (lambda: Study(dataclasses.replace(cfg, training_seeds=(2,))), lambda: study.run(("demos",))):
            with pytest.raises(ValueError, match="another cdp-study is running in this directory"):
                start()
    assert not (tmp_path / "study" / "demos").exists()


def test_one_training_seed_gets_the_wilson_interval_and_several_a_bootstrap_that_contains_it():
    assert success_interval([(45, 50)]) == success_interval([(45, 50), (0, 0)]) == wilson_interval(45, 50)
    pooled = wilson_interval(135, 150)
    agreeing, spread = success_interval([(45, 50)] * 3), success_interval([(50, 50), (45, 50), (40, 50)])
    assert agreeing[0] <= pooled[0] and pooled[1] <= agreeing[1]
    assert spread[1] - spread[0] > 1.5 * (pooled[1] - pooled[0])  # the seeds' spread counts
    assert success_interval([(50, 50)] * 3) == wilson_interval(150, 150)  # not the bootstrap's single point
    assert success_interval([(50, 50), (45, 50), (40, 50)]) == spread  # a fixed generator
