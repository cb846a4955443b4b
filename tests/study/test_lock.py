import dataclasses
import json
import re

import pytest
from click.testing import CliRunner

from cdp_train.study.cli import main as study_main
from cdp_train.study.config import STUDIES_DIR, load_study
from cdp_train.study.lock import TestRangeLock
from tests.train.test_training import TINY


def _study_file(tmp_path, **fields):
    """The quick study with these top-level fields, on tiny policies: a study file of its own, so with its own
    test-range lock beside it."""
    text = (STUDIES_DIR / "quick.toml").read_text().replace("n_action_steps = 1", "n_action_steps = 8")
    for key, value in fields.items():
        text, found = re.subn(rf"^{key} = .*$", f"{key} = {value}", text, flags=re.M)
        if not found:
            text = text.replace("\n# where it runs\n", f"\n{key} = {value}\n# where it runs\n")
    text = text.replace("[policy_overrides]\n", "[policy_overrides]\n" + "".join(
        f"{key} = {json.dumps(list(value) if isinstance(value, tuple) else value)}\n" for key, value in TINY))
    path = tmp_path / "mine.toml"
    path.write_text(text)
    return path


def _invoke(*args: str):
    return CliRunner().invoke(study_main, list(args))


def test_a_study_evaluates_on_its_test_seeds_with_one_set_of_settings_unless_told_to_reuse_them(tmp_path):
    out, results = tmp_path / "study", tmp_path / "results"
    path = _study_file(tmp_path, out=json.dumps(str(out)), results=json.dumps(str(results)), workers=1,
                       in_domain='["te_mini_umnl_6"]', demos_per_connector=2, eval_episodes=1, eval_seed="900_000",
                       max_batches_per_epoch=1, batch_size=4,
                       stages='["demos", "dataset", "train", "eval", "replanning", "results"]')
    lock_path = tmp_path / "mine.test_lock.json"
    first = _invoke(str(path), "--stages", "demos,dataset,train,eval,results")
    assert first.exit_code == 0, first.output
    runs = json.loads(lock_path.read_text())["test_runs"]
    assert [run["reuse"] for run in runs] == [False] and runs[0]["settings"]["eval_seed"] == 900_000
    assert "out" not in runs[0]["settings"] and "training_seeds" not in runs[0]["settings"]
    summary = json.loads((results / "summary.json").read_text())
    assert summary["test_set"] == {"seeds": "900000..900000 per connector", "lock": str(lock_path),
                                   "settings_digest": runs[0]["settings_digest"], "times_reused": 0,
                                   "reused_by_these_settings": False}
    # Changed settings are refused, in one line naming the study file and the setting, before anything is written,
    # in the study's directory or in a fresh one.
    state, lock = (out / "stages.json").read_text(), lock_path.read_text()
    for where in ([], ["--out", str(tmp_path / "elsewhere")]):
        refused = _invoke(str(path), "--set", "probe_episodes=1", "--stages", "replanning,results", *where)
        assert refused.exit_code == 2
        assert refused.stderr.startswith(f"cdp-study: error: {path}: its evaluation seeds 900000..900000 are on the "
                                         "test range, which it evaluated on with other settings (changed: "
                                         "probe_episodes;")
        assert len(refused.stderr.splitlines()) == 1
    assert (out / "stages.json").read_text() == state and lock_path.read_text() == lock
    assert not (out / "replanning").exists() and not (tmp_path / "elsewhere").exists()
    # --rerun-test evaluates on them; the lock and the results record the reuse.
    rerun = _invoke(str(path), "--set", "probe_episodes=1", "--stages", "replanning,results", "--rerun-test")
    assert rerun.exit_code == 0, rerun.output
    runs = json.loads(lock_path.read_text())["test_runs"]
    assert [run["reuse"] for run in runs] == [False, True] and runs[1]["settings"]["probe_episodes"] == 1
    summary = json.loads((results / "summary.json").read_text())
    assert (summary["test_set"]["times_reused"], summary["test_set"]["reused_by_these_settings"]) == (1, True)
    assert "the test set has been reused 1 time(s)" in (results / "tables.md").read_text()
    assert json.loads((results / "run_info.json").read_text())["test_set"] == summary["test_set"]


def test_the_lock_ignores_development_seeds_and_gives_a_setting_added_since_its_default(tmp_path):
    path = tmp_path / "mine.toml"
    development = dataclasses.replace(load_study("quick"), eval_seed=600_000)
    TestRangeLock(path).record(development)
    assert not path.with_suffix(".test_lock.json").exists()
    test = dataclasses.replace(development, eval_seed=900_000)
    TestRangeLock(path).record(test)
    lock_path = path.with_suffix(".test_lock.json")
    lock = json.loads(lock_path.read_text())
    del lock["test_runs"][0]["settings"]["probe_episodes"]  # as a lock written before the field existed
    lock_path.write_text(json.dumps(lock))
    TestRangeLock(path).check(test)
    with pytest.raises(ValueError, match=r"changed: epochs;"):
        TestRangeLock(path).check(dataclasses.replace(test, epochs=2))
    TestRangeLock(path, rerun_test=True).check(dataclasses.replace(test, epochs=2))
    TestRangeLock(path).check(dataclasses.replace(test, training_seeds=(1, 2), workers=1))  # how it runs, not what
    # Evaluation seeds that reach into the test range from below are on it.
    with pytest.raises(ValueError, match="its evaluation seeds 899999..900000 are on the test range"):
        TestRangeLock(path).check(dataclasses.replace(test, eval_seed=899_999, eval_episodes=2, epochs=2))
    lock_path.write_text("{}")
    with pytest.raises(ValueError, match=f"{lock_path}: not a test-range lock"):
        TestRangeLock(path).check(test)
