"""The study's evaluation runs read back: each episode's metrics and Fz trace and, for a failed one, where
and how far into the socket its plug stopped; each evaluation's success pooled over its training seeds."""

from __future__ import annotations

import functools
import math
from collections import defaultdict
from collections.abc import Sequence
from concurrent.futures import Executor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cdp_data.metrics import GroupMetrics, Sidecar, summarize
from cdp_data.report import EpisodeRecord, format_rate, load_episode, metric_cells
from cdp_data.segment import UnsegmentableEpisode, segment_episode
from cdp_sim.config import POLICY_RATE_HZ
from cdp_sim.connectors import load_connector
from cdp_sim.errors import ConfigError
from cdp_train.study.intervals import success_interval
from cdp_train.study.protocol import for_training_seed


@dataclass(frozen=True)
class PooledRate:
    """A success rate pooled over the training seeds an evaluation was made for, its 95 % interval (None: no
    episode) and each seed's rate."""

    rate: float | None
    interval: tuple[float, float] | None
    per_seed: dict[int, float | None]


class EvaluationRuns:
    """Episode records (metrics, Fz trace) of every evaluation run of the study, read once, in parallel by
    ``pool`` (a study has thousands of episodes to decode). An evaluation (e.g. "eval/vision") has a run per
    training seed; its rates pool them."""

    def __init__(self, root: Path, pool: Executor):
        self.root = root
        self.pool = pool
        # Keyed by run: an evaluation's name for one training seed.
        self.records: dict[str, list[EpisodeRecord]] = {}
        # Failed episodes by (connector, termination, last phase): how deep each one's plug ended (None: unknown).
        self.failures: dict[str, dict[tuple[str, str, str], list[float | None]]] = {}
        # How far the plug had moved in the hand by each episode's end, in mm, for its successes and its failures
        # (episodes recorded without the simulator's /sim/plug_in_hand are left out).
        self.in_hand_shifts: dict[str, dict[bool, list[float]]] = {}
        # Per connector, each episode's deepest plug-socket contact overall and into the side walls, in m (the
        # simulator records them in every episode's metadata; a robot's episodes have neither).
        self.penetrations: dict[str, dict[str, list[tuple[float, float]]]] = {}
        self.runs: dict[str, dict[int, str]] = {}  # evaluation -> training seed -> run (protocol.for_training_seed)

    def load(self, evaluation: str, training_seed: int, run_dir: Path) -> None:
        run = for_training_seed(evaluation, training_seed)
        records, failures, shifts, penetrations = [], defaultdict(list), {True: [], False: []}, defaultdict(list)
        for record, failure, depth, shift, penetration in self.pool.map(
                functools.partial(_read_run_episode, label=run), sorted(run_dir.glob("*.mcap")), chunksize=8):
            records.append(record)
            if penetration is not None:
                penetrations[record.metrics.connector].append(penetration)
            if failure is not None:
                failures[failure].append(depth)
            if shift is not None:
                shifts[bool(record.metrics.success)].append(shift)
        self.records[run] = records
        self.failures[run] = dict(failures)
        self.in_hand_shifts[run] = shifts
        self.penetrations[run] = dict(penetrations)
        self.runs.setdefault(evaluation, {})[training_seed] = run

    def __contains__(self, evaluation: str) -> bool:
        return evaluation in self.runs

    def training_seeds(self, evaluation: str) -> list[int]:
        return sorted(self.runs[evaluation])

    def seed_records(self, evaluation: str) -> dict[int, list[EpisodeRecord]]:
        return {seed: self.records[run] for seed, run in sorted(self.runs[evaluation].items())}

    def seed_groups(self, evaluation: str, connectors: Sequence[str] | None = None) -> dict[int, GroupMetrics]:
        return {seed: _group(evaluation, records, connectors)
                for seed, records in self.seed_records(evaluation).items()}

    def group(self, evaluation: str, connectors: Sequence[str] | None = None) -> GroupMetrics:
        """An evaluation's episodes on these connectors (None: all), every training seed's together."""
        return _group(evaluation, [r for records in self.seed_records(evaluation).values() for r in records],
                      connectors)

    def interval(self, evaluation: str, connectors: Sequence[str] | None = None) -> tuple[float, float] | None:
        counts = [(g.successes, g.judged) for g in self.seed_groups(evaluation, connectors).values()]
        return success_interval(counts) if any(n for _, n in counts) else None

    def rate(self, evaluation: str, connectors: Sequence[str]) -> PooledRate:
        interval = self.interval(evaluation, connectors)
        return PooledRate(success_rate(self.group(evaluation, connectors)),
                          None if interval is None else (round(interval[0], 4), round(interval[1], 4)),
                          {seed: success_rate(g) for seed, g in self.seed_groups(evaluation, connectors).items()})

    def rates(self, evaluation: str, connectors: Sequence[str]) -> dict[str, PooledRate]:
        """Success rate of an evaluation per connector and over all of them, for summary.json."""
        return {c: self.rate(evaluation, [c]) for c in connectors} | {"overall": self.rate(evaluation, connectors)}

    def rate_cell(self, evaluation: str, connectors: Sequence[str]) -> str:
        return format_rate(self.group(evaluation, connectors), self.interval(evaluation, connectors))

    def cells(self, evaluation: str, connectors: Sequence[str]) -> list[str]:
        """The cells of the paper's metric columns (report.METRIC_COLUMNS)."""
        return metric_cells(self.group(evaluation, connectors), self.interval(evaluation, connectors))

    def rate_rows(self, evaluations: Sequence[str], connectors: Sequence[str]) -> list[list[str]]:
        """Success of each evaluation per connector, then over all of them."""
        return [[one or "all in-domain", *[self.rate_cell(e, [one] if one else connectors) for e in evaluations]]
                for one in [*connectors, None]]


def _group(evaluation: str, records: Sequence[EpisodeRecord], connectors: Sequence[str] | None) -> GroupMetrics:
    return summarize((evaluation,), [r.metrics for r in records if connectors is None or r.metrics.connector in
                                     connectors])


def success_rate(g: GroupMetrics) -> float | None:
    return None if math.isnan(g.success_rate) else round(g.success_rate, 4)


def _read_run_episode(path: Path, label: str) -> tuple[EpisodeRecord, tuple[str, str, str] | None, float | None,
                                                     float | None, tuple[float, float] | None]:
    """An episode's metrics and Fz trace, how far its plug moved in the hand, its deepest contacts (overall, into
    the walls) and, if it failed, (connector, termination, last phase) and how deep the plug ended."""
    episode, record = load_episode(path, label, Sidecar())
    m, shift, meta = record.metrics, in_hand_shift_mm(episode), episode.metadata
    penetration = ((float(meta["max_penetration_m"]), float(meta["max_wall_penetration_m"]))
                   if "max_wall_penetration_m" in meta else None)
    if m.success:
        return record, None, None, shift, penetration
    return (record, (m.connector, m.termination_reason, _last_phase(episode)), final_depth_mm(episode), shift,
            penetration)


def in_hand_shift_mm(episode) -> float | None:
    """How far the plug's tip had moved in the gripper between the episode's first and last step (sim truth),
    in mm; None for an episode without it (a robot's)."""
    if "plug_in_hand" not in episode.series:
        return None
    positions = episode.series["plug_in_hand"].values
    return float(np.linalg.norm(positions[-1] - positions[0])) * 1000.0


def _last_phase(episode) -> str:
    try:
        phases = segment_episode(episode, POLICY_RATE_HZ).phases
    except (UnsegmentableEpisode, KeyError):
        return "approach (no contact)"
    return next((p for p in reversed(phases) if p not in ("success", "failure")), phases[-1])


@functools.cache
def _mating_depth_mm(connector: str) -> float:
    return load_connector(connector).mating_depth_mm


def final_depth_mm(episode) -> float | None:
    """How far the plug had entered the socket when the episode ended, from the recorded mated height
    (sim logs; approximate by the plug's tilt): ~0 on the socket face, the mating depth when mated."""
    mated = episode.metadata.get("mated_tcp_z_m")
    if mated is None or "tcp_pose" not in episode.series:
        return None
    try:
        mating_depth_mm = _mating_depth_mm(episode.metadata["connector"])
    except (ConfigError, KeyError):
        return None
    return mating_depth_mm - (float(episode.series["tcp_pose"].values[-1, 2]) - float(mated)) * 1000.0
