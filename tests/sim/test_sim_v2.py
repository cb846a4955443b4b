"""Simulator v2 (issue #26): the v2 profile, the latch, the lateral-force guard, the gel grasp's limits and what the
demonstrator knows — each a setting that is off in v1."""

import dataclasses
import warnings
from dataclasses import replace

import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from cdp_sim.config import (
    LatchConfig,
    PhysicsConfig,
    RandomizationConfig,
    SimConfig,
    TaskConfig,
    load_sim_config,
    shipped_profile_names,
)
from cdp_sim.connectors import load_connector
from cdp_sim.demonstrator import DemonstratorConfig, ScriptedDemonstrator, make_scripted_driver
from cdp_sim.env import InsertionEnv
from cdp_sim.errors import ConfigError
from cdp_sim.latch import Latch
from cdp_sim.rollout import run_episode
from cdp_sim.scene import build_scene_xml
from tests.conftest import still_config

V2_JOINTS = {"plug_roll", "plug_yaw", "plug_compress_y"}


def _joint_names(model: mujoco.MjModel) -> set[str]:
    return {model.joint(j).name for j in range(model.njnt)}


class Scripted:
    """Fixed increments: ``plan`` is a list of (steps, (dx, dy, dz))."""

    name = "fixed"

    def __init__(self, plan):
        self.actions = [np.array(a, float) for n, a in plan for _ in range(n)]

    def reset(self, obs, info):
        self.i = 0

    def act(self, obs, info):
        action = self.actions[min(self.i, len(self.actions) - 1)]
        self.i += 1
        return dataclasses.make_dataclass("Step", ["action", "phase", "executed"])(action, "fixed", None)


def test_v2_is_a_shipped_profile_for_the_simulator_and_the_demonstrator():
    assert "v2" in shipped_profile_names()
    cfg = load_sim_config("v2")
    assert cfg.task.success == "latched" and cfg.latch.detent_force_n > 0
    assert np.isfinite(cfg.task.lateral_force_limit_n) and np.isfinite(cfg.physics.grasp_roll_stiffness_nm_per_rad)
    env = InsertionEnv("te_mini_umnl_6", cfg)
    demonstrator = make_scripted_driver(env, "v2,perturbation_std_m=0.0003")
    assert demonstrator.cfg.approach_speed_m_s < 0.01 and not demonstrator.cfg.follow_in_hand_slip
    assert demonstrator.cfg.perturbation_std_m == 0.0003  # overrides after the profile
    assert env.observation_space["wrist_rgb"].shape == (96, 96, 3)  # cropped to the connector region
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)
    env.close()


def test_unknown_profile_and_a_profile_after_overrides_are_refused_in_one_line(tmp_path):
    with pytest.raises(ConfigError, match=r"^v3: no such settings file or shipped profile \(profiles: v2"):
        load_sim_config("v3")
    with pytest.raises(ConfigError, match="file not found"):
        load_sim_config(tmp_path / "v2.toml")  # a path is never taken for a profile name
    with pytest.raises(ValueError, match="a settings profile may only come first"):
        make_scripted_driver(InsertionEnv("te_mini_umnl_4"), "perturbation_std_m=0.0003,v2")


def test_latched_success_without_a_latch_is_a_config_error(tmp_path):
    path = tmp_path / "sim.toml"
    path.write_text('[task]\nsuccess = "latched"\n')
    with pytest.raises(ConfigError, match=r"sim.toml: task: success = 'latched' needs a latch"):
        load_sim_config(path)
    path.write_text('[task]\nsuccess = "click"\n')
    with pytest.raises(ConfigError, match="success must be one of depth, latched"):
        load_sim_config(path)


def test_latch_resists_over_its_detent_then_clicks_and_the_contacts_drag_against_the_motion():
    latch = Latch(LatchConfig(detent_force_n=2.5, detent_travel_m=0.0008, latched_above_mated_m=0.0003,
                              contact_drag_n_per_pin=0.1), mating_depth_m=0.0075, pin_engagement_depth_m=0.0035,
                  pins=6)
    assert latch.force_up_n(0.002) == 0.0  # above the pins
    depths = np.linspace(0.0036, 0.00725, 400)  # the catch from 6.4 mm, the click at 7.2 mm
    forces = np.array([latch.force_up_n(d) for d in depths])
    assert latch.latched and forces[-1] == pytest.approx(0.6)
    drag = forces[(depths > 0.004) & (depths < 0.0064)]
    assert drag == pytest.approx(0.6, abs=1e-9)  # 6 pins x 0.1 N while advancing
    over_catch = forces[(depths > 0.0064) & (depths < 0.0072)]
    assert over_catch.max() == pytest.approx(0.6 + 2.5, abs=0.01)
    assert latch.force_up_n(0.0070) == pytest.approx(-0.6)  # backing out: the drag reverses, the latch holds
    latch.reset()
    assert not latch.latched


def test_success_is_latched_not_depth_alone():
    """A latch the demonstrator cannot push through leaves the plug deep enough for v1's depth rule, unlatched."""
    v2 = load_sim_config("v2")
    stiff = replace(v2, latch=replace(v2.latch, detent_force_n=40.0, detent_travel_m=0.0004),
                    task=replace(v2.task, t_max_s=22.0))
    env = InsertionEnv("te_mini_umnl_4", stiff)
    result = run_episode(env, make_scripted_driver(env, "v2"), 500_000)
    depth = -env.data.xpos[env._ids["plug"], 2]
    assert not result.success and not result.latched and result.termination_reason == "timeout"
    assert depth >= env.layout.mating_depth_m - v2.task.success_depth_margin_m
    env.close()


def test_v2_demo_lasts_like_a_real_insertion_and_the_wrench_feels_the_latch():
    cfg = load_sim_config("v2")
    env = InsertionEnv("te_mini_umnl_4", cfg)
    result = run_episode(env, make_scripted_driver(env, "v2"), 500_001)
    assert result.success and result.latched
    assert result.steps >= 80 and result.phases.count("insertion") >= 10 * 8
    # The detent and 4 pins' drag (2.5 + 0.4 N) are pushed through on top of the press.
    assert result.peak_fz_n > cfg.latch.detent_force_n + 4 * cfg.latch.contact_drag_n_per_pin
    assert result.max_penetration_m < 0.2 * env.spec_connector.clearance_mm * 1e-3
    env.close()


def test_lateral_force_guard_stops_a_sideways_push_in_the_socket():
    def push(cfg):
        env = InsertionEnv("te_mini_umnl_6", cfg)
        result = run_episode(env, Scripted([(9, (0, 0, -0.001)), (20, (0.001, 0, 0))]), 0)
        env.close()
        return result

    guarded = push(still_config(lateral_force_limit_n=5.0))
    assert guarded.termination_reason == "lateral_force_limit" and not guarded.success
    assert push(still_config()).termination_reason != "lateral_force_limit"  # v1: no guard
    with pytest.raises(ValueError, match="lateral_force_limit_n"):
        TaskConfig(lateral_force_limit_n=0.0)


def test_gel_grasp_rolls_yaws_and_compresses_only_where_configured():
    v1 = SimConfig()
    spec = load_connector("te_mini_umnl_6")
    assert not V2_JOINTS & _joint_names(InsertionEnv(spec, v1).model)
    soft = replace(v1, physics=replace(v1.physics, grasp_roll_stiffness_nm_per_rad=0.6,
                                       grasp_yaw_stiffness_nm_per_rad=0.5, grasp_normal_stiffness_n_per_m=3e4,
                                       grasp_slip_force_n=6.0))
    model = mujoco.MjModel.from_xml_string(build_scene_xml(spec, soft))
    assert _joint_names(model) >= V2_JOINTS and "plug_carrier" in {model.body(b).name for b in range(model.nbody)}
    with pytest.raises(ValueError, match="grasp_yaw_stiffness_nm_per_rad"):
        PhysicsConfig(grasp_yaw_stiffness_nm_per_rad=0.0)

    def pushed_across_the_pads(cfg):
        """In-hand shift across the pads (m) and roll (rad) after pushing the inserted plug against a y wall."""
        env = InsertionEnv(spec, replace(cfg, noise=still_config().noise,
                                         randomization=still_config().randomization))
        result = run_episode(env, Scripted([(9, (0, 0, -0.001)), (4, (0, 0.0005, 0))]), 0)
        truth = env._compute_privileged()
        roll = 2 * np.arcsin(truth["plug_in_gripper_quat_wxyz"][1])
        env.close()
        return result, abs(truth["plug_in_gripper_m"][1]), abs(roll)

    _, shift_v1, roll_v1 = pushed_across_the_pads(v1)
    result, shift, roll = pushed_across_the_pads(soft)
    assert shift_v1 < 1e-6 and roll_v1 < 1e-4
    assert shift > 2e-5 and roll > np.deg2rad(0.1), result.termination_reason


def test_a_firmer_grip_presses_deeper_into_the_gels_and_holds_against_more_force():
    def reset(scale):
        cfg = replace(still_config(), physics=replace(PhysicsConfig(), grasp_slip_force_n=4.0),
                      randomization=replace(still_config().randomization, grip_force_scale=(scale, scale)))
        env = InsertionEnv("te_mini_umnl_6", cfg)
        obs, info = env.reset(seed=3)
        slip = env.model.dof_frictionloss[env._slip_dofs].copy()
        env.close()
        return obs, info, slip

    loose, loose_info, loose_slip = reset(0.75)
    firm, firm_info, firm_slip = reset(1.25)
    nominal, nominal_info, _ = reset(1.0)
    assert firm["tactile_left_depth"].max() > nominal["tactile_left_depth"].max() > loose["tactile_left_depth"].max()
    assert np.abs(firm["tactile_left"].astype(float) - loose["tactile_left"]).mean() > 1.0
    assert firm_slip == pytest.approx([5.0, 5.0]) and loose_slip == pytest.approx([3.0, 3.0])
    assert firm_info["draw"]["grip_force_scale"] == 1.25 and nominal_info["draw"]["grip_force_scale"] == 1.0
    with pytest.raises(ValueError, match="grip_force_scale"):
        RandomizationConfig(grip_force_scale=(1.2, 0.8))


def test_demonstrator_keeps_its_reset_pose_unless_told_to_follow_in_hand_slip():
    cfg = SimConfig(physics=PhysicsConfig(grasp_slip_force_n=1.0))
    env = InsertionEnv("te_mini_umnl_4", cfg)
    obs, info = env.reset(seed=0)
    slipped = {**info, "privileged": {**info["privileged"], "mated_tcp_z_m": info["privileged"]["mated_tcp_z_m"] - 1e-3,
                                      "aligned_tcp_xy_m": [0.001, 0.002]}}
    for follow, expected in ((True, slipped), (False, info)):
        demonstrator = make_scripted_driver(env, f"follow_in_hand_slip={'true' if follow else 'false'}")
        demonstrator.reset(obs, info)
        demonstrator.act(obs, slipped)
        assert demonstrator._mated_z == expected["privileged"]["mated_tcp_z_m"]
        assert list(demonstrator._aligned_xy) == list(expected["privileged"]["aligned_tcp_xy_m"])
    assert ScriptedDemonstrator(cfg.controller).cfg.follow_in_hand_slip  # v1 as before
    env.close()


def test_same_seed_gives_the_same_v2_episode():
    cfg = load_sim_config("v2")
    cfg = replace(cfg, randomization=replace(cfg.randomization, housing_brightness=(0.5, 1.0)))
    runs = []
    for _ in range(2):
        env = InsertionEnv("te_mini_umnl_6", cfg)
        obs, info = env.reset(seed=500_123)
        frames = [obs]
        for _ in range(4):
            obs, *_ = env.step(np.array([0.0003, -0.0002, -0.0008]))
            frames.append(obs)
        runs.append((info["draw"], frames))
        env.close()
    assert runs[0][0] == runs[1][0]
    for a, b in zip(runs[0][1], runs[1][1], strict=True):
        for key in a:
            assert np.array_equal(a[key], b[key]), key


def test_recorded_episode_metadata_holds_penetration_forces_and_the_latch(tmp_path):
    from cdp_data.mcap_reader import read_episode
    from cdp_data.recorder import EpisodeRecorder

    def record(cfg, name):
        env = InsertionEnv("te_mini_umnl_6", cfg)
        recorder = EpisodeRecorder(tmp_path / name, "scripted")
        result = run_episode(env, ScriptedDemonstrator(cfg.controller), 0, observers=[recorder])
        recorder.finish(result, cfg)
        env.close()
        return read_episode(tmp_path / name).metadata, result

    short = TaskConfig(t_max_s=0.3)
    meta, result = record(SimConfig(task=short), "v1.mcap")
    assert meta["max_penetration_m"] == result.max_penetration_m and meta["peak_fz_n"] == result.peak_fz_n
    assert "max_wall_penetration_m" in meta and "peak_lateral_force_n" in meta and "latched" not in meta
    meta, _ = record(SimConfig(task=short, latch=LatchConfig(detent_force_n=2.0)), "latch.mcap")
    assert meta["latched"] is False


def test_demonstrator_taught_for_the_grasp_centres_the_tilted_tip_it_started_with():
    """x* for the grasp as held: a plug tilted in hand has its tip beside the upright plug's aligned pose."""
    cfg = replace(still_config(), randomization=replace(still_config().randomization, grasp_tilt_deg=1.0))
    env = InsertionEnv("te_mini_umnl_4", cfg)
    obs, info = env.reset(seed=0)
    truth = info["privileged"]
    upright = make_scripted_driver(env, None)
    taught = make_scripted_driver(env, "align_grasped_tip=true")
    for demonstrator in (upright, taught):
        demonstrator.reset(obs, info)
    assert np.allclose(upright._aligned_xy, truth["aligned_tcp_xy_m"])
    tip_over_socket = np.add(taught._aligned_xy, truth["plug_in_gripper_m"][:2])
    assert np.allclose(tip_over_socket, truth["socket_xy_m"], atol=1e-9)
    assert abs(taught._aligned_xy[0] - upright._aligned_xy[0]) > 1e-4  # the tilt moved the tip by over 0.1 mm
    env.close()


def test_bench_brightness_darkens_the_bench_and_leaves_the_other_draws_alone():
    def first_frame(bench):
        cfg = replace(still_config(), randomization=replace(still_config().randomization, bench_brightness=bench))
        env = InsertionEnv("te_mini_umnl_6", cfg)
        obs, info = env.reset(seed=5)
        env.close()
        return obs["wrist_rgb"].astype(float), info["draw"]

    own, own_draw = first_frame((1.0, 1.0))
    dark, dark_draw = first_frame((0.4, 0.4))
    changed = np.abs(own - dark).max(axis=-1) > 2
    assert 0.2 < changed.mean() < 0.95  # the bench darkens, the connector and the fingers do not
    assert dark[changed].mean() < own[changed].mean()
    assert {k: v for k, v in dark_draw.items() if k != "bench_brightness"} == \
        {k: v for k, v in own_draw.items() if k != "bench_brightness"}
    with pytest.raises(ValueError, match="bench_brightness"):
        RandomizationConfig(bench_brightness=(0.0, 1.0))


def test_the_slip_stops_after_its_travel_so_pressing_on_raises_the_force_to_the_limit():
    v2 = load_sim_config("v2")
    still = replace(v2, randomization=replace(v2.randomization, socket_offset_xy_m=0.0, grasp_offset_across_m=0.0,
                                              grasp_offset_along_m=0.0, grasp_tilt_deg=0.0,
                                              grip_force_scale=(1.0, 1.0)))

    def press(travel_m: float):
        """The plug 3 mm off the socket's axis, on its face, pressed down: the largest in-hand slip (mm) and Fz."""
        physics = replace(still.physics, grasp_slip_travel_m=travel_m)
        env = InsertionEnv("te_mini_umnl_6", replace(still, physics=physics))
        obs, info = env.reset(seed=500_000)
        start, shift, fz = np.array(info["privileged"]["plug_in_gripper_m"]), 0.0, 0.0
        for action in [(0.001, 0.0, 0.0)] * 3 + [(0.0, 0.0, -0.001)] * 50:
            obs, _, terminated, _, info = env.step(np.array(action))
            shift = max(shift, 1e3 * float(np.linalg.norm(np.array(info["privileged"]["plug_in_gripper_m"]) - start)))
            fz = max(fz, abs(float(obs["wrench"][2])))
            if terminated:
                break
        env.close()
        return shift, fz, info["termination_reason"]

    assert v2.physics.grasp_slip_travel_m == 0.003
    slid, slid_fz, _ = press(float("inf"))
    stopped, stopped_fz, reason = press(0.003)
    assert slid > 20 and slid_fz < 10  # no stop: the housing slides on through the hand at the slip force
    assert reason == "force_limit" and stopped_fz > 20  # against the stop the force rises
    assert stopped < 4.0  # 3 mm of slip, the gels' shear and roll: the stop holds at the force limit (soft: 9 mm)
    with pytest.raises(ValueError, match="grasp_slip_travel_m"):
        PhysicsConfig(grasp_slip_travel_m=0.0)


def test_demonstrator_slides_no_faster_than_its_align_speed_so_the_alignment_lasts():
    cfg = load_sim_config("v2")

    def alignment_steps(option: str) -> list[np.ndarray]:
        env = InsertionEnv("te_mini_umnl_6", cfg)
        obs, info = env.reset(seed=500_001)  # the socket 2.3 mm off the start
        demonstrator = make_scripted_driver(env, f"v2{option}")
        demonstrator.reset(obs, info)
        lateral = []
        for _ in range(200):
            step = demonstrator.act(obs, info)
            if step.phase == "insertion":
                break
            if step.phase == "alignment":
                lateral.append(step.action[:2])
            obs, _, terminated, truncated, info = env.step(step.action)
            assert not (terminated or truncated)
        env.close()
        return lateral

    capped, free = alignment_steps(",align_speed_m_s=0.001"), alignment_steps(",align_speed_m_s=Infinity")
    assert max(np.hypot(*a) for a in capped) <= 0.001 / cfg.controller.policy_rate_hz + 1e-12
    assert max(np.hypot(*a) for a in free) > 0.0003
    assert len(capped) >= 2 * len(free)


def test_demonstrator_inserting_on_the_filtered_wrench_at_the_slide_speed_gives_labels_that_do_not_chatter():
    """Unfiltered, each insertion label yields to one F/T reading's noise (0.3 N x 0.2 mm/N) and the P-law closes
    what the alignment left in one step: labels jump ~0.1 mm from step to step and up to ~0.5 mm. v2's demonstrator
    averages the step's wrench samples, yields less (0.1 mm/N) and caps the slide at 1.5 mm/s: within 0.15 mm and
    smooth."""
    cfg = load_sim_config("v2")

    def insertion_labels(option: str) -> tuple[np.ndarray, str]:
        env = InsertionEnv("te_mini_umnl_6", cfg)
        obs, info = env.reset(seed=500_001)
        demonstrator = make_scripted_driver(env, f"v2{option}")
        demonstrator.reset(obs, info)
        lateral, done = [], False
        while not done:
            step = demonstrator.act(obs, info)
            if step.phase == "insertion":
                lateral.append(step.action[:2])
            obs, _, terminated, truncated, info = env.step(step.action)
            done = terminated or truncated
        env.close()
        return np.array(lateral), info["termination_reason"]

    smooth, reason = insertion_labels("")
    raw, _ = insertion_labels(",insertion_slide_speed_m_s=Infinity,guidance_force_window_s=0,"
                              "force_guidance_m_per_n=0.0002")
    assert reason == "success"
    assert np.hypot(*smooth.T).max() <= 0.0015 / cfg.controller.policy_rate_hz + 1e-12
    assert np.hypot(*raw.T).max() > 0.0003
    chatter = {name: np.abs(np.diff(labels, axis=0)).mean() for name, labels in (("smooth", smooth), ("raw", raw))}
    assert chatter["raw"] > 0.00005 and chatter["smooth"] < chatter["raw"] / 3
    with pytest.raises(ValueError, match="guidance_force_window_s"):
        DemonstratorConfig(guidance_force_window_s=-0.1)


def test_a_housing_corner_in_a_key_slots_opening_rides_out_on_the_lead_in():
    """Molex, socket 2.8 mm off (development seed 500 004): sliding in on the face, the housing's corner rides down
    the mouth's chamfer into the -y wall's key-slot opening and meets the wall's end there. A vertical end holds
    it: the hand slides on, the plug shifts ~1.7 mm in hand and wedges. The lead-in lifts it out; the gels bring
    the plug back and it latches."""
    v2 = load_sim_config("v2")

    def episode(cfg) -> tuple[float, str]:
        env = InsertionEnv("molex_6", cfg)
        obs, info = env.reset(seed=500_004)
        grasped = np.array(info["privileged"]["plug_in_gripper_m"][:2])
        demonstrator = make_scripted_driver(env, "v2")
        demonstrator.reset(obs, info)
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(demonstrator.act(obs, info).action)
            done = terminated or truncated
        env.close()
        shift = np.hypot(*(np.array(info["privileged"]["plug_in_gripper_m"][:2]) - grasped))
        return float(shift), info["termination_reason"]

    vertical_shift, vertical_reason = episode(replace(v2, physics=replace(v2.physics, key_slot_lead_in=False)))
    lead_in_shift, lead_in_reason = episode(v2)
    assert vertical_shift > 0.001 and vertical_reason != "success"
    assert lead_in_shift < 0.0002 and lead_in_reason == "success"


def test_a_plug_slid_slowly_over_a_key_slot_seam_is_not_caught_there():
    """USB-A, socket 2.3 mm off (development seed 500 007): sliding at 1.5 mm/s, the housing's side reaches the
    seam between the +y wall and its key slot's piece. Flush pieces catch it by its contact depth, the tip stays,
    and the plug tilts in hand as the hand slides on; with the seams ramped the tip follows the hand in."""
    v2 = load_sim_config("v2")

    def slide(cfg, whole_episode: bool):
        env = InsertionEnv("usb_a", cfg)
        obs, info = env.reset(seed=500_007)
        start = np.array(info["privileged"]["plug_in_gripper_quat_wxyz"])
        demonstrator = make_scripted_driver(env, "v2,align_speed_m_s=0.0015")
        demonstrator.reset(obs, info)
        tilt_deg, done = 0.0, False
        while not done:
            step = demonstrator.act(obs, info)
            if step.phase == "insertion" and not whole_episode:
                break
            obs, _, terminated, truncated, info = env.step(step.action)
            quat = np.asarray(info["privileged"]["plug_in_gripper_quat_wxyz"])
            tilt_deg = max(tilt_deg, np.degrees(2 * np.arccos(min(1.0, abs(float(quat @ start))))))
            done = terminated or truncated
        env.close()
        return tilt_deg, info.get("termination_reason")

    flush = replace(v2, physics=replace(v2.physics, seam_ramp_m=0.0, key_slot_lead_in=False))
    flush_tilt, _ = slide(flush, whole_episode=False)
    ramped_tilt, reason = slide(v2, whole_episode=True)
    assert v2.physics.seam_ramp_m > 0
    assert flush_tilt > 2.5
    assert ramped_tilt < 1.5 and reason == "success"


def test_the_release_threshold_holds_on_the_filtered_fz_of_a_light_touch_on_the_face():
    """Pressed onto the socket's face with a touch just over the contact threshold (0.8 N), the F/T's 0.3 N noise
    puts a 3-sample median (6 ms) under the 0.4 N release threshold on some steps — a demonstrator that starts
    inserting off the mouth; v2's 50 ms median stays above it."""
    cfg = load_sim_config("v2")
    env = InsertionEnv("te_mini_umnl_6", cfg)
    obs, info = env.reset(seed=500_001)  # the socket 2.3 mm off the start: the tip comes down on the face
    pressing = make_scripted_driver(env, "v2,align_gain=0,force_guidance_m_per_n=0,press_force_n=0.8,"
                                         "release_force_n=-1000")
    windows = {"v1": ScriptedDemonstrator(cfg.controller, DemonstratorConfig()),
               "v2": make_scripted_driver(env, "v2")}
    pressing.reset(obs, info)
    fz = {name: [] for name in windows}
    for _ in range(160):
        step = pressing.act(obs, info)
        obs, _, terminated, truncated, info = env.step(step.action)
        assert not (terminated or truncated)
        if step.phase == "alignment":
            for name, demonstrator in windows.items():
                fz[name].append(demonstrator._filtered_fz(obs, info))
    env.close()
    settled = {name: np.array(values[10:]) for name, values in fz.items()}
    assert len(settled["v2"]) >= 80 and abs(np.median(settled["v2"]) - 0.8) < 0.15
    release = DemonstratorConfig().release_force_n
    assert (settled["v1"] < release).sum() >= 2 and settled["v2"].min() > release
