"""The robot-facing policy API (cdp_train.runner.PolicyRunner): the example of docs/robot_policy.md run as written,
the same increments as the simulator's rollouts, the observation checks, the queue, the tactile reference, the
chunking and the device."""

import hashlib
import os
import re
import subprocess
import sys
import tempfile
from contextlib import redirect_stdout
from dataclasses import replace
from io import StringIO
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cdp_data.collect import Job, record_episode
from cdp_data.collect_cli import main as collect_main
from cdp_data.drivers import driver_inputs
from cdp_data.ray_backend import INPUTS_DIR
from cdp_data.segment_cli import main as segment_main
from cdp_sim.config import SimConfig
from cdp_sim.env import InsertionEnv
from cdp_sim.rollout import run_episode
from cdp_train.checkpoint import CheckpointError
from cdp_train.configuration import PolicyConfig
from cdp_train.modeling import DiffusionPolicy
from cdp_train.runner import ObservationError, PolicyDriver, PolicyRunner, make_policy_driver
from cdp_train.train import TrainConfig, train

ROOT = Path(__file__).parents[2]
DOC = ROOT / "docs" / "robot_policy.md"
TINY = (("vit_hidden_dim", 32), ("vit_num_layers", 1), ("vit_num_heads", 2), ("vit_mlp_dim", 32),
        ("unet_down_dims", (16, 32)), ("diffusion_step_embed_dim", 16), ("tactile_width", 16),
        ("force_mlp_dims", (32,)))
SHORT = replace(SimConfig(), task=replace(SimConfig().task, t_max_s=1.5))  # 15 policy steps


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A tiny vision+force policy trained on two scripted demos, at runs/policies/robot under its root."""
    root = tmp_path_factory.mktemp("robot_policy")
    for seed in range(2):
        record_episode(Job("te_mini_umnl_6", seed, "scripted"), root / "demos", SimConfig())
    result = CliRunner().invoke(segment_main, [str(root / "demos"), "--out", str(root / "ds")])
    assert result.exit_code == 0, result.output
    run = root / "runs" / "policies" / "robot"
    train(TrainConfig(dataset=str(root / "ds"), out=str(run), epochs=1, batch_size=8, max_batches_per_epoch=2,
                      policy_overrides=TINY, val_fraction=0.0, modalities=("vision", "force")))
    return run


def _tiny_policy(modalities: set[str], **fields) -> DiffusionPolicy:
    """A random-weights policy small enough to run in milliseconds."""
    torch.manual_seed(0)
    config = PolicyConfig(modalities=frozenset(modalities), wrist_image_shape=(20, 20), wrist_crop_shape=(16, 16),
                          vit_image_size=16, vit_patch_size=8, vit_hidden_dim=16, vit_num_layers=1, vit_num_heads=2,
                          vit_mlp_dim=32, tactile_image_shape=(16, 16), tactile_width=8, tactile_group_channels=4,
                          force_mlp_dims=(16,), state_dim=6 if "state" in modalities else 0, unet_down_dims=(16, 32),
                          unet_n_groups=4, diffusion_step_embed_dim=16, **fields)
    stats = {"action": {"min": [-1e-3] * 3, "max": [1e-3] * 3},
             "observation.wrench": {"mean": [0.0] * 6, "std": [1.0] * 6},
             "observation.state": {"min": [-0.1] * 6, "max": [0.1] * 6}}
    return DiffusionPolicy(config, stats)


def _observation(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Every key the runner knows, at _tiny_policy's sizes."""
    return {"wrist_rgb": rng.integers(0, 256, (20, 20, 3), dtype=np.uint8),
            "tactile_left": rng.integers(0, 256, (16, 16, 3), dtype=np.uint8),
            "tactile_right": rng.integers(0, 256, (16, 16, 3), dtype=np.uint8),
            "wrench": rng.normal(size=6), "tcp_pos": rng.normal(size=3) * 0.01, "target_pos": np.zeros(3)}


class SimulatedRobot:
    """The docs example's robot, played by the simulator: the env's observation is in the runner's conventions."""

    def __init__(self, seed: int):
        self.env = InsertionEnv("te_mini_umnl_6", SHORT)
        self.observation, _ = self.env.reset(seed=seed)
        self.over = False
        self.increments: list[np.ndarray] = []

    def observe(self) -> dict:
        return self.observation

    def move_target_by(self, increment: np.ndarray) -> None:
        self.increments.append(increment)
        self.observation, _, terminated, truncated, _ = self.env.step(np.asarray(increment, dtype=np.float32))
        self.over = terminated or truncated

    def episode_over(self) -> bool:
        return self.over


class RecordedActions:
    def __init__(self):
        self.actions = []

    def on_reset(self, obs, info):
        pass

    def on_step(self, step):
        self.actions.append(step.action)


def test_the_docs_example_runs_a_trained_policy_as_the_simulators_rollouts_do(trained_run, monkeypatch):
    text = DOC.read_text()
    example = text[text.index("## Example"):text.index("## The API")]
    code, printed = re.findall(r"```(?:python|text)\n(.*?)```", example, re.S)
    robot = SimulatedRobot(seed=0)
    monkeypatch.chdir(trained_run.parents[2])
    threads = torch.get_num_threads()
    out = StringIO()
    try:
        with redirect_stdout(out):
            exec(compile(code, str(DOC), "exec"), {"robot": robot})
    finally:
        torch.set_num_threads(threads)
    assert out.getvalue() == printed
    # The registered `policy` driver runs the same runner: the same seed moves the simulated robot alike.
    recorded = RecordedActions()
    result = run_episode(InsertionEnv("te_mini_umnl_6", SHORT), PolicyDriver(PolicyRunner.load(trained_run)), seed=0,
                         observers=[recorded])
    assert result.steps == len(robot.increments) > 1
    assert np.array_equal(np.float32(robot.increments), np.array(recorded.actions))
    assert all(i.shape == (3,) and i.dtype == np.float64 for i in robot.increments)


def test_the_docs_bad_observation_lines_are_what_the_runner_says(trained_run):
    text = DOC.read_text()
    documented = re.search(r"\*\*Bad observations\*\*.*?```\n(.*?)```", text, re.S).group(1).splitlines()
    runner = PolicyRunner.load(trained_run)
    good = {"wrist_rgb": np.zeros((96, 96, 3), np.uint8), "wrench": np.zeros(6), "tcp_pos": np.zeros(3)}
    bad = [{"wrist_rgb": good["wrist_rgb"], "tcp_pos": good["tcp_pos"]},
           good | {"wrist_rgb": np.zeros((480, 640, 3), np.uint8)},
           good | {"wrench": [0.0, 0.0, float("nan"), 0.0, 0.0, 0.0]}]
    said = []
    for observation in bad:
        with pytest.raises(ObservationError) as err:
            runner.next_increment(observation)
        said.append(str(err.value))
    assert said == documented


@pytest.mark.parametrize(("modalities", "keys"), [
    ({"vision"}, ["wrist_rgb"]),
    ({"vision", "force"}, ["wrist_rgb", "wrench"]),
    ({"vision", "force", "tactile"}, ["wrist_rgb", "tactile_left", "tactile_right", "wrench"]),
    ({"force", "state"}, ["wrench", "tcp_pos", "target_pos"]),
])
def test_the_runner_needs_only_the_observations_of_the_policys_modalities(modalities, keys):
    runner = PolicyRunner(_tiny_policy(modalities))
    assert list(runner.observation_fields) == keys
    full = _observation(np.random.default_rng(0))
    increment = runner.next_increment({key: full[key] for key in keys})
    assert increment.shape == (3,) and increment.dtype == np.float64 and np.isfinite(increment).all()


def test_a_missing_observation_is_one_error_naming_the_key():
    runner = PolicyRunner(_tiny_policy({"vision", "force"}))
    observation = _observation(np.random.default_rng(0))
    with pytest.raises(ObservationError) as err:
        runner.next_increment({"wrist_rgb": observation["wrist_rgb"], "tcp_pos": observation["tcp_pos"]})
    assert str(err.value) == ("observation has no 'wrench': the policy (modalities vision+force) reads the wrist "
                              "wrench (Fx, Fy, Fz in N; Tx, Ty, Tz in N·m) as 6 finite numbers; the observation has "
                              "'wrist_rgb', 'tcp_pos'")
    with pytest.raises(ObservationError, match="^an observation is a mapping of keys to arrays, got list$"):
        runner.next_increment([observation["wrist_rgb"]])


WRIST = "the wrist camera's RGB image as a 20x20x3 uint8 array"
WRENCH = r"the wrist wrench \(Fx, Fy, Fz in N; Tx, Ty, Tz in N·m\) as 6 finite numbers"


@pytest.mark.parametrize(("key", "value", "expected"), [
    ("wrist_rgb", np.zeros((480, 640, 3), np.uint8), rf"{WRIST}, got shape \(480, 640, 3\) uint8"),
    ("wrist_rgb", np.zeros((20, 20, 3), np.float32), rf"{WRIST}, got shape \(20, 20, 3\) float32"),
    ("wrist_rgb", np.zeros((20, 20), np.uint8), rf"{WRIST}, got shape \(20, 20\) uint8"),
    ("wrench", [0.0, 0.0, 1.0], rf"{WRENCH}, got shape \(3,\) float64"),
    ("wrench", [0.0, 0.0, float("nan"), 0.0, 0.0, 0.0], rf"{WRENCH}, got \[0.0, 0.0, nan, 0.0, 0.0, 0.0\]"),
    ("wrench", [0.0, 0.0, float("inf"), 0.0, 0.0, 0.0], rf"{WRENCH}, got \[0.0, 0.0, inf, 0.0, 0.0, 0.0\]"),
    ("wrench", [True] * 6, rf"{WRENCH}, got shape \(6,\) bool"),
    ("wrench", ["1"] * 6, rf"{WRENCH}, got shape \(6,\) <U1"),
    ("wrench", [[0.0], [0.0, 1.0]], rf"{WRENCH}, got a list that numpy cannot read as one array"),
    ("tcp_pos", None, r"the measured TCP position \(x, y, z in m\) as 3 finite numbers, got shape \(\) object"),
])
def test_a_wrong_observation_value_is_refused_naming_its_key_and_leaves_the_runner_as_it_was(key, value, expected):
    policy = _tiny_policy({"vision", "force", "state"})
    runner, undisturbed = PolicyRunner(policy, action_steps=1), PolicyRunner(policy, action_steps=1)
    observations = [_observation(np.random.default_rng(i)) for i in range(3)]
    runner.next_increment(observations[0])
    undisturbed.next_increment(observations[0])
    with pytest.raises(ObservationError, match=f"^observation '{key}': expected {expected}$"):
        runner.next_increment(observations[1] | {key: value})
    # Nothing of the refused call was queued: the next plans see the observations an undisturbed runner's see.
    for observation in observations[1:]:
        assert np.array_equal(runner.next_increment(observation), undisturbed.next_increment(observation))


def test_the_runner_plans_a_chunk_every_action_steps_calls_and_pops_queued_increments_between():
    policy = _tiny_policy({"vision", "force"})
    plans = []
    original = policy.predict_action_chunk

    def counting(batch, **kw):
        plans.append({key: tuple(value.shape) for key, value in batch.items()})
        return original(batch, **kw)

    policy.predict_action_chunk = counting
    runner = PolicyRunner(policy, action_steps=3)
    observation = _observation(np.random.default_rng(0))
    queued = []
    for _ in range(7):
        runner.next_increment(observation)
        queued.append(runner.queued_increments)
    assert queued == [2, 1, 0, 2, 1, 0, 2] and len(plans) == 3
    assert plans[0] == {"observation.images.wrist": (1, 2, 3, 20, 20), "observation.wrench": (1, 2, 6)}
    runner.reset()
    assert runner.queued_increments == 0
    runner.next_increment(observation)
    assert len(plans) == 4
    with pytest.raises(ValueError, match=r"^action_steps must be in 1\.\.15, got 16$"):
        PolicyRunner(policy, action_steps=16)


def test_the_same_reset_seed_draws_the_same_increments():
    runner = PolicyRunner(_tiny_policy({"vision", "force"}), action_steps=1)
    observations = [_observation(np.random.default_rng(i)) for i in range(4)]

    def episode(seed: int | None) -> np.ndarray:
        runner.reset(seed=seed)
        return np.array([runner.next_increment(o) for o in observations])

    first = episode(5)
    assert np.array_equal(episode(5), first)
    assert not np.array_equal(episode(6), first)
    assert not np.array_equal(episode(None), episode(None))  # without a seed the noise goes on


def test_the_tactile_reference_is_the_first_observation_after_each_reset():
    runner = PolicyRunner(_tiny_policy({"vision", "force", "tactile"}))
    first, second, third = (_observation(np.random.default_rng(i)) for i in range(3))

    def reference(finger: str) -> np.ndarray:
        chw = runner.observation_batch()[f"observation.images.tactile_{finger}_reference"][0].numpy()
        return np.rint(chw.transpose(1, 2, 0) * 255).astype(np.uint8)

    runner.next_increment(first)
    runner.next_increment(second)
    assert all(np.array_equal(reference(f), first[f"tactile_{f}"]) for f in ("left", "right"))
    runner.reset()
    runner.next_increment(third)
    assert all(np.array_equal(reference(f), third[f"tactile_{f}"]) for f in ("left", "right"))
    # Zeroed tactile: every frame is the reference, so the policy sees no change since the first.
    zeroed = PolicyRunner(_tiny_policy({"vision", "force", "tactile"}), zeroed=frozenset({"tactile"}))
    zeroed.next_increment(first)
    zeroed.next_increment(second)
    batch = zeroed.observation_batch()
    frames, reference = batch["observation.images.tactile_left"][0], batch["observation.images.tactile_left_reference"]
    assert all(torch.equal(frame, reference[0]) for frame in frames)


def test_load_puts_the_policy_on_the_chosen_device_and_refuses_an_unusable_one(trained_run, tmp_path):
    for device in ("cpu", torch.device("cpu")):
        runner = PolicyRunner.load(trained_run, device=device, action_steps=2)
        assert runner.device == torch.device("cpu") and runner.action_steps == 2
        assert next(runner.policy.parameters()).device == torch.device("cpu")
    assert PolicyRunner.load(trained_run / "checkpoint").weights == runner.weights
    with pytest.raises(ValueError, match=r"^device 'gpu' is not a torch device \(such as 'cpu', 'cuda' or 'cuda:1'\)$"):
        PolicyRunner.load(trained_run, device="gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="^device 'cuda': torch finds no CUDA device here$"):
            PolicyRunner.load(trained_run, device="cuda")
    with pytest.raises(CheckpointError, match=f"^{re.escape(str(tmp_path / 'config.json'))}: missing$"):
        PolicyRunner.load(tmp_path)


def test_a_policy_rollout_on_ray_ships_the_checkpoint_and_a_tasks_batch_writes_the_local_pools_bytes(trained_run,
                                                                                                      tmp_path):
    checkpoint = trained_run / "checkpoint"
    assert sorted(map(str, driver_inputs(f"policy:{trained_run}?zero=force"))) == sorted(
        f"checkpoint/{p.name}" for p in checkpoint.iterdir())  # the checkpoint's files, not the rest of the run
    config = tmp_path / "short.toml"
    config.write_text("[task]\nt_max_s = 1.5\n")
    plan = ["--connector", "te_mini_umnl_6", "--episodes", "2", "--seed", "500000", "--config", str(config),
            "--driver", f"policy:{trained_run}"]
    # Two workers: the local pool's processes run torch on one thread, as Ray's tasks do (one thread or two sum
    # the policy's floats in another order, and so move the robot otherwise). Locally one episode at a time; on a
    # Ray of one CPU, one task stepping both episodes together.
    result = CliRunner().invoke(collect_main, [*plan, "--out", str(tmp_path / "local"), "--workers", "2",
                                               "--batch", "1"])
    assert result.exit_code == 0, result.output
    pytest.importorskip("ray")
    code = "import sys\nsys.argv = sys.argv[1:]\nfrom cdp_data.collect_cli import main\nmain()\n"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "RAY_DEFAULT_OBJECT_STORE_MEMORY_PROPORTION": "0.01"}
    ray_run = subprocess.run([sys.executable, "-c", code, "cdp-collect", *plan, "--out", str(tmp_path / "ray"),
                              "--backend", "ray"], cwd=ROOT, capture_output=True, text=True, env=env, timeout=300)
    assert ray_run.returncode == 0, ray_run.stderr[-3000:]
    for name in ("te_mini_umnl_6_s500000.mcap", "te_mini_umnl_6_s500001.mcap"):
        assert (tmp_path / "ray" / name).read_bytes() == (tmp_path / "local" / name).read_bytes()
    model = hashlib.sha256((checkpoint / "model.safetensors").read_bytes()).digest()
    copies = Path(tempfile.gettempdir(), INPUTS_DIR).glob("*/checkpoint/model.safetensors")
    assert any(hashlib.sha256(copy.read_bytes()).digest() == model for copy in copies)


def test_a_policy_driver_samples_with_the_inference_steps_it_is_given_and_records_them(trained_run):
    paper, probe = (make_policy_driver(None, f"{trained_run}{option}") for option in ("", "?inference_steps=20"))
    assert (len(paper.runner.policy.sampler.timesteps), len(probe.runner.policy.sampler.timesteps)) == (2, 20)
    assert probe.runner.config.num_inference_steps == 20 and paper.runner.config.num_inference_steps == 2
    assert paper.describe()["config_hash"] != probe.describe()["config_hash"]
    too_many = "^inference_steps=101: num_inference_steps must be in 1..num_train_timesteps$"
    with pytest.raises(ValueError, match=too_many):
        make_policy_driver(None, f"{trained_run}?inference_steps=101")
