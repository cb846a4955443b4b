"""The simulator as a benchmark: the gymnasium registration and LeRobot's observation layout (issue #31, 1-2)."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cdp_sim  # noqa: F401  (registers the envs)
from cdp_data.lerobot_export import STATE_NAMES as EXPORT_STATE_NAMES
from cdp_sim.connectors import shipped_connector_names
from cdp_sim.lerobot_env import (
    STATE_NAMES,
    LeRobotObservation,
    LeRobotPolicy,
    lerobot_observation,
    make_env,
    policy_batch,
    task_description,
)
from cdp_sim.registration import ENV_ID, connector_env_id, make_insertion_env

SEED = 500_000  # development range: cdp_sim/seeds.py
SIDESTEP = np.array([0.002, 0.0, 0.0], np.float32)  # out of the safety box in a few steps


def test_generic_and_per_connector_ids_are_registered():
    assert ENV_ID in gym.registry
    for name in shipped_connector_names():
        assert gym.spec(connector_env_id(name)).kwargs == {"connector": name}
    env = gym.make(connector_env_id("usb_a"))
    assert env.unwrapped.spec_connector.name == "usb_a" and env.unwrapped.spec.id == connector_env_id("usb_a")
    env.close()


def test_registered_env_passes_the_checker_and_renders_the_wrist_image():
    env = gym.make(ENV_ID, connector="usb_a", render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker's advice on unbounded Boxes and the unnormalised action
        check_env(env.unwrapped)
    obs, _ = env.reset(seed=SEED)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == obs["wrist_rgb"].shape
    np.testing.assert_array_equal(frame, obs["wrist_rgb"])
    env.close()


def test_a_seed_gives_the_same_episode_and_another_seed_another():
    first, second = gym.make(ENV_ID), gym.make(ENV_ID)
    a, info_a = first.reset(seed=SEED)
    b, info_b = second.reset(seed=SEED)
    c, info_c = second.reset(seed=SEED + 1)
    np.testing.assert_array_equal(a["wrist_rgb"], b["wrist_rgb"])
    assert info_a["draw"] == info_b["draw"] != info_c["draw"]
    first.close()
    second.close()


def test_keywords_take_a_settings_file_and_refuse_an_unknown_observation_type(tmp_path):
    settings = tmp_path / "short.toml"
    settings.write_text("[task]\nt_max_s = 0.3\n")
    env = gym.make(ENV_ID, config=str(settings))
    env.reset(seed=SEED)
    truncated = [env.step(np.zeros(3, np.float32))[3] for _ in range(3)]
    assert truncated == [False, False, True]
    env.close()
    with pytest.raises(ValueError, match="obs_type must be one of native, lerobot"):
        gym.make(ENV_ID, obs_type="pixels")


def test_vector_env_steps_on_when_one_env_ends_within_a_step():
    """Each env's per-tick samples are stacked into one array: an episode ending within a step has fewer ticks."""
    envs = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="sync")
    envs.reset(seed=SEED)
    ticks = envs.envs[0].unwrapped.cfg.ticks_per_action
    ended = False
    for _ in range(6):
        _, _, terminated, _, info = envs.step(np.stack([np.zeros(3, np.float32), SIDESTEP]))
        assert info["wrench_samples"].shape == (2, ticks, 6)
        if terminated[1]:
            ended = True
            count = info["sample_count"][1]
            assert info["termination_reason"][1] == "safety_xy" and 0 < count < ticks
            assert np.isnan(info["wrench_samples"][1, count:]).all()
            assert not np.isnan(info["wrench_samples"][1, :count]).any()
    assert ended and not terminated[0]
    envs.close()


@pytest.mark.slow
def test_async_vector_env_runs_its_envs_in_spawned_workers():
    envs = gym.make_vec(connector_env_id("te_mini_umnl_6"), num_envs=2, vectorization_mode="async",
                        vector_kwargs={"context": "spawn"})
    obs, info = envs.reset(seed=SEED)
    assert obs["wrist_rgb"].shape == (2, 96, 96, 3) and list(info["seed"]) == [SEED, SEED + 1]
    obs, reward, terminated, truncated, info = envs.step(np.zeros((2, 3), np.float32))
    assert reward.shape == (2,) and not terminated.any() and list(info["sample_count"]) == [50, 50]
    envs.close()


def test_lerobot_layout_is_the_lerobot_exports_with_tactile_at_the_wrists_size():
    env = gym.make(ENV_ID, connector="te_umnl_15", obs_type="lerobot")
    obs, info = env.reset(seed=SEED)
    assert env.observation_space.contains(obs)
    assert set(obs) == {"pixels", "agent_pos", "wrench"} and set(obs["pixels"]) == {"wrist", "tactile_left",
                                                                                     "tactile_right"}
    assert all(image.shape == (96, 96, 3) and image.dtype == np.uint8 for image in obs["pixels"].values())
    native = env.unwrapped._last_obs
    np.testing.assert_array_equal(obs["pixels"]["wrist"], native["wrist_rgb"])
    np.testing.assert_allclose(obs["agent_pos"], np.concatenate([native["tcp_pos"], native["target_pos"],
                                                                 native["wrench"]]))
    assert obs["agent_pos"].dtype == np.float32 and obs["wrench"].shape == (6,)
    assert STATE_NAMES == EXPORT_STATE_NAMES
    assert env.get_wrapper_attr("task") == env.get_wrapper_attr("task_description") == \
        "insert the TE Universal MATE-N-LOK 15-pos (white) plug into its socket"
    assert env.get_wrapper_attr("_max_episode_steps") == 120 and info["is_success"] is False
    _, _, _, _, info = env.step(np.zeros(3, np.float32))
    assert info["is_success"] is False
    env.close()


def test_lerobot_layout_passes_the_checker():
    env = make_insertion_env("usb_a", obs_type="lerobot")
    assert isinstance(env, LeRobotObservation)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)
    env.close()


def test_policy_batch_is_what_lerobots_loop_hands_a_policy():
    env = gym.make(ENV_ID, obs_type="lerobot")
    obs, _ = env.reset(seed=SEED)
    batch = policy_batch(obs, "insert it")
    assert set(batch) == {"observation.images.wrist", "observation.images.tactile_left",
                          "observation.images.tactile_right", "observation.state", "observation.wrench", "task"}
    for camera in ("wrist", "tactile_left", "tactile_right"):
        images = batch[f"observation.images.{camera}"]
        assert images.shape == (1, 3, 96, 96) and images.dtype == np.float32 and 0 <= images.min() <= images.max() <= 1
        np.testing.assert_allclose(images[0].transpose(1, 2, 0) * 255, obs["pixels"][camera], atol=1e-3)
    assert batch["observation.state"].shape == (1, 12) and batch["observation.wrench"].shape == (1, 6)
    assert batch["task"] == ["insert it"]
    stacked = {"pixels": {k: np.stack([v, v]) for k, v in obs["pixels"].items()},
               "agent_pos": np.stack([obs["agent_pos"]] * 2), "wrench": np.stack([obs["wrench"]] * 2)}
    two = policy_batch(stacked, ["a", "b"])
    assert two["observation.images.wrist"].shape == (2, 3, 96, 96) and two["task"] == ["a", "b"]
    env.close()


def test_lerobot_policy_gets_the_batch_and_its_action_drives_the_env():
    torch = pytest.importorskip("torch")

    class RecordingPolicy(torch.nn.Module):  # LeRobot's policy interface: reset(), select_action(batch) -> (B, 3)
        def __init__(self):
            super().__init__()
            self.weight = torch.nn.Parameter(torch.zeros(1))
            self.batches, self.resets = [], 0

        def reset(self):
            self.resets += 1

        def select_action(self, batch):
            self.batches.append(batch)
            return torch.tensor([[0.0, 0.0, -0.001]])

    env = gym.make(ENV_ID, connector="usb_a")
    obs, info = env.reset(seed=SEED)
    policy = LeRobotPolicy(RecordingPolicy(), "usb_a")
    policy.reset(obs, info)
    action = policy(obs, info)
    batch = policy.policy.batches[0]
    assert policy.policy.resets == 1 and action.shape == (3,) and action[2] == pytest.approx(-0.001)
    assert batch["observation.images.tactile_left"].shape == (1, 3, 96, 96)
    assert batch["observation.images.tactile_left"].dtype == torch.float32
    assert batch["task"] == [task_description("usb_a")]
    torch.testing.assert_close(batch["observation.state"],
                               torch.from_numpy(policy_batch(lerobot_observation(obs), "")["observation.state"]))
    env.step(action)
    env.close()


def test_envhub_make_env_gives_one_vector_env_per_connector_task():
    suites = make_env(n_envs=1, connectors=["usb_a", "molex_6"])
    tasks = suites["contactdp"]
    assert sorted(tasks) == [0, 1]
    assert tasks[1].call("task_description") == (task_description("molex_6"),)
    assert tasks[0].call("_max_episode_steps") == (120,)
    obs, _ = tasks[0].reset(seed=SEED)
    assert obs["pixels"]["wrist"].shape == (1, 96, 96, 3) and obs["agent_pos"].shape == (1, 12)
    for envs in tasks.values():
        envs.close()
