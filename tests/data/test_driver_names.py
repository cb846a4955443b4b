"""The registry of what drives an episode is named "driver" end to end; episodes, index rows and sidecars
written before that, which name it "controller", still read."""

import json

from click.testing import CliRunner

from cdp_data import mcap_writer
from cdp_data.collect_cli import main as collect_main
from cdp_data.mcap_reader import read_episode
from cdp_data.metrics import episode_facts, read_sidecar
from tests.data.test_report import write_episode

OLD_NAMES = {"driver": "controller", "driver_config_hash": "controller_config_hash",
             "driver_digest": "controller_digest", "driver_config": "controller_config"}


def _collect(*args: str):
    return CliRunner().invoke(collect_main, list(args))


def test_collect_takes_driver_and_no_longer_takes_controller(tmp_path):
    result = _collect("--controller", "scripted", "--out", str(tmp_path / "run"))
    assert result.exit_code == 2 and "No such option '--controller'" in result.output
    assert not (tmp_path / "run").exists()


def test_reports_read_an_old_episodes_controller_key_as_its_driver(tmp_path):
    old = read_episode(write_episode(tmp_path / "old.mcap", [0.0, 1.0], [0.0, 1.0], frames=3))
    old.metadata.pop("driver")
    old.metadata["controller"] = "policy:runs/p"
    assert episode_facts(old).driver == "policy:runs/p"
    (tmp_path / "episodes.toml").write_text('controller = "teleop"\n')
    old.metadata.pop("controller")
    assert episode_facts(old, read_sidecar(tmp_path).for_file("old.mcap")).driver == "teleop"


def test_resume_refuses_an_episode_recorded_with_controller_digest_and_says_why(tmp_path, monkeypatch):
    out = tmp_path / "run"
    args = ["--connector", "te_mini_umnl_4", "--episodes", "1", "--out", str(out)]
    (tmp_path / "short.toml").write_text("[task]\nt_max_s = 0.3\n")
    args += ["--config", str(tmp_path / "short.toml")]
    add_metadata = mcap_writer.EpisodeWriter.add_metadata

    def as_an_older_collect_wrote_it(self, name, facts):
        add_metadata(self, name, {OLD_NAMES.get(key, key): value for key, value in facts.items()})

    monkeypatch.setattr(mcap_writer.EpisodeWriter, "add_metadata", as_an_older_collect_wrote_it)
    assert _collect(*args).exit_code == 0
    monkeypatch.undo()
    index = out / "index.json"
    rows = [{OLD_NAMES.get(k, k): v for k, v in row.items()} for row in json.loads(index.read_text())["episodes"]]
    index.write_text(json.dumps({"episodes": rows}))
    episode = out / "te_mini_umnl_4_s000000.mcap"
    before = episode.read_bytes()

    result = _collect(*args)
    assert result.exit_code == 2
    assert result.stderr.splitlines() == [
        f"cdp-collect: error: {episode}: records no driver_digest (an older cdp-collect recorded it, as "
        f"controller_digest), so a resume cannot tell whether driver 'scripted' acts as it did when the episode "
        f"was recorded; record this run into another --out"]
    assert episode.read_bytes() == before
