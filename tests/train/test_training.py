import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

from cdp_data.collect import Job, record_episode
from cdp_data.mcap_reader import read_episode
from cdp_data.segment_cli import main as segment_main
from cdp_sim.config import SimConfig, TaskConfig
from cdp_sim.env import InsertionEnv
from cdp_sim.rollout import run_episode
from cdp_train.checkpoint import load_policy, weights_digest
from cdp_train.cli import main as train_main
from cdp_train.runner import PolicyDriver, PolicyRunner
from cdp_train.train import BatchEta, TrainConfig, TrainingError, split_episodes, train

TINY = (("vit_hidden_dim", 32), ("vit_num_layers", 1), ("vit_num_heads", 2), ("vit_mlp_dim", 32),
        ("unet_down_dims", (16, 32)), ("diffusion_step_embed_dim", 16), ("tactile_width", 16),
        ("force_mlp_dims", (32,)))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("train")
    for connector in ("te_mini_umnl_6", "usb_a"):
        for seed in range(3):
            record_episode(Job(connector, seed, "scripted"), root / "demos", SimConfig())
    result = CliRunner().invoke(segment_main, [str(root / "demos"), "--out", str(root / "ds")])
    assert result.exit_code == 0, result.output
    return root / "ds"


def _config(dataset, out, **kw) -> TrainConfig:
    base = dict(dataset=str(dataset), out=str(out), epochs=2, batch_size=8, max_batches_per_epoch=3,
                policy_overrides=TINY, val_fraction=0.2)
    return TrainConfig(**(base | kw))


@pytest.mark.parametrize(("successes", "held_out"), [(4, 0), (5, 1), (14, 1), (15, 2), (293, 29)])
def test_validation_split_holds_out_a_tenth_and_at_least_one_episode_from_five(successes, held_out):
    episodes = [{"episode_index": i, "outcome": "success"} for i in range(successes)]
    manifest = {"episodes": episodes + [{"episode_index": successes, "outcome": "timeout"}]}
    train_eps, val_eps = split_episodes(manifest, 0.1, seed=0)
    assert len(val_eps) == held_out and not set(train_eps) & set(val_eps)
    assert sorted(train_eps + val_eps) == list(range(successes))
    assert split_episodes(manifest, 0.0, seed=0)[1] == []


def test_training_writes_a_run_directory(dataset, tmp_path):
    summary = train(_config(dataset, tmp_path / "run"))
    run = tmp_path / "run"
    for name in ("train_config.json", "policy_config.json", "losses.csv", "losses.png", "summary.json",
                 "checkpoint/model.safetensors", "checkpoint/ema.safetensors", "checkpoint/config.json"):
        assert (run / name).is_file(), name
    assert summary["steps"] == 6 and summary["val_episodes"] == 1 and summary["final_val_loss"] is not None
    assert len((run / "losses.csv").read_text().splitlines()) == 3
    rows = [line.split(",") for line in (run / "losses.csv").read_text().splitlines()[1:]]
    best_epoch = int(min(rows, key=lambda r: float(r[3]))[0])
    best = json.loads((run / "best_checkpoint" / "config.json").read_text())["extra"]
    assert best["epoch"] == best_epoch and (run / "best_checkpoint" / "ema.safetensors").is_file()
    load_policy(run / "best_checkpoint")


def test_eta_of_a_resumed_run_is_paced_by_the_batches_trained_since_the_resume():
    clock = iter([0.0, 10.0, 12.0, 14.0])  # 8 s of start-up before the first batch
    eta = BatchEta(clock=lambda: next(clock))
    assert eta(1001, 2000) == pytest.approx(10.0 * 999)  # the first batch: start-up counted; 999 to go
    assert eta(1002, 2000) == pytest.approx(2.0 * 998)  # from then on, 2 s a batch
    assert eta(1003, 2000) == pytest.approx(2.0 * 997)


def test_resume_after_a_kill_gives_the_uninterrupted_result(dataset, tmp_path):
    train(_config(dataset, tmp_path / "straight"))

    class Killed(Exception):
        pass

    def kill_in_second_epoch(done, total, message):
        if done == 4:
            raise Killed

    with pytest.raises(Killed):
        train(_config(dataset, tmp_path / "resumed"), progress=kill_in_second_epoch)
    assert json.loads((tmp_path / "resumed" / "train_state" / "progress.json").read_text())["epoch"] == 1
    train(_config(dataset, tmp_path / "resumed"))
    a = load_file(str(tmp_path / "straight" / "checkpoint" / "model.safetensors"))
    b = load_file(str(tmp_path / "resumed" / "checkpoint" / "model.safetensors"))
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6, msg=key)
    with pytest.raises(TrainingError, match="other settings"):
        train(_config(dataset, tmp_path / "resumed", batch_size=4))


def test_cli_trains_the_cpu_preset_and_refuses_to_overwrite(dataset, tmp_path):
    args = ["--dataset", str(dataset), "--out", str(tmp_path / "run"), "--modalities", "vision", "--epochs", "1",
            "--batch-size", "4", "--max-batches", "1"]
    result = CliRunner().invoke(train_main, args)
    assert result.exit_code == 0, result.output
    assert "vision: 1 epochs, 1 steps" in result.output
    again = CliRunner().invoke(train_main, args)
    assert again.exit_code == 2 and "already holds a run; pass --resume" in again.output
    bad = CliRunner().invoke(train_main, [*args[:3], str(tmp_path / "other"), "--modalities", "vision,smell"])
    assert bad.exit_code == 2 and "unknown modalities" in bad.output and "Traceback" not in bad.output
    tuned = CliRunner().invoke(train_main, [*args[:3], str(tmp_path / "sample"), *args[4:], "--set",
                                            "prediction_type=sample", "--set", "wrist_crop_shape=[80, 80]"])
    assert tuned.exit_code == 0, tuned.output
    written = json.loads((tmp_path / "sample" / "policy_config.json").read_text())
    assert written["prediction_type"] == "sample" and written["wrist_crop_shape"] == [80, 80]
    for setting, message in (("smell=1", "PolicyConfig field"), ("prediction_type=velocity", "prediction_type")):
        refused = CliRunner().invoke(train_main, [*args[:3], str(tmp_path / "x"), *args[4:], "--set", setting])
        assert refused.exit_code == 2 and message in refused.output and "Traceback" not in refused.output


def test_policy_overrides_reach_the_wrist_crop(dataset, tmp_path):
    train(_config(dataset, tmp_path / "run", epochs=1, max_batches_per_epoch=1, modalities=("vision",),
                  policy_overrides=(*TINY, ("wrist_crop_shape", (80, 80)))))
    assert json.loads((tmp_path / "run" / "policy_config.json").read_text())["wrist_crop_shape"] == [80, 80]


def test_tactile_pose_loss_trains_on_sim_ground_truth_and_names_a_dataset_without_it(dataset, tmp_path):
    aux = (*TINY, ("tactile_pose_loss_weight", 1.0))
    summary = train(_config(dataset, tmp_path / "run", epochs=1, policy_overrides=aux))
    assert np.isfinite(summary["final_train_loss"])
    older = tmp_path / "older"  # a dataset made before the simulator's ground truth was recorded
    shutil.copytree(dataset, older)
    manifest = json.loads((older / "manifest.json").read_text())
    del manifest["features"]["privileged.plug_in_hand"]
    (older / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(TrainingError, match="tactile_pose_loss_weight needs"):
        train(_config(older, tmp_path / "run2", epochs=1, policy_overrides=aux))


def test_fine_tuning_starts_from_a_checkpoint(dataset, tmp_path):
    train(_config(dataset, tmp_path / "base"))
    tuned = train(_config(dataset, tmp_path / "tuned", init=str(tmp_path / "base" / "checkpoint"),
                          connectors=("usb_a",), epochs=1))
    assert tuned["policy_config_hash"] == json.loads(
        (tmp_path / "base" / "summary.json").read_text())["policy_config_hash"]
    train(_config(dataset, tmp_path / "slow", init=str(tmp_path / "base" / "checkpoint"), connectors=("usb_a",),
                  lr=1e-6))
    lr_after_first_epoch = float((tmp_path / "slow" / "losses.csv").read_text().splitlines()[1].split(",")[4])
    assert 0 < lr_after_first_epoch <= 1e-6  # mid-cosine; the checkpoint's own peak is 1e-4
    with pytest.raises(TrainingError, match="trained with modalities"):
        train(_config(dataset, tmp_path / "wrong", init=str(tmp_path / "base" / "checkpoint"), modalities=("vision",)))
    # A frozen part keeps the weights it started from (the checkpoint's EMA) in both saved sets; the rest trains.
    train(_config(dataset, tmp_path / "frozen", init=str(tmp_path / "base" / "checkpoint"), epochs=1,
                  frozen=("obs_encoder.wrist",)))
    start = load_file(str(tmp_path / "base" / "checkpoint" / "ema.safetensors"))
    wrist = [k for k in start if k.startswith("obs_encoder.wrist.")]
    for weights in ("model.safetensors", "ema.safetensors"):
        tuned = load_file(str(tmp_path / "frozen" / "checkpoint" / weights))
        assert wrist and all(torch.equal(start[k], tuned[k]) for k in wrist)
        assert not torch.equal(start["unet.head.1.weight"], tuned["unet.head.1.weight"])
    with pytest.raises(TrainingError, match="cannot freeze 'obs_encoder.eyes'"):
        train(_config(dataset, tmp_path / "typo", init=str(tmp_path / "base" / "checkpoint"),
                      frozen=("obs_encoder.eyes",)))


def test_two_gloo_ranks_stay_in_sync(dataset, tmp_path):
    out = tmp_path / "ddp"
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29517",
           "-m", "cdp_train.cli", "--dataset", str(dataset), "--out", str(out), "--modalities", "force",
           "--epochs", "2", "--batch-size", "4", "--max-batches", "2"]
    subprocess.run(cmd, check=True, capture_output=True, env=env, timeout=300)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ranks"] == 2 and summary["ranks_in_sync"] is True and summary["steps"] == 4


def test_runner_plans_a_chunk_every_n_action_steps_and_finishes_an_episode(dataset, tmp_path, monkeypatch):
    train(_config(dataset, tmp_path / "run"))
    policy = load_policy(tmp_path / "run" / "checkpoint")
    calls = []
    original = policy.predict_action_chunk

    def counting(batch, **kw):
        calls.append({k: tuple(v.shape) for k, v in batch.items()})
        return original(batch, **kw)

    policy.predict_action_chunk = counting
    env = InsertionEnv("te_mini_umnl_6", SimConfig())
    result = run_episode(env, PolicyDriver(PolicyRunner(policy)), seed=3)
    assert result.termination_reason in ("success", "safety_xy", "force_limit", "timeout")
    assert len(calls) == -(-result.steps // policy.config.n_action_steps)
    assert calls[0]["observation.images.wrist"] == (1, 2, 3, 96, 96)
    assert calls[0]["observation.images.tactile_left_reference"] == (1, 3, 48, 48)
    again = run_episode(env, PolicyDriver(PolicyRunner.load(tmp_path / "run")), seed=3)
    assert (again.steps, again.termination_reason) == (result.steps, result.termination_reason)

    # Options after "?": re-plan every 3 steps, with the wrench zeroed.
    from cdp_train import runner

    monkeypatch.setattr(runner, "load_policy", lambda directory: policy)
    driver = runner.make_policy_driver(env, f"{tmp_path / 'run'}?zero=force&action_steps=3")
    assert (driver.runner.action_steps, driver.runner.zeroed) == (3, frozenset({"force"}))
    calls.clear()
    replanned = run_episode(env, driver, seed=3)
    assert len(calls) == -(-replanned.steps // 3)
    for bad in ("zero=vision", "action_steps=0", "action_steps=16", "action_steps=two", "steps=2"):
        with pytest.raises(ValueError):
            runner.make_policy_driver(env, f"{tmp_path / 'run'}?{bad}")


def test_policy_rollouts_are_recorded_like_demos(dataset, tmp_path):
    from cdp_data.collect_cli import main as collect_main

    train(_config(dataset, tmp_path / "run", epochs=1))
    result = CliRunner().invoke(collect_main, ["--driver", f"policy:{tmp_path / 'run'}", "--episodes", "1",
                                               "--connector", "usb_a", "--out", str(tmp_path / "rollouts")])
    assert result.exit_code == 0, result.output
    episode = read_episode(tmp_path / "rollouts" / "usb_a_s000000.mcap")
    assert episode.metadata["driver"] == f"policy:{tmp_path / 'run'}"
    assert len(episode.metadata["driver_config_hash"]) == 16
    assert np.isfinite(episode.series["action"].values).all()


def test_a_resumed_collection_refuses_a_policy_retrained_under_the_same_path(dataset, tmp_path):
    from cdp_data.collect_cli import main as collect_main

    run, out = tmp_path / "run", tmp_path / "rollouts"
    args = ["--driver", f"policy:{run}", "--episodes", "1", "--connector", "usb_a", "--out", str(out)]
    train(_config(dataset, run, epochs=1))
    assert CliRunner().invoke(collect_main, args).exit_code == 0
    episode = out / "usb_a_s000000.mcap"
    recorded = read_episode(episode).metadata["driver_config"]["weights"]
    assert recorded == weights_digest(run / "checkpoint")
    shutil.rmtree(run)
    train(_config(dataset, run, epochs=1, seed=1))  # other weights, the same path, in the same process
    result = CliRunner().invoke(collect_main, args)
    assert result.exit_code == 2 and result.stdout == ""
    assert result.stderr == (f"cdp-collect: error: {episode}: driver 'policy:{run}' acts otherwise than when "
                             f"this episode was recorded (config.weights \"{recorded}\" -> "
                             f"\"{weights_digest(run / 'checkpoint')}\"); record this run into another --out\n")


def test_dagger_rollouts_record_the_experts_labels_while_the_policy_drives(dataset, tmp_path):
    from cdp_data.collect_cli import main as collect_main
    from cdp_sim.demonstrator import DemonstratorConfig
    from cdp_train import runner

    train(_config(dataset, tmp_path / "run", epochs=1))
    rollouts = tmp_path / "rollouts"
    spec = f"dagger:{tmp_path / 'run'}?expert=align_actual_tip=true"
    result = CliRunner().invoke(collect_main, ["--driver", spec, "--episodes", "1", "--seed", "200000",
                                               "--connector", "te_mini_umnl_6", "--out", str(rollouts)])
    assert result.exit_code == 0, result.output
    episode = read_episode(rollouts / "te_mini_umnl_6_s200000.mcap")
    assert episode.metadata["driver_config"]["expert"]["align_actual_tip"] is True
    labels = episode.series["action"].values
    # The expert labels the approach with its own descent; the robot moved as the untrained policy said.
    approach = labels[np.array(episode.labels["phase"].values) == "approach"]
    dt = 1.0 / SimConfig().controller.policy_rate_hz
    assert len(approach) and np.allclose(approach, [0, 0, -DemonstratorConfig().approach_speed_m_s * dt])
    executed = np.diff(episode.series["target_pose"].values, axis=0)
    assert executed.shape == labels.shape and not np.allclose(executed, labels, atol=1e-5)
    with pytest.raises(ValueError, match="perturbation_std_m has no effect"):
        runner.make_dagger_driver(InsertionEnv("te_mini_umnl_6", SimConfig()),
                                      f"{tmp_path / 'run'}?expert=perturbation_std_m=0.001")


def test_failed_episodes_train_only_when_asked(tmp_path):
    cut_short = SimConfig(task=TaskConfig(t_max_s=1.2))  # the demonstrator times out while aligning
    for seed in range(2):
        record_episode(Job("te_mini_umnl_6", seed, "scripted"), tmp_path / "demos", cut_short)
    CliRunner().invoke(segment_main, [str(tmp_path / "demos"), "--out", str(tmp_path / "ds")], catch_exceptions=False)
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert [e["outcome"] for e in manifest["episodes"]] == ["failure", "failure"]
    with pytest.raises(TrainingError, match="failed episodes train only with train_on_failures"):
        train(_config(tmp_path / "ds", tmp_path / "successes_only", epochs=1))
    summary = train(_config(tmp_path / "ds", tmp_path / "all", epochs=1, train_on_failures=True))
    assert (summary["train_episodes"], summary["val_episodes"]) == (2, 0)
