import dataclasses
import warnings

import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from cdp_sim.connectors import load_connector
from cdp_sim.demonstrator import PHASES, ScriptedDemonstrator, make_scripted_driver
from cdp_sim.env import InsertionEnv
from cdp_sim.rollout import run_episode
from tests.conftest import still_config

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def demo_results(connector_names):
    results = {}
    for name in connector_names:
        env = InsertionEnv(name)
        results[name] = [run_episode(env, ScriptedDemonstrator(env.cfg.controller), s) for s in SEEDS]
        env.close()
    return results


def test_scripted_demonstrator_inserts_every_connector(demo_results):
    for name, results in demo_results.items():
        assert all(r.success for r in results), (name, [r.termination_reason for r in results])
        for r in results:
            # Phases never go back; contact is always made (the plug may mate within the step in
            # which the alignment ends, before an insertion step is taken).
            order = [PHASES.index(p) for p in r.phases]
            assert order == sorted(order) and order[0] == 0 and 1 in order, (name, r.seed, r.phases)


def test_contact_penetration_stays_below_a_fifth_of_the_clearance(demo_results):
    for name, results in demo_results.items():
        bound = 0.2 * load_connector(name).clearance_mm * 1e-3
        worst = max(r.max_penetration_m for r in results)
        assert 0 < worst < bound, f"{name}: {worst * 1e6:.1f} µm >= {bound * 1e6:.1f} µm"


def test_turned_plug_does_not_mate(connector_names):
    """Polarization: the plug turned 180° about the insertion axis cannot go in."""
    for name in connector_names:
        env = InsertionEnv(name, still_config(t_max_s=2.5))
        plug = env._ids["plug"]
        env.model.body_quat[plug] = [0.0, 0.0, 0.0, 1.0]
        result = run_episode(env, ScriptedDemonstrator(env.cfg.controller), 0)
        assert not result.success, name
        env.model.body_quat[plug] = [1.0, 0.0, 0.0, 0.0]
        assert run_episode(env, ScriptedDemonstrator(env.cfg.controller), 0).success, name


def _descent_wrenches(socket_offset_x_m: float) -> np.ndarray:
    """All F/T samples while the hand moves straight down over a socket shifted in x."""
    env = InsertionEnv("te_mini_umnl_6", still_config())
    env.reset(seed=0)
    env.model.body_pos[env._ids["socket"], 0] = socket_offset_x_m
    mujoco.mj_forward(env.model, env.data)
    samples = []
    for _ in range(20):
        *_, terminated, truncated, info = env.step(np.array([0.0, 0.0, -0.001]))
        samples.append(info["wrench_samples"])
        if terminated or truncated:
            break
    return np.concatenate(samples)


def test_lateral_misalignment_shows_in_force_and_torque():
    centred, offset = _descent_wrenches(0.0), _descent_wrenches(0.0004)
    # Landing on the chamfer pushes the plug sideways, toward the socket centre, and twists the
    # wrist; a centred plug slides straight in with no lateral signature.
    assert offset[:, 2].max() > 1.0
    assert np.abs(offset[:, 0]).max() > 0.5 and np.abs(offset[:, 4]).max() > 0.005
    assert offset[np.abs(offset[:, 0]).argmax(), 0] > 0
    assert np.abs(centred[:, 0]).max() < 0.15 and np.abs(centred[:, 4]).max() < 0.002


def _tactile_at_grasp(across_m: float):
    env = InsertionEnv("te_mini_umnl_6", still_config())
    env.reset(seed=0)
    plug = env._ids["plug"]
    env.model.body_pos[plug, 0] = env._nominal_plug_pos[0] + across_m
    mujoco.mj_forward(env.model, env.data)
    obs = env._observe(np.zeros(6))
    return obs["tactile_left"].astype(float), obs["tactile_left_depth"]


def test_tactile_images_reveal_the_grasp_offset():
    (img_a, depth_a), (img_b, depth_b) = _tactile_at_grasp(-0.001), _tactile_at_grasp(0.001)
    assert depth_a.max() > 0.0002 and depth_b.max() > 0.0002
    assert np.abs(img_a - img_b).mean() > 2.0
    # The contact patch moves with the plug (left pad: site x is world x).
    cols = np.arange(depth_a.shape[1])
    centroid = [float((d.sum(axis=0) * cols).sum() / d.sum()) for d in (depth_a, depth_b)]
    pixels_per_mm = depth_a.shape[1] / 16.0
    assert centroid[1] - centroid[0] == pytest.approx(2.0 * pixels_per_mm, abs=1.5)


def test_same_seed_gives_identical_observations():
    def rollout(seed):
        env = InsertionEnv("te_mini_umnl_4")
        demo = ScriptedDemonstrator(env.cfg.controller)
        obs, info = env.reset(seed=seed)
        demo.reset(obs, info)
        frames = [obs]
        for _ in range(8):
            obs, *_ = env.step(demo.act(obs, info).action)
            frames.append(obs)
        env.close()
        return frames

    a, b, c = rollout(7), rollout(7), rollout(8)
    for fa, fb in zip(a, b, strict=True):
        for key in fa:
            np.testing.assert_array_equal(fa[key], fb[key], err_msg=key)
    assert not np.array_equal(a[0]["wrist_rgb"], c[0]["wrist_rgb"])


def test_housing_brightness_darkens_the_connector_and_leaves_the_other_draws_alone():
    from cdp_sim.config import RandomizationConfig, SimConfig

    def first_frame(randomization):
        env = InsertionEnv("te_mini_umnl_6", SimConfig(randomization=randomization))
        obs, info = env.reset(seed=3)
        plug = env.model.geom("plug_housing").rgba[:3].copy()
        env.close()
        return obs["wrist_rgb"].astype(float), info["draw"], plug

    own, own_draw, own_rgba = first_frame(RandomizationConfig())
    dark, dark_draw, dark_rgba = first_frame(RandomizationConfig(housing_brightness=(0.15, 0.15)))
    drawn, drawn_draw, _ = first_frame(RandomizationConfig(housing_brightness=(0.1, 1.0)))
    assert own_draw["housing_brightness"] == 1.0 and dark_draw["housing_brightness"] == 0.15
    assert 0.1 <= drawn_draw["housing_brightness"] <= 1.0
    for key in ("socket_offset_m", "grasp_across_m", "colour_shift"):
        assert own_draw[key] == dark_draw[key] == drawn_draw[key]
    np.testing.assert_allclose(dark_rgba, np.clip((own_rgba - own_draw["colour_shift"]) * 0.15
                                                  + own_draw["colour_shift"], 0, 1), atol=1e-6)
    assert dark.mean() < own.mean() - 20  # the housings fill much of the wrist view
    with pytest.raises(ValueError, match="housing_brightness"):
        RandomizationConfig(housing_brightness=(0.5, 0.2))


def test_perturbed_demonstrator_records_its_own_action_and_still_inserts():
    """DART-style demos: the robot is sent a laterally perturbed increment, the recording keeps the
    expert's; the perturbation is drawn from the episode seed and stops once the plug is inserting."""
    env = InsertionEnv("te_mini_umnl_6")

    class Sent:
        def on_reset(self, obs, info):
            self.applied = []

        def on_step(self, step):
            self.applied.append((step.action, step.phase, step.next_info["applied_action"]))

    runs = []
    for seed in (3, 3):
        sent = Sent()
        result = run_episode(env, make_scripted_driver(env, "perturbation_std_m=0.0003"), seed, [sent])
        runs.append((result, sent.applied))
    env.close()
    (result, applied), (_, again) = runs
    assert result.success, result.termination_reason
    lateral_gap = np.array([np.abs(sent[:2] - recorded[:2]).max() for recorded, phase, sent in applied
                            if phase != "insertion"])
    assert lateral_gap.mean() > 1e-4  # the robot was perturbed: ~0.24 mm per axis on average
    assert all(np.allclose(sent, recorded, atol=1e-7) for recorded, phase, sent in applied if phase == "insertion")
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(applied, again, strict=True))


def test_scripted_driver_argument_overrides_its_config():
    env = InsertionEnv("te_mini_umnl_4", still_config())
    demo = make_scripted_driver(env, "perturbation_std_m=0.0002,align_gain=0.4")
    assert (demo.cfg.perturbation_std_m, demo.cfg.align_gain) == (0.0002, 0.4)
    for bad in ("stiffness=3", "align_gain", "align_gain=fast", "perturbation_std_m=-1"):
        with pytest.raises(ValueError):
            make_scripted_driver(env, bad)
    env.close()


def test_grasp_tilt_stiffness_reaches_the_in_hand_hinge():
    from cdp_sim.config import PhysicsConfig, SimConfig

    env = InsertionEnv("te_mini_umnl_4", SimConfig(physics=PhysicsConfig(grasp_tilt_stiffness_nm_per_rad=0.8)))
    hinge = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_JOINT, "plug_tilt")
    assert env.model.jnt_stiffness[hinge] == pytest.approx(0.8)
    env.close()
    with pytest.raises(ValueError, match="grasp_tilt_stiffness"):
        PhysicsConfig(grasp_tilt_stiffness_nm_per_rad=0.0)


def test_gel_shear_shows_in_the_tactile_markers_once_in_contact():
    """Sheared gels let contact push the plug along the pads; the markers move with them, so the change
    since the first frame rises well above the sensor noise in contact and stays at it before. A rigid
    grasp on plain gels (the previous simulator) hardly shows the contact."""
    from cdp_sim.config import PhysicsConfig, SimConfig, TactileConfig

    def tactile_change(cfg: SimConfig) -> tuple[dict, float]:
        env = InsertionEnv("te_mini_umnl_4", cfg)
        obs, info = env.reset(seed=1)
        demo = ScriptedDemonstrator(env.cfg.controller)
        demo.reset(obs, info)
        slides = [env.model.jnt_qposadr[j] for j in range(env.model.njnt)
                  if env.model.joint(j).name.startswith("plug_shear")]
        first, change, shear = obs["tactile_left"].astype(float), {}, 0.0
        while True:
            step = demo.act(obs, info)
            obs, _, terminated, truncated, info = env.step(step.action)
            change.setdefault(step.phase, []).append(np.abs(obs["tactile_left"] - first).mean())
            shear = max([shear, *np.abs(env.data.qpos[slides])])
            if terminated or truncated:
                break
        env.close()
        assert info["success"]
        return {phase: float(np.mean(v)) for phase, v in change.items()}, shear

    # Without F/T noise the demonstrator's force-switched path is the same in both simulators.
    quiet = SimConfig(noise=dataclasses.replace(SimConfig().noise, force_std_n=0.0, torque_std_nm=0.0))
    sheared, shear = tactile_change(quiet)
    stiff = PhysicsConfig(grasp_tilt_stiffness_nm_per_rad=2.0, grasp_shear_stiffness_n_per_m=float("inf"))
    plain = TactileConfig(marker_pitch_m=0.0)
    rigid, no_shear = tactile_change(dataclasses.replace(quiet, physics=stiff, tactile=plain))
    assert shear > 5e-5 and no_shear == 0  # 1-2 N of contact over 1e4 N/m moves the plug ~0.1 mm in hand
    assert sheared["alignment"] > 1.3 * sheared["approach"]
    assert rigid["alignment"] < 1.15 * rigid["approach"]  # the rigid grasp's contact hardly shows
    with pytest.raises(ValueError, match="grasp_shear_stiffness"):
        PhysicsConfig(grasp_shear_stiffness_n_per_m=0.0)


def test_a_slipped_plug_moves_its_imprint_and_the_aligned_pose_but_not_the_markers():
    """Slip is the housing sliding over the gels: the imprint and the pose the plug must be aligned to move
    with it, while the gel (and its markers) relaxes back to rest."""
    from cdp_sim.config import PhysicsConfig, SimConfig
    never_slips = InsertionEnv("te_mini_umnl_4").model
    assert not [j for j in range(never_slips.njnt) if never_slips.joint(j).name.startswith("plug_slip")]
    env = InsertionEnv("te_mini_umnl_4", SimConfig(physics=PhysicsConfig(grasp_slip_force_n=1.5)))
    obs, info = env.reset(seed=0)
    slip_x = env.model.jnt_qposadr[mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_JOINT, "plug_slip_x")]
    env.data.qpos[slip_x] += 0.0005
    mujoco.mj_forward(env.model, env.data)
    pad = env.pads["left"]
    depth, hit, hits = pad._contact(env.model, env.data)
    assert np.abs(depth - obs["tactile_left_depth"]).max() > 1e-4  # the imprint's edge moved
    assert np.abs(env._gel_displacement(hits)).max() < 2e-5  # the gel did not
    moved = env._compute_privileged()["aligned_tcp_xy_m"]
    assert moved[0] == pytest.approx(info["privileged"]["aligned_tcp_xy_m"][0] - 0.0005, abs=1e-9)
    with pytest.raises(ValueError, match="grasp_slip_force_n"):
        PhysicsConfig(grasp_slip_force_n=0.0)


def test_demonstrator_follows_a_plug_that_slips_up_the_fingers():
    """A grip weaker than the insertion force lets the plug slide up in hand as it is pressed home; the
    demonstrator's mated height follows it, and it still inserts."""
    from cdp_sim.config import PhysicsConfig, SimConfig
    env = InsertionEnv("te_mini_umnl_4", SimConfig(physics=PhysicsConfig(grasp_slip_force_n=1.0)))
    result = run_episode(env, ScriptedDemonstrator(env.cfg.controller), 0)
    assert result.success
    assert env._slip_m()[2] > 3e-4


def test_demonstrator_can_centre_the_tilted_tip_instead_of_the_upright_one():
    """On a soft gel twist the plug tilts in hand under contact; ``align_actual_tip`` centres the tip itself."""
    from cdp_sim.config import PhysicsConfig, SimConfig

    env = InsertionEnv("te_mini_umnl_4", SimConfig(physics=PhysicsConfig(grasp_tilt_stiffness_nm_per_rad=0.1)))

    def tip_error_in_alignment(argument):
        demo = make_scripted_driver(env, argument)
        obs, info = env.reset(seed=4)
        demo.reset(obs, info)
        errors = []
        for _ in range(60):
            step = demo.act(obs, info)
            obs, _, terminated, truncated, info = env.step(step.action)
            if demo.phase == "alignment":
                p = info["privileged"]
                errors.append(np.abs(np.subtract(p["plug_tip_m"][:2], p["socket_xy_m"])).max())
            if terminated or truncated:
                break
        return info["success"], np.median(errors[-3:])

    upright_success, upright_error = tip_error_in_alignment("")
    actual_success, actual_error = tip_error_in_alignment("align_actual_tip=true")
    assert actual_success and actual_error < 0.5 * upright_error, (upright_error, actual_error)
    with pytest.raises(ValueError, match="needs a JSON value"):
        make_scripted_driver(env, "align_actual_tip=yes")


def test_demonstrator_standing_the_plug_upright_in_the_socket_frees_a_wedged_plug_sooner():
    """The hand drifts 2 mm sideways once the tip is 1 mm in, as a policy's does before it jams; the tilted
    plug wedges. Servoing the hand upright over the socket from then on frees it faster than centring the tip."""
    from cdp_sim.config import PhysicsConfig, SimConfig

    env = InsertionEnv("te_mini_umnl_4", SimConfig(physics=PhysicsConfig(grasp_tilt_stiffness_nm_per_rad=0.1)))

    def insertion_time_after_drift(argument):
        demo = make_scripted_driver(env, argument)
        obs, info = env.reset(seed=0)
        demo.reset(obs, info)
        drifted = 0
        for _ in range(120):
            action = demo.act(obs, info).action.copy()
            if -info["privileged"]["plug_tip_m"][2] > 0.001 and drifted < 4:
                action[:] = [0.0005, 0.0, -0.001]
                drifted += 1
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        assert drifted == 4 and info["success"], argument
        return info["time_s"]

    tip_centred = insertion_time_after_drift("align_actual_tip=true")
    upright = insertion_time_after_drift("align_actual_tip=true,upright_in_socket_m=0.0005")
    assert upright < 0.7 * tip_centred, (upright, tip_centred)


def test_demonstrator_labels_a_hard_press_with_a_back_off_the_controller_can_apply():
    """A policy that keeps pressing on the socket face drives the target far below the hand; the expert's
    label (press only press_force_n) then backs off, by no more than the controller's increment limit."""
    env = InsertionEnv("te_mini_umnl_4")
    expert = ScriptedDemonstrator(env.cfg.controller)
    obs, info = env.reset(seed=0)
    expert.reset(obs, info)
    for _ in range(40):
        label = expert.act(obs, info)
        obs, _, terminated, truncated, info = env.step(np.array([0.0, 0.0, -0.002]))  # the hand presses on
        if terminated or truncated:
            break
    assert expert.phase == "alignment" and obs["tcp_pos"][2] - obs["target_pos"][2] > 0.01
    limit = env.cfg.controller.max_increment_m
    assert np.abs(label.action).max() <= limit and label.action[2] == pytest.approx(limit)


def test_env_passes_gymnasium_checker():
    env = InsertionEnv("usb_a")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker's advice to normalise the Box action space
        check_env(env, skip_render_check=True)


def test_wrist_camera_sees_the_socket_before_contact():
    env = InsertionEnv("te_mini_umnl_6", still_config())
    far, _ = env.reset(seed=0)
    env.model.body_pos[env._ids["socket"], :2] = [0.02, 0.0]  # socket out of the picture
    mujoco.mj_forward(env.model, env.data)
    without_socket = env._observe(np.zeros(6))["wrist_rgb"].astype(float)
    assert np.abs(far["wrist_rgb"].astype(float) - without_socket).mean() > 3.0


def test_timeout_and_safety_terminations_are_reported():
    env = InsertionEnv("te_mini_umnl_6", still_config(t_max_s=0.5))
    env.reset(seed=0)
    reason = None
    for _ in range(10):
        *_, terminated, truncated, info = env.step(np.zeros(3))
        if terminated or truncated:
            reason = info["termination_reason"]
            break
    assert truncated and reason == "timeout"
    env.reset(seed=0)
    for _ in range(10):
        *_, terminated, truncated, info = env.step(np.array([0.002, 0.0, 0.0]))
        if terminated:
            break
    assert info["termination_reason"] == "safety_xy" and not info["success"]


def test_episode_strip_is_a_png_of_wrist_and_tactile_frames(tmp_path):
    import cv2

    from cdp_sim.strip import save_episode_strip

    path = save_episode_strip("te_mini_umnl_6", 0, tmp_path / "strip.png", frames=3)
    image = cv2.imread(str(path))
    assert image is not None and image.shape[0] > 4 * 100 and image.shape[1] > 3 * 100
    assert image.std() > 20  # not a blank canvas
    assert list(tmp_path.iterdir()) == [path]  # written atomically, no temp file left
