"""The test-range lock: once a study has evaluated on test seeds (cdp_sim.seeds.TEST), it evaluates on them again
only with the same settings, unless ``cdp-study --rerun-test`` says to, which the lock and the results record as
a reuse of the test set.

The lock is a file beside the study's: ``<name>.test_lock.json`` beside ``<name>.toml``. Neither a fresh ``--out``
nor a fresh ``--results`` escapes it, ``--set`` changes the settings it compares, and a shipped study's lock is
committed with the study. It lists every set of settings the study has evaluated on test seeds, in order: the
settings its results depend on (config.result_settings), their digest, when they were first evaluated and whether
they reused the test set (every set but the first, each admitted by --rerun-test).
"""

from __future__ import annotations

import json
import os
from datetime import UTC, datetime
from pathlib import Path

from cdp_sim.seeds import TEST
from cdp_sim.tomlconfig import table_digest
from cdp_train.study.config import StudyConfig, result_settings

LOCK_SUFFIX = ".test_lock.json"


def on_test_seeds(cfg: StudyConfig) -> bool:
    seeds = cfg.evaluation_seeds
    return max(seeds.start, TEST.start) < min(seeds.stop, TEST.stop)


def _shown(path: Path) -> str:
    """A path as the results record it: relative to the working directory (the repository's) where it is inside."""
    return str(path.resolve().relative_to(Path.cwd())) if path.resolve().is_relative_to(Path.cwd()) else str(path)


class TestRangeLock:
    """The test-range lock of a study file; ``rerun_test``: evaluate on test seeds with new settings."""

    __test__ = False  # a name pytest would otherwise collect

    def __init__(self, study_file: Path, rerun_test: bool = False):
        self.study_file = study_file
        self.path = study_file.with_suffix(LOCK_SUFFIX)
        self.rerun_test = rerun_test

    def _test_runs(self) -> list[dict]:
        if not self.path.is_file():
            return []
        try:
            return json.loads(self.path.read_text())["test_runs"]
        except (json.JSONDecodeError, KeyError, TypeError) as err:
            raise ValueError(f"{self.path}: not a test-range lock ({err})") from None

    def _matching(self, cfg: StudyConfig) -> int | None:
        """The index of the test run with these settings (a setting added since then taking its default)."""
        settings, defaults = result_settings(cfg), result_settings(StudyConfig())
        return next((i for i, run in enumerate(self._test_runs()) if {**defaults, **run["settings"]} == settings),
                    None)

    def check(self, cfg: StudyConfig) -> None:
        """Refuse, in one line naming the study file and the changed settings, a study that would evaluate on test
        seeds the study has evaluated with other settings."""
        runs = self._test_runs()
        if not on_test_seeds(cfg) or not runs or self.rerun_test or self._matching(cfg) is not None:
            return
        last = {**result_settings(StudyConfig()), **runs[-1]["settings"]}
        changed = sorted(name for name, value in result_settings(cfg).items() if last.get(name) != value)
        seeds = cfg.evaluation_seeds
        raise ValueError(f"{self.study_file}: its evaluation seeds {seeds.start}..{seeds.stop - 1} are on the test "
                         f"range, which it evaluated on with other settings (changed: {', '.join(changed)}; see "
                         f"{self.path}); --rerun-test evaluates on it again and records a reuse of the test set")

    def record(self, cfg: StudyConfig) -> None:
        """Add these settings to the lock, before the study first evaluates with them on test seeds."""
        if not on_test_seeds(cfg) or self._matching(cfg) is not None:
            return
        runs = self._test_runs()
        settings = result_settings(cfg)
        runs.append({"settings_digest": table_digest(settings), "first_evaluated": datetime.now(UTC).isoformat(
            timespec="seconds"), "reuse": bool(runs), "settings": settings})
        tmp = self.path.with_name(f"{self.path.name}.tmp")
        tmp.write_text(json.dumps({"study": _shown(self.study_file), "test_runs": runs}, indent=1) + "\n")
        os.replace(tmp, self.path)

    def summary(self, cfg: StudyConfig) -> dict | None:
        """What the results record of the test set: None off test seeds."""
        if not on_test_seeds(cfg):
            return None
        runs, index = self._test_runs(), self._matching(cfg)
        seeds = cfg.evaluation_seeds
        return {"seeds": f"{seeds.start}..{seeds.stop - 1} per connector", "lock": _shown(self.path),
                "settings_digest": None if index is None else runs[index]["settings_digest"],
                "times_reused": max(len(runs) - 1, 0), "reused_by_these_settings": bool(index)}
