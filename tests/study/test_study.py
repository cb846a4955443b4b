import dataclasses
import json
from pathlib import Path

import nbformat
import numpy as np
import pytest
import torch
from nbclient import NotebookClient
from safetensors.torch import load_file

from cdp_data.mcap_reader import Episode, Series, read_episode
from cdp_sim.config import load_sim_config
from cdp_train.study.config import load_study
from cdp_train.study.protocol import IN_DOMAIN, STAGES
from cdp_train.study.runs import approach_path, final_depth_mm, tip_in
from cdp_train.study.stages import Study
from tests.train.test_training import TINY

NOTEBOOK = Path(__file__).parents[2] / "notebooks" / "study_results.ipynb"


def test_quick_study_runs_every_stage_resumes_and_feeds_the_notebook(tmp_path, monkeypatch):
    cfg = dataclasses.replace(load_study("quick"), out=str(tmp_path / "study"), results=str(tmp_path / "results"),
                              demos_per_connector=2, eval_episodes=1, finetune_demos=1, max_batches_per_epoch=1,
                              batch_size=4, workers=1, policy_overrides=(*TINY, ("n_action_steps", 1)),
                              checkpoint="best", finetune_replay_demos=1, finetune_frozen=(),
                              sim_settings={"physics": {"grasp_tilt_stiffness_nm_per_rad": 0.3}},
                              demo_align_actual_tip=True, demo_upright_in_socket_m=0.0016,
                              tactile_policy_overrides=(("tactile_pose_loss_weight", 1.0),),
                              dagger_expert_overrides=("upright_in_socket_m=0.0005",))
    lines = []
    state = Study(cfg, log=lines.append).run()
    assert all(state["stages"][s]["done"] for s in STAGES)
    # Early stopping: the in-domain policies are evaluated at their best validation epoch; the one-demo
    # fine-tune has no validation split and says it falls back to its last epoch.
    drivers = {json.loads((tmp_path / "study" / "eval" / name / "index.json").read_text())["episodes"][0]
                 ["driver"] for name in ("vision", "vision+force+tactile")}
    assert all(c.endswith("/best_checkpoint") for c in drivers), drivers
    assert any("no validation split" in line and "finetune" in line for line in lines)
    demo = read_episode(next((tmp_path / "study" / "demos").glob("*.mcap")))
    assert demo.metadata["driver"] == ("scripted:perturbation_std_m=0.0003,align_actual_tip=true,"
                                           "upright_in_socket_m=0.0016")  # DART demos
    assert demo.metadata["driver_config"]["perturbation_std_m"] == 0.0003
    # The study's simulator settings reach every episode, and the pose loss only the policy that reads tactile.
    rollout = read_episode(next((tmp_path / "study" / "eval" / "vision").glob("*.mcap")))
    for episode in (demo, rollout):
        assert episode.metadata["sim_config"]["physics"]["grasp_tilt_stiffness_nm_per_rad"] == 0.3
    pose_loss = {name: json.loads((tmp_path / "study" / "policies" / name / "policy_config.json").read_text())
                 ["tactile_pose_loss_weight"] for name in ("vision", "vision+force+tactile")}
    assert pose_loss == {"vision": 0.0, "vision+force+tactile": 1.0}
    # The fine-tune trains on the new connector's demo plus one replayed demo per in-domain connector.
    manifest = json.loads((tmp_path / "study" / "finetune" / "dataset" / "manifest.json").read_text())
    assert sorted(e["connector"] for e in manifest["episodes"]) == sorted(["molex_6", *IN_DOMAIN])
    results = tmp_path / "results"
    summary = json.loads((results / "summary.json").read_text())
    assert set(summary["in_domain"]) == {"vision", "vision+force", "vision+force+tactile"}
    assert set(summary["in_domain"]["vision"]) == {"te_mini_umnl_6", "te_umnl_15", "te_mini_umnl_4", "overall"}
    assert set(summary["zero_shot"]) == {"te_micro_mnl_6_black", "molex_6", "usb_a"}
    assert summary["finetune"]["connector"] == "molex_6" and summary["finetune"]["demos"] == 1
    assert summary["force_ablation"]["relative_change"] > 0  # the V+F policy reads its wrench input
    assert summary["tactile_ablation"]["relative_change"] > 0  # and ContactDP its tactile change
    ablated = json.loads((tmp_path / "study" / "ablation" / "vision+force+tactile_zero_tactile" / "index.json")
                         .read_text())["episodes"]
    assert {r["connector"] for r in ablated} == set(IN_DOMAIN)
    assert all(r["driver"].endswith("?zero=tactile") for r in ablated)
    # Every policy once more with the paper's 8 steps per chunk, beside the study's 1.
    assert set(summary["replanning"]) == set(summary["in_domain"])
    assert set(summary["replanning"]["vision"]) == {"1", "8"}
    replanned = json.loads((tmp_path / "study" / "replanning" / "vision" / "index.json").read_text())["episodes"]
    assert all(r["driver"].endswith("?action_steps=8") for r in replanned)
    # DAgger: the contact-sensing policies drive, the expert labels, and they train on from their best epoch.
    assert set(summary["dagger"]) == {"rollouts_per_connector", "epochs", "vision+force", "vision+force+tactile"}
    assert set(summary["dagger"]["vision+force"]) == {"eval", "rounds"}
    assert len(summary["dagger"]["vision+force"]["rounds"]) == 1
    for name in ("vision+force", "vision+force+tactile"):
        rolled = json.loads((tmp_path / "study" / "dagger" / name / "rollouts" / "index.json").read_text())["episodes"]
        assert {r["connector"] for r in rolled} == set(IN_DOMAIN)
        assert all(r["driver"].startswith("dagger:") and r["driver"].endswith(
            "/best_checkpoint?expert=align_actual_tip=true&expert=upright_in_socket_m=0.0016"
            "&expert=upright_in_socket_m=0.0005") for r in rolled)  # the stage's override after the demos'
        # It trains on the study's demo dataset, linked rather than segmented again, and its rollouts.
        # (The tiny policies' rollouts never touch the socket, so the segmenter skips them.)
        dataset, demo_dataset = tmp_path / "study" / "dagger" / name / "dataset", tmp_path / "study" / "dataset"
        demo_episodes = json.loads((demo_dataset / "manifest.json").read_text())["episodes"]
        episodes = json.loads((dataset / "manifest.json").read_text())["episodes"]
        assert episodes[:len(demo_episodes)] == demo_episodes
        assert (dataset / demo_episodes[0]["shard"]).samefile(demo_dataset / demo_episodes[0]["shard"])
        resumed = json.loads((tmp_path / "study" / "dagger" / name / "policy" / "train_config.json").read_text())
        assert resumed["train_on_failures"] and resumed["init"].endswith(f"policies/{name}/best_checkpoint")
    assert set(summary["wall_time_s"]) >= {"demos", "dataset", "train", "eval", "zero_shot", "finetune"}
    # Every rate has its 95 % interval in the same place under "intervals".
    intervals = summary["intervals"]
    assert intervals["in_domain"].keys() == summary["in_domain"].keys() and intervals["zero_shot"].keys() == summary[
        "zero_shot"].keys()
    assert set(intervals["finetune"]) == {"before", "after"} and len(intervals["dagger"]["vision+force"]["rounds"]) == 1
    assert set(intervals["force_ablation"]) == {"vision+force", "vision+force, wrench zeroed"}
    low, high = intervals["replanning"]["vision"]["8"]
    assert low <= summary["replanning"]["vision"]["8"] <= high
    for name in ("tables.md", "table1_ablation.csv", "table2_overall.csv", "table3_finetune.csv",
                 "table4_zero_shot.csv", "force_ablation.csv", "tactile_ablation.csv", "replanning.csv", "dagger.csv",
                 "run_info.json",
                 "report/report.html"):
        assert (results / name).is_file(), name
    assert "paper: ContactDP" in (results / "tables.md").read_text()
    # Failures say where the plug stopped; a mated demo ends its mating depth deep.
    failures = (results / "failures.csv").read_text().splitlines()
    assert failures[0].endswith("stopped in the socket (> 1 mm),median depth [mm]") and len(failures) > 1
    assert all(-15 < float(row.split(",")[-1]) < 15 for row in failures[1:])
    mated = next(e for e in map(read_episode, sorted((tmp_path / "study" / "demos").glob("te_mini_umnl_4_*.mcap")))
                 if e.metadata["outcome"] == "success")
    assert abs(final_depth_mm(mated) - 7.0) < 1.0  # TE 4-pos mates 7 mm deep (success: within 0.8 mm of it)
    again = []
    Study(cfg, log=again.append).run()
    skipped = [line for line in again if "done already" in line]
    assert len(skipped) == len(STAGES) - 1  # a rerun skips finished stages and rewrites the results
    with pytest.raises(ValueError, match="other settings"):
        Study(dataclasses.replace(cfg, eval_episodes=3))
    # A setting only the fine-tune reads reruns the fine-tune alone (and the results), from scratch.
    rerun = []
    Study(dataclasses.replace(cfg, finetune_frozen=("obs_encoder.wrist",)), log=rerun.append).run()
    assert [line for line in rerun if line.endswith("running")] == ["[finetune] running", "[results] running"]
    tuned = tmp_path / "study" / "finetune" / "policy"
    init = Path(json.loads((tuned / "train_config.json").read_text())["init"])
    before, after = load_file(str(init / "ema.safetensors")), load_file(str(tuned / "checkpoint" / "model.safetensors"))
    assert all(torch.equal(before[k], after[k]) for k in before if k.startswith("obs_encoder.wrist."))
    # More DAgger rounds rerun only the DAgger stage, keeping the first round, and go on from it; the rounds
    # before the last are evaluated on the interim episodes (here more than the last's); the probes' episode
    # count reruns the probes alone.
    first = {name: (tmp_path / "study" / "dagger" / name / "policy" / "checkpoint" / "model.safetensors").stat()
             .st_mtime_ns for name in ("vision+force", "vision+force+tactile")}
    cfg = dataclasses.replace(cfg, finetune_frozen=("obs_encoder.wrist",), dagger_rounds=3,
                              dagger_interim_eval_episodes=2, probe_episodes=1)
    regrown = []
    Study(cfg, log=regrown.append).run()
    assert [line for line in regrown if line.endswith("running")] == [
        "[force_ablation] running", "[tactile_ablation] running", "[replanning] running", "[dagger] running",
        "[results] running"]
    for name, mtime in first.items():
        work = tmp_path / "study" / "dagger" / name
        assert (work / "policy" / "checkpoint" / "model.safetensors").stat().st_mtime_ns == mtime
        rolled = json.loads((work / "round2" / "rollouts" / "index.json").read_text())["episodes"]
        assert {r["seed"] for r in rolled} == {410_000}
        assert all(r["driver"].startswith(f"dagger:{work / 'policy'}") for r in rolled)
        round1, round2 = (json.loads((d / "dataset" / "manifest.json").read_text())["episodes"]
                          for d in (work, work / "round2"))
        assert round2[:len(round1)] == round1
        init = json.loads((work / "round2" / "policy" / "train_config.json").read_text())["init"]
        assert init.startswith(str(work / "policy"))
        evaluated = [len(json.loads((d / "eval" / "index.json").read_text())["episodes"])
                     for d in (work, work / "round2", work / "round3")]
        assert evaluated == [6, 6, 3]  # round 1 kept its episode per connector and gained one
    summary = json.loads((results / "summary.json").read_text())
    assert [len(summary["dagger"][name]["rounds"]) for name in first] == [3, 3]
    assert "DAgger round 3" in (results / "dagger.csv").read_text().splitlines()[0]

    monkeypatch.setenv("CDP_RESULTS", str(results))
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(notebook, timeout=300, kernel_name="python3",
                   resources={"metadata": {"path": str(NOTEBOOK.parent)}}).execute()
    assert (results / "figures" / "in_domain_success.png").is_file()
    assert (results / "figures" / "generalization.png").is_file()
    assert (results / "figures" / "replanning.png").is_file()
    assert (results / "figures" / "dagger.png").is_file()


def _started_study(root: Path, stages: dict):
    """A study directory as a run of the quick study left it: its settings and these stage records."""
    cfg = dataclasses.replace(load_study("quick"), out=str(root))
    root.mkdir()
    config = json.loads(json.dumps(dataclasses.asdict(cfg)))
    (root / "stages.json").write_text(json.dumps({"config": config, "stages": stages}))
    return cfg


def test_a_resumed_study_may_move_its_results_and_change_its_workers_but_no_setting_of_what_it_computes(tmp_path):
    cfg = _started_study(tmp_path / "study", {"demos": {"done": True, "wall_s": 1.0}})
    lines = []
    study = Study(dataclasses.replace(cfg, results=str(tmp_path / "elsewhere"), workers=1), log=lines.append)
    assert study.state["stages"]["demos"]["done"] and lines == []
    with pytest.raises(ValueError, match=r"other settings \(demos_per_connector\)"):
        Study(dataclasses.replace(cfg, demos_per_connector=4))


def test_the_results_stage_refuses_a_study_whose_evaluations_are_not_done(tmp_path):
    cfg = _started_study(tmp_path / "study", {"demos": {"done": True, "wall_s": 1.0}})
    with pytest.raises(ValueError, match="the results need the eval stage"):
        Study(cfg, log=lambda line: None).run(("results",))
    assert not (tmp_path / "study" / "results").exists()


def test_a_study_of_one_connector_and_some_stages_writes_the_tables_of_what_it_ran(tmp_path):
    cfg = dataclasses.replace(load_study("quick"), out=str(tmp_path / "study"), results=str(tmp_path / "results"),
                              in_domain=("te_mini_umnl_6",), demos_per_connector=2, eval_episodes=1, workers=1,
                              eval_seed=600_000, max_batches_per_epoch=1, batch_size=4,
                              policy_overrides=(*TINY, ("n_action_steps", 8)),
                              stages=("demos", "dataset", "train", "eval", "replanning", "results"))
    lines = []
    Study(cfg, log=lines.append).run(cfg.study_stages)
    assert [line for line in lines if line.endswith("running")] == [f"[{s}] running" for s in cfg.study_stages]
    rows = json.loads((tmp_path / "study" / "eval" / "vision" / "index.json").read_text())["episodes"]
    assert [(r["connector"], r["seed"]) for r in rows] == [("te_mini_umnl_6", 600_000)]
    # The study executes the paper's 8 steps per chunk, so re-planning compares them with 1.
    replanned = json.loads((tmp_path / "study" / "replanning" / "vision" / "index.json").read_text())["episodes"]
    assert all(r["driver"].endswith("?action_steps=1") for r in replanned)
    summary = json.loads((tmp_path / "results" / "summary.json").read_text())
    assert set(summary["in_domain"]["vision"]) == {"te_mini_umnl_6", "overall"}
    assert set(summary["replanning"]["vision"]) == {"8", "1"}
    assert "zero_shot" not in summary and "finetune" not in summary
    assert sorted(p.name for p in (tmp_path / "results").glob("*.csv")) == [
        "approach.csv", "failures.csv", "in_hand_shift.csv", "penetration.csv", "replanning.csv",
        "table1_ablation.csv", "table2_overall.csv", "tip_in.csv"]
    shifts = (tmp_path / "results" / "in_hand_shift.csv").read_text().splitlines()
    assert shifts[1].startswith("eval/vision,") and len(shifts) == 1 + 6  # three policies, evaluated and re-planned
    approach = (tmp_path / "results" / "approach.csv").read_text().splitlines()
    assert approach[0].startswith("run,episodes,touched the socket,") and len(approach) == 1 + 6
    assert all(row.split(",")[1] == "1" for row in approach[1:])
    penetration = (tmp_path / "results" / "penetration.csv").read_text().splitlines()
    assert penetration[1].startswith("eval/vision,te_mini_umnl_6,1,") and penetration[1].endswith(",10,0")


def test_the_way_down_of_a_scripted_demo_is_straight_down_onto_the_socket_face(tmp_path):
    from cdp_data.collect import Job, record_episode

    row = record_episode(Job("te_mini_umnl_6", 500_000, "scripted:v2"), tmp_path, load_sim_config("v2"))
    demo = read_episode(tmp_path / row["file"])
    path = approach_path(demo)
    assert path.start_mm > 0.5 and path.travel_mm < 0.1 and abs(path.contact_mm - path.start_mm) < 0.1
    del demo.metadata["randomization"]["socket_offset_m"]
    assert approach_path(demo) is None  # a robot's episode: no socket offset recorded


def test_a_study_stage_records_under_the_run_lock_and_counts_only_the_episodes_it_planned(tmp_path):
    from cdp_data.collect import Job, record_episode, run_lock
    from cdp_data.errors import EpisodeFileError

    study = Study(_started_study(tmp_path / "study", {}), log=lambda line: None)
    out = tmp_path / "study" / "demos"
    record_episode(Job("te_mini_umnl_6", 7, "scripted"), out, study.sim)  # another command's episode there
    with run_lock(out), pytest.raises(EpisodeFileError, match="another cdp-collect is recording into this directory"):
        study._collect(out, ("te_mini_umnl_6",), 1, 0, "scripted")
    assert not (out / "te_mini_umnl_6_s000000.mcap").exists()
    counted = study._collect(out, ("te_mini_umnl_6",), 1, 0, "scripted")
    assert counted["episodes"] == 1 and (out / "te_mini_umnl_6_s000000.mcap").is_file()


def test_a_plug_pushed_up_the_fingers_on_the_socket_face_is_not_counted_as_inserted():
    """The TCP 6 mm lower than at the start, the plug 6 mm up the fingers, its tip on the face: depth 0 from the
    tip; from the TCP's height above the mated height alone it would be 6 mm in (TE 4-pos mates 7 mm deep)."""
    stamps = np.array([0, 100_000_000])
    tcp = Series(stamps, np.array([[0.0, 0.0, 0.020], [0.0, 0.0, 0.008]]))
    tip_in_hand = Series(stamps, np.array([[0.0, 0.0, -0.014], [0.0, 0.0, -0.008]]))
    metadata = {"connector": "te_mini_umnl_4", "mated_tcp_z_m": 0.007}
    pushed_up = Episode(Path("pushed_up.mcap"), metadata, series={"tcp_pose": tcp, "plug_in_hand": tip_in_hand})
    assert abs(final_depth_mm(pushed_up)) < 1e-9
    robot = Episode(Path("robot.mcap"), metadata, series={"tcp_pose": tcp})
    assert abs(final_depth_mm(robot) - 6.0) < 1e-9


def test_a_hand_walking_off_the_axis_with_the_tip_held_in_the_mouth_is_measured_from_the_step_the_tip_went_in():
    """Ten policy steps: the plug touches the face at step 3 pressing 1 N, its tip dragged 0.3 mm in the hand, and
    goes 0.5 mm past the face at step 4 with the hand 0.2 mm off the socket's axis; the hand then walks 2.5 mm
    sideways and the lateral force (500 Hz, 0.3 N noise) climbs to 14 N at the end."""
    rng = np.random.default_rng(0)
    steps = np.arange(10) * 100_000_000
    socket = np.array([0.001, -0.002, 0.0])
    walk_m = np.clip(np.arange(10) - 4, 0, None) * 0.0005
    tcp = np.stack([socket[0] + 0.0002 + walk_m, np.full(10, socket[1]), 0.020 - 0.001 * np.arange(10)], axis=1)
    # The tip 16.6 mm below the TCP: 0.6 mm below the face (z = 0) from step 4 (TCP 16 mm up) on.
    tip_in_hand = np.tile([0.0, 0.0, -0.0166], (10, 1))
    tip_in_hand[4:, 0] = 0.0003
    wrench_stamps = np.arange(0, steps[-1] + 1, 2_000_000)
    force_x = np.interp(wrench_stamps, steps, np.clip(np.arange(10) - 4, 0, None) * 2.8)
    wrench = np.zeros((len(wrench_stamps), 6))
    wrench[:, 0] = force_x + rng.normal(0.0, 0.3, len(wrench_stamps))
    wrench[:, 1] = rng.normal(0.0, 0.3, len(wrench_stamps))
    wrench[:, 2] = np.where(wrench_stamps >= steps[2], 1.0, 0.0) + rng.normal(0.0, 0.3, len(wrench_stamps))
    metadata = {"connector": "te_mini_umnl_6", "randomization": {"socket_offset_m": socket.tolist()}}
    series = {"tcp_pose": Series(steps, tcp), "plug_in_hand": Series(steps, tip_in_hand),
              "wrench": Series(wrench_stamps, wrench)}
    walked = tip_in(Episode(Path("walked.mcap"), metadata, series=series))
    assert abs(walked.face_force_n - 1.0) < 0.2 and abs(walked.tip_shift_in_hand_mm - 0.3) < 1e-6
    assert abs(walked.tip_off_axis_mm - 0.5) < 1e-6  # the hand's 0.2 mm and the tip's 0.3 mm in the hand
    assert abs(walked.hand_at_tip_in_mm - 0.2) < 1e-6 and abs(walked.hand_at_end_mm - 2.7) < 1e-6
    assert 12.5 < walked.peak_lateral_force_n < 14.0  # the 50 ms median before the last step, on the ramp to 14 N
    series["plug_in_hand"] = Series(steps, np.tile([0.0, 0.0, -0.010], (10, 1)))  # the tip stays above the face
    assert tip_in(Episode(Path("on_the_face.mcap"), metadata, series=series)) is None
    assert tip_in(Episode(Path("robot.mcap"), {"connector": "te_mini_umnl_6"}, series=series)) is None
