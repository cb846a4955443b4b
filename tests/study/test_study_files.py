import dataclasses
from pathlib import Path

import pytest
from click.testing import CliRunner

from cdp_data.segment import SegmentConfig
from cdp_sim.config import SimConfig, load_sim_config
from cdp_sim.connectors import shipped_connector_names
from cdp_sim.demonstrator import DemonstratorConfig
from cdp_sim.errors import ConfigError
from cdp_sim.seeds import DEVELOPMENT, TEST, TRAINING
from cdp_sim.tomlconfig import dataclass_from_dict, read_toml
from cdp_train.configuration import PolicyConfig
from cdp_train.study.cli import main as study_main
from cdp_train.study.config import STUDIES_DIR, StudyConfig, load_study, shipped_study_names
from cdp_train.study.protocol import OUT_OF_DOMAIN, POLICIES, STAGES

REPO = Path(__file__).parents[2]
SHIPPED = sorted(STUDIES_DIR.glob("*.toml"))


def test_the_shipped_studies_are_the_eight_files():
    assert shipped_study_names() == ["full", "paper", "pilot_v2", "quick", "soft_gel", "upright", "upright_2h",
                                     "upright_4rounds"]


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_every_shipped_study_file_is_complete_and_sets_only_fields_of_the_configs_it_names(path):
    table = read_toml(path)
    assert isinstance(table.pop("description"), str)
    study_fields = {f.name for f in dataclasses.fields(StudyConfig)}
    assert set(table) <= study_fields
    cfg = load_study(path)
    # Complete, not a delta: every field is written out but the optional ones left unset.
    assert {name for name in study_fields if getattr(cfg, name) is not None} <= set(table)
    policy_fields = {f.name for f in dataclasses.fields(PolicyConfig)}
    assert set(table["policy_overrides"]) | set(table["tactile_policy_overrides"]) <= policy_fields
    for name, modalities in POLICIES.items():
        overrides = {**table["policy_overrides"], **(table["tactile_policy_overrides"] if "tactile" in modalities
                                                     else {})}
        policy = PolicyConfig.preset(table["policy_preset"], modalities=frozenset(modalities), **overrides)
        assert all(getattr(policy, key) == value for key, value in overrides.items()), name
    dataclass_from_dict(SimConfig, table["sim_settings"], str(path))
    dataclass_from_dict(DemonstratorConfig, table["dagger_expert_overrides"], str(path))
    assert table["finetune_connector"] in shipped_connector_names()
    assert cfg.out.startswith("runs/")
    if path.stem != "quick":  # a published study writes its own folder of results/
        assert cfg.results == f"results/{path.stem}" and (REPO / cfg.results).is_dir()


def test_study_file_settings_reach_the_config_as_the_stages_read_them():
    cfg = load_study("upright_4rounds")
    assert cfg.sim_settings == {"physics": {"grasp_tilt_stiffness_nm_per_rad": 0.1}}
    assert cfg.policy_overrides_for(POLICIES["vision"]) == cfg.policy_overrides
    assert dict(cfg.policy_overrides_for(POLICIES["vision+force+tactile"]))["tactile_pose_loss_weight"] == 1.0
    assert cfg.demonstrator == "scripted:perturbation_std_m=0.0003,align_actual_tip=true,upright_in_socket_m=0.0016"
    assert load_study("soft_gel").dagger_expert_overrides == ("upright_in_socket_m=0.0005",)


def test_a_study_on_a_simulator_profile_takes_its_simulator_and_demonstrator_with_its_own_settings_over_them():
    cfg = load_study("pilot_v2", ["sim_settings.task.t_max_s=30"])
    v2 = load_sim_config("v2")
    assert cfg.sim_config() == dataclasses.replace(v2, task=dataclasses.replace(v2.task, t_max_s=30.0))
    assert cfg.demonstrator == "scripted:v2" and cfg.expert_options == ["v2"]  # the DAgger expert's too
    dart = load_study("pilot_v2", ["demo_perturbation_std_m=0.0002", "demo_align_actual_tip=true"])
    assert dart.demonstrator == "scripted:v2,perturbation_std_m=0.0002,align_actual_tip=true"
    assert cfg.in_domain_connectors == ("te_mini_umnl_6",) and cfg.out_of_domain_connectors == OUT_OF_DOMAIN
    assert cfg.eval_seed in DEVELOPMENT and cfg.eval_seed + cfg.eval_episodes - 1 in DEVELOPMENT
    assert (cfg.action_steps, cfg.compared_action_steps) == (8, 1)  # re-planning: the paper's 8 against 1
    assert (load_study("quick").action_steps, load_study("quick").compared_action_steps) == (1, 8)
    # Its demos are segmented on the thresholds and filter v2's demonstrator switches on; without a profile, v1's.
    assert (cfg.demo_segmentation.filter_window_s, load_study("quick").demo_segmentation) == (0.05, SegmentConfig())
    assert cfg.study_stages == ("demos", "dataset", "train", "eval", "replanning", "results")
    assert load_study("quick").study_stages == STAGES


def test_the_headline_study_is_the_papers_protocol_on_three_training_seeds_and_the_test_range():
    cfg = load_study("paper")
    assert cfg.sim_profile == "v2" and cfg.demonstrator == "scripted:v2"
    assert (cfg.action_steps, cfg.epochs, cfg.batch_size, cfg.demos_per_connector) == (8, 10, 64, 100)
    assert cfg.policy_overrides == () and cfg.tactile_policy_overrides == ()  # the preset's paper settings
    assert cfg.training_seeds == (0, 1, 2)
    assert cfg.seed in TRAINING and cfg.seed + cfg.demos_per_connector - 1 in TRAINING
    assert cfg.eval_seed in TEST and cfg.eval_seed + cfg.eval_episodes - 1 in TEST
    assert {"replanning", "dagger"}.isdisjoint(cfg.study_stages)  # extensions: their own studies
    assert set(OUT_OF_DOMAIN) < set(cfg.out_of_domain_connectors)  # and the recoloured variants
    assert {"te_micro_mnl_6_white", "usb_a_white"} <= set(cfg.out_of_domain_connectors)


def test_set_overrides_any_field_of_a_user_study_file(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text((STUDIES_DIR / "quick.toml").read_text().replace('out = "runs/study_quick"',
                                                                     f'out = "{tmp_path / "run"}"'))
    cfg = load_study(path, ["epochs=3", "checkpoint=best", "policy_overrides.lr=1e-4", "finetune_lr=none",
                            "sim_settings.physics.grasp_tilt_stiffness_nm_per_rad=0.3", "finetune_frozen=[]",
                            "dagger_expert_overrides.upright_in_socket_m=0.0005", "probe_episodes=1",
                            "training_seeds=[1, 2]"])
    assert (cfg.out, cfg.epochs, cfg.checkpoint, cfg.finetune_lr, cfg.finetune_frozen, cfg.probe_episodes,
            cfg.training_seeds) == (str(tmp_path / "run"), 3, "best", None, (), 1, (1, 2))
    assert dict(cfg.policy_overrides)["lr"] == 1e-4 and dict(cfg.policy_overrides)["prediction_type"] == "sample"
    assert cfg.sim_settings == {"physics": {"grasp_tilt_stiffness_nm_per_rad": 0.3}}
    assert cfg.dagger_expert_overrides == ("upright_in_socket_m=0.0005",)


@pytest.mark.parametrize(("change", "settings", "message"), [
    (("\nepochs = 1", "\nepoch = 1"), [], "{file}: unknown key 'epoch'"),
    (("\nepochs = 1", '\nepochs = "one"'), [], "{file}: field 'epochs' must be an integer, got 'one'"),
    (("lr = 0.0003", "lrr = 0.0003"), [], "{file}: 'policy_overrides.lrr' is not a PolicyConfig field a study sets"),
    (None, ["epochs=abc"], "--set epochs=abc: field 'epochs' must be an integer, got 'abc'"),
    (None, ["epochs=0"], "--set epochs=0: epochs must be at least 1, not 0"),
    (None, ["workers"], "--set workers: expected FIELD=VALUE"),
    (None, ["sim_settings.physics.stiffness=1"], "--set sim_settings.physics.stiffness=1: unknown key "
                                                 "'sim_settings.physics.stiffness'"),
    (None, ["policy_overrides.n_action_steps=99"], "--set policy_overrides.n_action_steps=99: policy_overrides of "
                                                   "the vision policy: n_action_steps must be in 1..15"),
    (None, ['stages=["demos","fly"]'], "--set stages=[\"demos\",\"fly\"]: stages: unknown stage 'fly' (stages: "
                                        "demos, dataset,"),
    (None, ['in_domain=["nope"]'], "--set in_domain=[\"nope\"]: in_domain: nope: unknown connector"),
    (None, ["in_domain=[]"], "--set in_domain=[]: in_domain must name at least one connector"),
    (None, ["training_seeds=[0, 0]"], "--set training_seeds=[0, 0]: training_seeds must be distinct seeds of at "
                                      "least 0, not [0, 0]"),
    (None, ["sim_profile=v9"], "--set sim_profile=v9: sim_profile: v9: no such settings file or shipped profile"),
    (None, ["sim_profile=v2", "sim_settings.latch.detent_force_n=0"], "--set sim_settings.latch.detent_force_n=0: "
                                                                      "task: success = 'latched' needs a latch"),
    (None, ["dagger_expert_overrides.upright_in_socket_m=deep"], "--set dagger_expert_overrides.upright_in_socket_m"
                                                                 "=deep: field 'dagger_expert_overrides."
                                                                 "upright_in_socket_m' must be a number"),
])
def test_a_bad_study_file_or_setting_is_one_line_naming_it(tmp_path, change, settings, message):
    path = tmp_path / "mine.toml"
    text = (STUDIES_DIR / "quick.toml").read_text()
    path.write_text(text.replace(*change) if change else text)
    result = CliRunner().invoke(study_main, [str(path), *(a for s in settings for a in ("--set", s)),
                                             "--out", str(tmp_path / "run")])
    assert result.exit_code == 2
    assert result.stderr.startswith(f"cdp-study: error: {message.format(file=path)}")
    assert len(result.stderr.splitlines()) == 1 and not result.stdout
    assert not (tmp_path / "run").exists()


def test_an_unknown_study_name_lists_the_shipped_ones():
    with pytest.raises(ConfigError, match="unknown study .shipped: full, paper, pilot_v2, quick, soft_gel"):
        load_study("../quick")


def test_help_lists_every_shipped_study_with_the_description_in_its_file():
    result = CliRunner().invoke(study_main, ["--help"])
    assert result.exit_code == 0
    for path in SHIPPED:
        line = next(line for line in result.output.splitlines() if line.split()[:1] == [path.stem])
        assert read_toml(path)["description"] in line
