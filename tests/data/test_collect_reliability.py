import itertools
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cdp_data.collect import Job, record_episode, run_lock
from cdp_data.collect_cli import main as collect_main
from cdp_data.mcap_reader import read_episode
from cdp_data.mcap_writer import partial_path
from cdp_data.recorder import EpisodeRecorder
from cdp_sim.config import SimConfig, TaskConfig
from cdp_sim.demonstrator import ScriptedDemonstrator
from cdp_sim.env import InsertionEnv
from cdp_sim.rollout import run_episode

SHIPPED = Path(__file__).resolve().parents[2] / "cdp_sim" / "connectors"


def _collect(*args: str):
    return CliRunner().invoke(collect_main, list(args))


def _error_lines(result) -> list[str]:
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
    return [line for line in result.output.splitlines() if "error" in line]


@pytest.fixture
def short_run(tmp_path) -> Path:
    """Simulator settings that end a scripted episode after 0.3 s of sim time: resume tests need files, not
    insertions."""
    path = tmp_path / "short.toml"
    path.write_text("[task]\nt_max_s = 0.3\n")
    return path


def _user_connector(folder: Path, **fields: float) -> Path:
    """The shipped te_mini_umnl_4 spec as a user's TOML file in ``folder``, with ``fields`` changed."""
    folder.mkdir(parents=True, exist_ok=True)
    text = (SHIPPED / "te_mini_umnl_4.toml").read_text()
    for name, value in fields.items():
        text = "\n".join(f"{name} = {value}" if line.startswith(f"{name} =") else line for line in text.splitlines())
    path = folder / "te_mini_umnl_4.toml"
    path.write_text(text)
    return path


def test_two_connectors_with_one_name_are_refused_before_anything_is_recorded(tmp_path):
    out = tmp_path / "run"
    other = _user_connector(tmp_path / "other", clearance_mm=0.08)
    third = _user_connector(tmp_path / "third", clearance_mm=0.1)
    for listed, first, second in (("te_mini_umnl_4," + str(other), "te_mini_umnl_4", str(other)),
                                  (f"{other},{third}", str(other), str(third)),
                                  ("te_mini_umnl_4,te_mini_umnl_4", "te_mini_umnl_4", "te_mini_umnl_4")):
        result = _collect("--connector", listed, "--episodes", "2", "--out", str(out))
        assert result.exit_code == 2
        assert _error_lines(result) == [
            f"cdp-collect: error: {second}: names connector 'te_mini_umnl_4' too (as does {first}), so their "
            f"episodes would share file names; list a connector once, or give a variant its own name (its file's "
            f"and its 'name' field)"]
    assert not out.exists()


@pytest.mark.parametrize("listed", ["", ",", " , "])
def test_a_connector_option_that_names_nothing_is_an_error(tmp_path, listed):
    out = tmp_path / "run"
    result = _collect("--connector", listed, "--out", str(out))
    assert result.exit_code == 2
    assert _error_lines(result) == [f"cdp-collect: error: --connector {listed!r} names no connector (give names, "
                                    f".toml paths or 'all'; --list-connectors prints the names)"]
    assert not out.exists()


def test_a_second_collector_into_a_directory_being_recorded_is_refused(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    with run_lock(out):
        result = _collect("--connector", "te_mini_umnl_4", "--episodes", "1", "--out", str(out))
    assert result.exit_code == 2
    assert _error_lines(result) == [f"cdp-collect: error: {out}: another cdp-collect is recording into this "
                                    f"directory; wait for it to finish, or record into another --out"]
    assert not list(out.glob("*.mcap*")) and not (out / "index.json").exists()


def test_a_negative_seed_is_refused_as_a_usage_error(tmp_path):
    result = _collect("--seed", "-1", "--episodes", "1", "--out", str(tmp_path / "run"))
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "Invalid value for '--seed': -1 is not in the range x>=0" in result.output
    assert not (tmp_path / "run").exists()


def test_resume_refuses_a_connector_whose_spec_changed_and_says_which_field(tmp_path, short_run):
    out = tmp_path / "run"
    connector = _user_connector(tmp_path / "mine")
    args = ["--connector", str(connector), "--episodes", "1", "--config", str(short_run), "--out", str(out)]
    assert _collect(*args).exit_code == 0
    episode = out / "te_mini_umnl_4_s000000.mcap"
    before = episode.read_bytes()
    (row,) = json.loads((out / "index.json").read_text())["episodes"]
    assert read_episode(episode).metadata["connector_digest"] == row["connector_digest"]
    assert read_episode(episode).metadata["connector_spec"]["clearance_mm"] == 0.04

    _user_connector(tmp_path / "mine", clearance_mm=0.06)
    refusal = (f"cdp-collect: error: {episode}: connector te_mini_umnl_4 changed since this episode was recorded "
               f"(clearance_mm 0.04 -> 0.06); record this run into another --out")
    result = _collect(*args)
    assert result.exit_code == 2 and _error_lines(result) == [refusal]
    # An index without the digest (an older one, or edited): the episode file's own spec decides.
    row.pop("connector_digest")
    (out / "index.json").write_text(json.dumps({"episodes": [row]}))
    result = _collect(*args)
    assert result.exit_code == 2 and _error_lines(result) == [refusal]
    assert episode.read_bytes() == before

    # The shipped file of that name holds the very spec the episode was recorded with: a true resume.
    resumed = _collect(*args[:1], "te_mini_umnl_4", *args[2:])
    assert resumed.exit_code == 0 and "resuming: 1 of 1 episodes already recorded" in resumed.output
    assert "0 recorded" in resumed.output and episode.read_bytes() == before
    # A row of the index that lost fields (edited by hand) is rebuilt from the episode file.
    (out / "index.json").write_text(json.dumps({"episodes": [{"file": episode.name, "seed": 0}]}))
    resumed = _collect(*args[:1], "te_mini_umnl_4", *args[2:])
    assert resumed.exit_code == 0 and "resuming: 1 of 1 episodes already recorded" in resumed.output


def test_resume_refuses_episodes_that_do_not_record_their_settings(tmp_path, short_run):
    """Episodes from before the connector spec and driver were recorded cannot be told apart from
    another geometry's: the resume refuses them rather than guess."""
    out = tmp_path / "run"
    cfg = SimConfig(task=TaskConfig(t_max_s=0.3))
    env = InsertionEnv("te_mini_umnl_4", cfg)
    recorder = EpisodeRecorder(out / "te_mini_umnl_4_s000000.mcap", "scripted")
    recorder.finish(run_episode(env, ScriptedDemonstrator(env.cfg.controller), 0, observers=[recorder]), cfg)
    result = _collect("--connector", "te_mini_umnl_4", "--episodes", "1", "--config", str(short_run), "--out", str(out))
    assert result.exit_code == 2
    assert _error_lines(result) == [
        f"cdp-collect: error: {out / 'te_mini_umnl_4_s000000.mcap'}: records no connector_spec (an older "
        f"cdp-collect wrote it, or it is unreadable), so a resume cannot tell whether connector te_mini_umnl_4 "
        f"changed; record this run into another --out"]


def test_resume_refuses_a_driver_that_now_acts_otherwise(tmp_path, short_run, monkeypatch):
    out = tmp_path / "run"
    args = ["--connector", "te_mini_umnl_4", "--episodes", "1", "--config", str(short_run), "--out", str(out)]
    assert _collect(*args).exit_code == 0
    # Another seed into the same run: recorded, and the summary says what else the directory holds.
    other_seed = _collect(*args, "--seed", "1")
    assert other_seed.exit_code == 0 and "0/1 succeeded" in other_seed.output and "1 recorded" in other_seed.output
    assert f"note: {out} also holds 1 episodes outside this command's plan" in other_seed.output

    # The same driver name reports another setup, as an updated demonstrator or a retrained policy does.
    describe = ScriptedDemonstrator.describe

    def retuned(self):
        description = describe(self)
        description["config"] = {**description["config"], "align_gain": 0.45}
        return description

    monkeypatch.setattr(ScriptedDemonstrator, "describe", retuned)
    result = _collect(*args)
    assert result.exit_code == 2
    assert _error_lines(result) == [
        f"cdp-collect: error: {out / 'te_mini_umnl_4_s000000.mcap'}: driver 'scripted' acts otherwise than "
        f"when this episode was recorded (config.align_gain 0.5 -> 0.45); record this run into another --out"]


def test_an_edited_connector_file_is_simulated_as_edited_within_one_process(tmp_path):
    """The environment cache follows the spec and settings an episode is recorded with, not object ids or
    file paths: a study or script that records again after an edit gets the new geometry."""
    cfg = SimConfig(task=TaskConfig(t_max_s=0.3))
    connector = _user_connector(tmp_path / "mine")
    record_episode(Job(str(connector), 0, "scripted"), tmp_path / "a", cfg)
    _user_connector(tmp_path / "mine", housing_width_mm=12.0)
    record_episode(Job(str(connector), 0, "scripted"), tmp_path / "b", cfg)
    narrow, wide = (read_episode(tmp_path / d / "te_mini_umnl_4_s000000.mcap") for d in ("a", "b"))
    assert wide.metadata["connector_spec"]["housing_width_mm"] == 12.0
    # The wrist camera looks down on the plug: the wider housing covers more of the first frame.
    difference = wide.images["wrist_image"].frame(0).astype(int) - narrow.images["wrist_image"].frame(0).astype(int)
    assert np.abs(difference).mean() > 1.0


def test_the_same_seed_writes_the_same_bytes_on_a_busy_machine(tmp_path, monkeypatch):
    cfg = SimConfig()
    idle = tmp_path / "idle" / record_episode(Job("te_mini_umnl_4", 3, "scripted"), tmp_path / "idle", cfg)["file"]
    ticks = itertools.count(step=0.05)  # every clock read finds the machine 50 ms further on
    monkeypatch.setattr(time, "monotonic", lambda: next(ticks))
    busy = tmp_path / "busy" / record_episode(Job("te_mini_umnl_4", 3, "scripted"), tmp_path / "busy", cfg)["file"]
    assert idle.read_bytes() == busy.read_bytes()


def test_a_killed_recorder_loses_at_most_the_flush_interval_of_sim_time(tmp_path):
    """What a SIGKILL leaves is the ``.partial`` file as it is on disk: snapshots of it, taken as the
    episode runs, recover everything up to one flush interval (plus one 2 ms wrench sample) before."""
    path = tmp_path / "episode.mcap"
    interval_s = 0.25
    snapshots: list[tuple[float, Path]] = []

    class Snapshot:
        def on_reset(self, obs, info):
            pass

        def on_step(self, step):
            now = step.next_info["time_s"]
            if now >= 0.6 * (len(snapshots) + 1):
                snapshots.append((now, shutil.copy(partial_path(path), tmp_path / f"killed_{len(snapshots)}.mcap")))

    env = InsertionEnv("te_mini_umnl_4")
    recorder = EpisodeRecorder(path, "scripted", flush_interval_s=interval_s)
    recorder.finish(run_episode(env, ScriptedDemonstrator(env.cfg.controller), 0,
                                observers=[recorder, Snapshot()]), env.cfg)
    assert len(snapshots) >= 3
    for now, killed in snapshots:
        recovered = read_episode(killed)
        assert recovered.recovery
        kept_s = (recovered.series["wrench"].stamps_ns[-1] - recovered.series["wrench"].stamps_ns[0]) / 1e9
        assert now - kept_s <= interval_s + 0.01, (now, kept_s)
