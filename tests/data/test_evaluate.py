"""One evaluator for any policy (issue #31, 4): cdp-eval over a seed set, episodes and report as our rollouts."""

import json
from dataclasses import replace

import pytest
from click.testing import CliRunner

from cdp_data.eval_cli import main as eval_main
from cdp_data.evaluate import EvaluationError, check_seeds, run_evaluation
from cdp_sim.config import SimConfig
from cdp_sim.seeds import DEVELOPMENT, TEST

SHORT = "[task]\nt_max_s = 3.0\n"


def _short_config() -> SimConfig:
    cfg = SimConfig()
    return replace(cfg, task=replace(cfg.task, t_max_s=4.0))


def test_random_and_scripted_policies_are_recorded_and_reported_like_our_rollouts(tmp_path):
    cfg = _short_config()
    for policy in ("random", "scripted"):
        out = tmp_path / policy
        evaluation = run_evaluation(policy, ["te_mini_umnl_6"], 2, DEVELOPMENT.start, out, cfg)
        assert [row["seed"] for row in evaluation.rows] == [DEVELOPMENT.start, DEVELOPMENT.start + 1]
        assert sorted(p.name for p in out.glob("*.mcap")) == [f"te_mini_umnl_6_s{s}.mcap" for s in (500000, 500001)]
        assert len(json.loads((out / "index.json").read_text())["episodes"]) == 2
        assert (out / "report" / "report.md").is_file() and (out / "report" / "episodes.csv").is_file()
        assert evaluation.content.overall.episodes == 2 and not evaluation.content.left_out
    recorded = []
    scripted = run_evaluation("scripted", ["te_mini_umnl_6"], 2, DEVELOPMENT.start, tmp_path / "scripted", cfg,
                              on_episode=recorded.append)
    assert recorded == [] and all(row["success"] for row in scripted.rows)  # a resume: nothing recorded again
    assert scripted.content.overall.successes == 2
    random_run = run_evaluation("random", ["te_mini_umnl_6"], 2, DEVELOPMENT.start, tmp_path / "random", cfg)
    assert not any(row["success"] for row in random_run.rows)
    assert {row["driver"] for row in random_run.rows} == {"random"}


def test_a_policy_from_any_module_runs_through_the_cli(tmp_path, monkeypatch):
    (tmp_path / "downward.py").write_text(
        "import numpy as np\n\n"
        "class Downward:\n"
        "    def __init__(self):\n        self.episodes = 0\n\n"
        "    def reset(self, obs, info):\n        self.episodes += 1\n\n"
        "    def __call__(self, obs, info):\n        return np.array([0.0, 0.0, -0.001])\n\n"
        "def make(env):\n    return Downward()\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "short.toml").write_text(SHORT)
    out = tmp_path / "run"
    result = CliRunner().invoke(eval_main, ["--policy", "callable:downward:make", "--connector", "usb_a",
                                            "--episodes", "1", "--out", str(out),
                                            "--config", str(tmp_path / "short.toml")])
    assert result.exit_code == 0, result.output
    assert "usb_a" in result.output and (out / "report" / "report.html").is_file()
    assert json.loads((out / "index.json").read_text())["episodes"][0]["driver"] == "callable:downward:make"


@pytest.mark.parametrize(("seed", "episodes", "problem"), [
    (TEST.start - 1, 2, f"seeds {TEST.start - 1} to {TEST.start} reach into the test range"),
    (TEST.stop - 1, 2, f"seeds {TEST.stop - 1} to {TEST.stop} go past every seed range"),
])
def test_cli_refuses_test_seeds_in_one_line_before_writing_anything(tmp_path, seed, episodes, problem):
    out = tmp_path / "run"
    result = CliRunner().invoke(eval_main, ["--policy", "scripted", "--seed", str(seed), "--episodes", str(episodes),
                                            "--out", str(out)])
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"cdp-eval: error: {problem}"), result.output
    assert not out.exists()


def test_test_seeds_only_when_asked_and_training_seeds_with_a_note():
    with pytest.raises(EvaluationError, match="--allow-test-seeds"):
        check_seeds(TEST.start, 10)
    assert check_seeds(TEST.start, 10, allow_test_seeds=True) == []
    assert check_seeds(DEVELOPMENT.start, 10) == []
    assert "training range" in check_seeds(0, 10)[0]


def test_a_policy_answering_out_of_shape_is_one_error_line(tmp_path, monkeypatch):
    (tmp_path / "flat.py").write_text("def make(env):\n    return lambda obs, info: [0.0, 0.0]\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    result = CliRunner().invoke(eval_main, ["--policy", "callable:flat:make", "--connector", "usb_a", "--episodes",
                                            "1", "--out", str(tmp_path / "run")])
    assert result.exit_code == 2
    assert result.output.strip() == ("cdp-eval: error: policy 'callable:flat:make' returned an action of shape (2,), "
                                     "not (3,): (dx, dy, dz)")
