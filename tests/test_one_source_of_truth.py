"""Each concept written once and read everywhere: connector domains, modality sets and their labels, the
policy rate, the tactile fingers, the driver spec."""

import dataclasses

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cdp_data import paper_reference, report
from cdp_data.collect_cli import main as collect_main
from cdp_data.drivers import DriverError, DriverSpec, available_drivers
from cdp_data.modalities import MODALITY_SETS
from cdp_data.segment_cli import main as segment_main
from cdp_data.shards import IMAGE_SOURCES, TACTILE
from cdp_sim.config import POLICY_RATE_HZ, SimConfig
from cdp_sim.sensors import TACTILE_FINGERS
from cdp_train.configuration import PolicyConfig
from cdp_train.modeling import DiffusionPolicy
from cdp_train.runner import PolicyRunner
from cdp_train.study import protocol


def test_the_connectors_in_and_out_of_domain_are_what_their_files_say(monkeypatch):
    assert protocol.IN_DOMAIN == ("te_mini_umnl_6", "te_umnl_15", "te_mini_umnl_4")  # the paper's order
    assert protocol.OUT_OF_DOMAIN == ("te_micro_mnl_6_black", "molex_6", "usb_a")
    shipped = paper_reference.load_connector

    def usb_in_domain(name):
        spec = shipped(name)
        return dataclasses.replace(spec, domain="in") if spec.name == "usb_a" else spec

    monkeypatch.setattr(paper_reference, "load_connector", usb_in_domain)
    paper_reference.connectors_of.cache_clear()
    try:
        assert paper_reference.connectors_of("in") == ("te_mini_umnl_6", "te_umnl_15", "te_mini_umnl_4", "usb_a")
        assert paper_reference.connectors_of("out") == ("te_micro_mnl_6_black", "molex_6")
        assert {r.table for r in report.paper_rows_for(["usb_a"])} == {"II", "IV"}  # the in-domain overall rows
    finally:
        monkeypatch.undo()
        paper_reference.connectors_of.cache_clear()
    assert {r.table for r in report.paper_rows_for(["usb_a"])} == {"IV"}


def test_modality_sets_name_the_policies_the_study_trains_and_the_papers_rows():
    assert list(protocol.POLICIES) == ["vision", "vision+force", "vision+force+tactile"]
    for name, modality_set in MODALITY_SETS.items():
        assert PolicyConfig(modalities=frozenset(modality_set.modalities)).modality_label == name
        assert protocol.POLICIES[name] == modality_set.modalities
    table_one = {r.method for r in paper_reference.PAPER_ROWS if r.table == "I"}
    assert table_one == {s.short_label for s in MODALITY_SETS.values()} == {"V", "V+F", "V+F+T"}
    methods = {r.method for r in paper_reference.PAPER_ROWS if r.table in ("II", "IV")}
    assert methods == {MODALITY_SETS["vision"].method, MODALITY_SETS[protocol.CONTACTDP].method}
    assert PolicyConfig().modalities == frozenset(MODALITY_SETS[protocol.CONTACTDP].modalities)


def test_the_policy_rate_is_the_simulators_and_the_default_row_rate_of_a_dataset():
    assert SimConfig().controller.policy_rate_hz == POLICY_RATE_HZ
    rate = next(p for p in segment_main.params if p.name == "rate_hz")
    assert rate.default == POLICY_RATE_HZ
    assert not hasattr(report, "PHASE_RATE_HZ") and not hasattr(protocol, "SHARD_RATE_HZ")


def test_the_tactile_fingers_are_the_sensors_and_a_policy_reads_those_of_its_config():
    assert PolicyConfig().tactile_fingers == TACTILE_FINGERS == ("left", "right")
    assert tuple(f"observation.images.tactile_{finger}" for finger in TACTILE_FINGERS) == TACTILE
    assert [IMAGE_SOURCES[key][0] for key in TACTILE] == [f"tactile_{finger}_image" for finger in TACTILE_FINGERS]
    torch.manual_seed(0)
    config = PolicyConfig(modalities=frozenset({"vision", "force", "tactile"}), tactile_fingers=("left",),
                          wrist_image_shape=(20, 20), wrist_crop_shape=(16, 16), vit_image_size=16, vit_patch_size=8,
                          vit_hidden_dim=16, vit_num_layers=1, vit_num_heads=2, vit_mlp_dim=32,
                          tactile_image_shape=(16, 16), tactile_width=8, tactile_group_channels=4,
                          force_mlp_dims=(16,), unet_down_dims=(16, 32), unet_n_groups=4, diffusion_step_embed_dim=16)
    stats = {"action": {"min": [-1e-3] * 3, "max": [1e-3] * 3},
             "observation.wrench": {"mean": [0.0] * 6, "std": [1.0] * 6}}
    runner = PolicyRunner(DiffusionPolicy(config, stats))
    rng = np.random.default_rng(0)
    obs = {"wrist_rgb": rng.integers(0, 255, (20, 20, 3), dtype=np.uint8),
           "tactile_left": rng.integers(0, 255, (16, 16, 3), dtype=np.uint8),
           "wrench": np.zeros(6), "tcp_pos": np.zeros(3), "target_pos": np.zeros(3)}  # a one-pad gripper
    runner.reset(seed=0)
    assert runner.next_increment(obs).shape == (3,)
    assert set(runner.observation_batch()) >= {"observation.images.tactile_left",
                                               "observation.images.tactile_left_reference"}


@pytest.mark.parametrize("text", ["scripted", "scripted:perturbation_std_m=0.0003,align_actual_tip=true",
                                  "policy:runs/p/best_checkpoint?zero=force,tactile&action_steps=3&inference_steps=20",
                                  "dagger:runs/p?expert=align_actual_tip=true&expert=upright_in_socket_m=0.0016"])
def test_a_driver_spec_parses_into_its_parts_and_formats_back_unchanged(text):
    assert str(DriverSpec.parse(text)) == text


def test_a_driver_spec_keeps_repeated_options_in_order_and_refuses_one_without_a_value():
    spec = DriverSpec.parse("dagger:runs/p?expert=a=1&zero=force&expert=b=2")
    assert (spec.name, spec.argument) == ("dagger", "runs/p")
    assert spec.values("expert") == ["a=1", "b=2"]
    assert spec.factory_argument == "runs/p?expert=a=1&zero=force&expert=b=2"
    assert str(DriverSpec("policy", "runs/p", (("zero", "force"),))) == "policy:runs/p?zero=force"
    with pytest.raises(DriverError, match="driver 'policy': option 'steps' is not KEY=VALUE"):
        DriverSpec.parse("policy:runs/p?steps")


@pytest.mark.parametrize(("driver", "problem"), [
    ("policy:runs/p?steps", "driver 'policy': option 'steps' is not KEY=VALUE"),
    ("joystick:left", f"unknown driver 'joystick' (available: {', '.join(available_drivers())})"),
])
def test_collect_names_a_bad_driver_spec_in_one_line(driver, problem, tmp_path):
    result = CliRunner().invoke(collect_main, ["--driver", driver, "--out", str(tmp_path / "run")])
    assert result.exit_code == 2 and result.stderr == f"cdp-collect: error: {problem}\n"
    assert not (tmp_path / "run").exists()


def test_an_unknown_policy_option_is_one_line_naming_it(tmp_path):
    result = CliRunner().invoke(collect_main, ["--driver", f"policy:{tmp_path}?steps=2", "--episodes", "1",
                                               "--out", str(tmp_path / "run")])
    assert result.exit_code == 2
    assert result.stderr == (f"cdp-collect: error: driver 'policy:{tmp_path}?steps=2': unknown option 'steps=2' (use "
                             "zero=force, zero=tactile, zero=force,tactile, action_steps=N or inference_steps=N)\n")
