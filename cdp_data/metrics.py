"""The paper's evaluation metrics, computed from an episode's recorded streams.

Per episode (``episode_metrics``), from the wrench and TCP pose as recorded, so a real robot's bag
gives the same numbers as a sim log:

- **Window**: the whole episode, from the first to the last ``header.stamp`` of the wrench stream.
  The wrench must span the episode (``MIN_WRENCH_COVERAGE`` of it: of its streams' stamps, and of the
  ``duration_s`` its metadata records); an episode whose wrench stops early or starts late is left
  out, never measured over the stretch it has.
- **Fz**: the recorded ``wrench`` z force in N, taken as the topic contract defines it: tared at
  episode start, **+Fz when the environment pushes the plug up** (pressing on the socket reads
  positive). No offset is subtracted here; a bag from an untared sensor must be tared upstream.
- **Mean vertical force F̄z**: the time average of Fz over the window, the trapezoid integral of Fz
  over time divided by the window's duration — not the sample mean, so a wrench stream whose rate
  varies (a real controller's jitter, dropped samples) does not weight some stretches more than others.
- **Peak vertical force Fz^max**: the largest Fz sample in the window (signed: a pull on the plug,
  Fz < 0, is not a contact load on the socket). The rollout's ``peak_fz_n`` in ``index.json`` is the
  largest ``|Fz|``; the two differ only when the largest excursion is a pull.
- **Completion time T**: from the first wrench stamp to the moment of success. A recorded episode
  stops when it succeeds, so for an outcome read from the file's metadata this is the window's
  duration; for success judged from a mated height (below) it is the first TCP stamp that is mated.

Outcome (``episode_facts``, ``judge_outcome``; ``cdp-segment`` labels the terminal step with the same):
success or failure is a fact about the task (is the plug mated?) that force and pose alone cannot
establish reliably — the simulator decides it from the plug tip's true position in the socket, which
no sensor stream carries. So it is read, first that gives one, from
1. the episode's metadata (``outcome``, ``termination_reason``): what the recorder writes, and a bag
   folder's ``custom_data`` in its ``metadata.yaml``;
2. the sidecar ``episodes.toml`` beside the episode (see ``Sidecar``), an explicit outcome;
3. the episode's ``outcome`` topic (``cdp_data.topics.ROBOT_STREAMS``), its last message;
4. a mated height (``mated_tcp_z_m``: the episode's own metadata, else the sidecar's, else the robot
   settings' ``[outcome]``): success when the measured TCP gets mated (``cdp_data.segment.is_mated``,
   the same test that ends the insertion phase).
With none, the outcome is ``unknown``: the episode counts in the force statistics over all episodes
but not in the success rate or the success-only columns.

Per group (``group_metrics``), as in the paper's Tables I/II: S = N_succ / N_eps (episodes of known
outcome), T̄s over successful episodes, F̄z and Fz^max over all and over successful episodes, each as
mean ± sample standard deviation (ddof = 1; undefined for fewer than two episodes), and the count
of each termination reason.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cdp_data.drivers import LEGACY_KEY, episode_driver
from cdp_data.errors import EpisodeFileError
from cdp_data.mcap_reader import Episode
from cdp_data.segment import MATED_MARGIN_M, is_mated
from cdp_sim.errors import ConfigError
from cdp_sim.tomlconfig import read_toml

SIDECAR_NAME = "episodes.toml"
GROUP_KEYS = ("connector", "driver", "run")
OUTCOMES = ("success", "failure", "unknown")
MIN_WRENCH_COVERAGE = 0.95  # of the episode's duration; sensors of a real bag start and stop a little apart
_SIDECAR_FIELDS = {"connector": str, "driver": str, "outcome": str, "termination_reason": str,
                   "mated_tcp_z_m": float}


@dataclass(frozen=True)
class EpisodeFacts:
    """What the recording cannot measure: the episode's labels and its outcome, if known."""

    connector: str = "unknown"
    driver: str = "unknown"
    seed: int | None = None
    outcome: str = "unknown"
    termination_reason: str = "unknown"
    mated_tcp_z_m: float | None = None  # success when the measured TCP gets mated at this height
    source: str = "none"  # where the outcome came from: "metadata", "sidecar", "topic", "mated height", "none"


@dataclass(frozen=True)
class OutcomeRule:
    """A robot's rule for episodes whose outcome nobody recorded (the ``[outcome]`` table of its settings):
    success when the TCP gets mated at ``mated_tcp_z_m`` (world frame, m; ``is_mated`` with this margin)."""

    mated_tcp_z_m: float | None = None
    mated_margin_m: float = MATED_MARGIN_M

    def __post_init__(self) -> None:
        if self.mated_margin_m < 0:
            raise ValueError("outcome: mated_margin_m must be >= 0")


@dataclass(frozen=True)
class Sidecar:
    """The ``episodes.toml`` of a directory of episodes: facts for bags without episode metadata. Top-level
    keys apply to every episode in the directory; an ``[episodes."NAME"]`` table (a file name, or a bag
    folder's name) overrides them for one episode::

        connector = "te_mini_umnl_6"
        driver = "policy:vft"
        mated_tcp_z_m = 0.0131          # success when the TCP z gets this low (world frame, m)
        [episodes."bag_007.mcap"]
        outcome = "failure"
        termination_reason = "operator_stop"
    """

    defaults: dict = field(default_factory=dict)
    episodes: dict[str, dict] = field(default_factory=dict)

    def for_file(self, name: str) -> dict:
        return {**self.defaults, **self.episodes.get(name, {})}


def read_sidecar(run_dir: Path) -> Sidecar:
    """The run's sidecar, empty when there is none; a malformed one raises ``ConfigError``."""
    path = run_dir / SIDECAR_NAME
    if not path.is_file():
        return Sidecar()
    data = read_toml(path)
    episodes = data.pop("episodes", {})
    if not isinstance(episodes, dict):
        raise ConfigError(str(path), "'episodes' must hold one table per file")
    _check_sidecar_table(path, "", data)
    for name, table in episodes.items():
        if not isinstance(table, dict):
            raise ConfigError(str(path), f"'episodes.\"{name}\"' must be a table")
        _check_sidecar_table(path, f'episodes."{name}".', table)
    return Sidecar(data, episodes)


def _check_sidecar_table(path: Path, prefix: str, table: dict) -> None:
    for key, value in table.items():
        kind = _SIDECAR_FIELDS.get("driver" if key == LEGACY_KEY else key)
        if kind is None:
            raise ConfigError(str(path), f"unknown key '{prefix}{key}' (known: {', '.join(_SIDECAR_FIELDS)})")
        if not isinstance(value, kind) and not (kind is float and isinstance(value, int)):
            raise ConfigError(str(path), f"'{prefix}{key}' must be a {kind.__name__}")
        if key == "outcome" and value not in OUTCOMES:
            raise ConfigError(str(path), f"'{prefix}outcome' must be one of {', '.join(OUTCOMES)}")


class Sidecars:
    """The sidecar facts of episodes (files or bag folders), each from the ``episodes.toml`` in its directory,
    read once per directory; a malformed one raises ``ConfigError``."""

    def __init__(self) -> None:
        self._read: dict[Path, Sidecar] = {}

    def of(self, path: Path) -> Sidecar:
        """The sidecar of the directory holding episode ``path``."""
        folder = path.parent
        if folder not in self._read:
            self._read[folder] = read_sidecar(folder)
        return self._read[folder]


def episode_facts(episode: Episode, sidecar: dict | None = None, rule: OutcomeRule = OutcomeRule()) -> EpisodeFacts:
    """The episode's facts, each from the first source that has it (see the module's docstring)."""
    metadata, side = episode.metadata, sidecar or {}
    seed = metadata.get("seed")
    labels = {"connector": str(metadata.get("connector") or side.get("connector") or "unknown"),
              "driver": str(episode_driver(metadata) or episode_driver(side) or "unknown")}
    mated = next((float(m) for m in (metadata.get("mated_tcp_z_m"), side.get("mated_tcp_z_m"), rule.mated_tcp_z_m)
                  if m is not None), None)
    known = {"seed": _int_or_none(seed), "mated_tcp_z_m": mated, **labels}
    if metadata.get("outcome") in ("success", "failure"):
        return EpisodeFacts(**known, outcome=metadata["outcome"],
                            termination_reason=str(metadata.get("termination_reason") or metadata["outcome"]),
                            source="metadata")
    if side.get("outcome") in ("success", "failure"):
        return EpisodeFacts(**known, outcome=side["outcome"],
                            termination_reason=side.get("termination_reason", side["outcome"]), source="sidecar")
    said = episode.labels.get("outcome")
    if said is not None and said.values:
        if said.values[-1] not in ("success", "failure"):
            raise EpisodeFileError(episode.path, f"the outcome topic's last message is '{said.values[-1]}' "
                                                 "(expected 'success' or 'failure', or a Bool)")
        return EpisodeFacts(**known, outcome=said.values[-1], termination_reason=said.values[-1], source="topic")
    return EpisodeFacts(**known, source="mated height" if mated is not None else "none")


def judge_outcome(episode: Episode, facts: EpisodeFacts,
                  margin_m: float = MATED_MARGIN_M) -> tuple[str, str, int | None]:
    """(outcome, termination reason, moment of success in ns or None) of an episode with these facts."""
    if facts.source != "mated height":
        return facts.outcome, facts.termination_reason, None
    pose = episode.series.get("tcp_pose")
    if pose is None:
        raise EpisodeFileError(episode.path, "no tcp_pose stream: the mated height cannot be checked")
    mated = np.flatnonzero(is_mated(pose.values[:, 2], facts.mated_tcp_z_m, margin_m))
    if len(mated) == 0:
        return "failure", "not_mated", None
    return "success", "mated_height", int(pose.stamps_ns[mated[0]])


def _int_or_none(value) -> int | None:
    try:
        return int(value)
    except (TypeError, ValueError):
        return None


@dataclass(frozen=True)
class EpisodeMetrics:
    file: str
    run: str
    connector: str
    driver: str
    seed: int | None
    outcome: str  # "success", "failure" or "unknown"
    termination_reason: str
    outcome_source: str
    completion_time_s: float
    mean_fz_n: float
    peak_fz_n: float
    duration_s: float
    wrench_samples: int

    @property
    def success(self) -> bool:
        return self.outcome == "success"

    def key(self, by: Sequence[str]) -> tuple[str, ...]:
        return tuple(str(getattr(self, k)) for k in by)


def time_average(stamps_ns: np.ndarray, values: np.ndarray) -> float:
    """Trapezoid integral of ``values`` over time, divided by the time spanned."""
    dt_s = np.diff(stamps_ns).astype(np.float64) / 1e9
    return float(np.sum((values[1:] + values[:-1]) * dt_s) / 2.0 / np.sum(dt_s))


def episode_metrics(episode: Episode, run: str = "", sidecar: dict | None = None,
                    rule: OutcomeRule = OutcomeRule()) -> EpisodeMetrics:
    """The paper's per-episode metrics; raises ``EpisodeFileError`` when the wrench cannot give them."""
    wrench = episode.series.get("wrench")
    if wrench is None:
        raise EpisodeFileError(episode.path, "no wrench stream: the force metrics need it")
    if len(wrench.stamps_ns) < 2:
        raise EpisodeFileError(episode.path, f"wrench has {len(wrench.stamps_ns)} sample(s): no time span "
                                             "to average the force over")
    _check_wrench_spans_episode(episode, wrench.stamps_ns)
    facts = episode_facts(episode, sidecar, rule)
    stamps, fz = wrench.stamps_ns, wrench.values[:, 2]
    start, end = int(stamps[0]), int(stamps[-1])
    outcome, reason, succeeded_ns = judge_outcome(episode, facts, rule.mated_margin_m)
    done = end if succeeded_ns is None else succeeded_ns
    return EpisodeMetrics(
        file=str(episode.path), run=run, connector=facts.connector, driver=facts.driver, seed=facts.seed,
        outcome=outcome, termination_reason=reason, outcome_source=facts.source,
        completion_time_s=(done - start) / 1e9, mean_fz_n=time_average(stamps, fz), peak_fz_n=float(fz.max()),
        duration_s=(end - start) / 1e9, wrench_samples=len(stamps))


def _check_wrench_spans_episode(episode: Episode, stamps_ns: np.ndarray) -> None:
    duration_ns = episode.end_ns - episode.start_ns
    recorded_s = episode.metadata.get("duration_s")
    if isinstance(recorded_s, int | float) and math.isfinite(recorded_s):
        duration_ns = max(duration_ns, int(recorded_s * 1e9))
    covered_ns = int(stamps_ns[-1] - stamps_ns[0])
    if covered_ns < MIN_WRENCH_COVERAGE * duration_ns:
        first, last = ((int(t) - episode.start_ns) / 1e9 for t in (stamps_ns[0], stamps_ns[-1]))
        raise EpisodeFileError(episode.path, f"the wrench spans {covered_ns / 1e9:.2f} s ({first:.2f}–{last:.2f} s) of "
                                             f"the episode's {duration_ns / 1e9:.2f} s: the force metrics and the "
                                             "completion time need it throughout")


@dataclass(frozen=True)
class Stat:
    """Mean ± sample standard deviation of ``n`` values; NaN where undefined."""

    mean: float
    std: float
    n: int

    @classmethod
    def of(cls, values: Iterable[float]) -> Stat:
        v = np.asarray(list(values), dtype=np.float64)
        mean = float(v.mean()) if len(v) else math.nan
        std = float(v.std(ddof=1)) if len(v) > 1 else math.nan
        return cls(mean, std, len(v))


@dataclass(frozen=True)
class GroupMetrics:
    key: tuple[str, ...]
    episodes: int
    successes: int
    unknown: int  # episodes of unknown outcome: not in S
    completion_time_s: Stat  # successful episodes
    mean_fz_all_n: Stat
    mean_fz_success_n: Stat
    peak_fz_all_n: Stat
    peak_fz_success_n: Stat
    terminations: dict[str, int]

    @property
    def judged(self) -> int:
        return self.episodes - self.unknown

    @property
    def success_rate(self) -> float:
        return self.successes / self.judged if self.judged else math.nan


def summarize(key: tuple[str, ...], episodes: Sequence[EpisodeMetrics]) -> GroupMetrics:
    ok = [e for e in episodes if e.success]
    reasons = Counter(e.termination_reason for e in episodes)
    return GroupMetrics(
        key=key, episodes=len(episodes), successes=len(ok), unknown=sum(e.outcome == "unknown" for e in episodes),
        completion_time_s=Stat.of(e.completion_time_s for e in ok),
        mean_fz_all_n=Stat.of(e.mean_fz_n for e in episodes), mean_fz_success_n=Stat.of(e.mean_fz_n for e in ok),
        peak_fz_all_n=Stat.of(e.peak_fz_n for e in episodes), peak_fz_success_n=Stat.of(e.peak_fz_n for e in ok),
        terminations=dict(sorted(reasons.items())))


def group_metrics(episodes: Sequence[EpisodeMetrics], by: Sequence[str]) -> list[GroupMetrics]:
    """One ``GroupMetrics`` per distinct value of the ``by`` fields, sorted by key."""
    unknown = sorted(set(by) - set(GROUP_KEYS))
    if unknown:
        raise ValueError(f"cannot group by '{unknown[0]}' (choose from {', '.join(GROUP_KEYS)})")
    groups: dict[tuple[str, ...], list[EpisodeMetrics]] = {}
    for e in episodes:
        groups.setdefault(e.key(by), []).append(e)
    return [summarize(key, groups[key]) for key in sorted(groups)]
