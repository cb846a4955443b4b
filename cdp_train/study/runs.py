"""The study's evaluation runs read back: each episode's metrics and Fz trace, its way down to the socket and,
for a failed one, where and how far into the socket its plug stopped; each evaluation's success pooled over its
training seeds."""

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

# First touch: a 50 ms mean of Fz above 0.3 N, ~4 x that mean's noise (the F/T's 0.3 N, low-passed at 100 Hz).
TOUCH_MEAN_WINDOW_S = 0.05
TOUCH_FORCE_N = 0.3
# Tip in: the plug's tip this far below the socket face, in the mouth (on its chamfer or past it).
TIP_IN_MM = 0.5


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
        # Each episode's way down (the simulator's, which record the socket's offset): ApproachPath, None where the
        # plug never touched.
        self.approaches: dict[str, list[ApproachPath | None]] = {}
        # How the tip reached the mouth and what the hand did after, for successes and failures (the simulator's
        # episodes whose tip went in).
        self.tip_ins: dict[str, dict[bool, list[TipIn]]] = {}
        self.runs: dict[str, dict[int, str]] = {}  # evaluation -> training seed -> run (protocol.for_training_seed)

    def load(self, evaluation: str, training_seed: int, run_dir: Path) -> None:
        run = for_training_seed(evaluation, training_seed)
        records, failures, shifts, penetrations = [], defaultdict(list), {True: [], False: []}, defaultdict(list)
        approaches, tip_ins = [], {True: [], False: []}
        for facts in self.pool.map(functools.partial(_read_run_episode, label=run), sorted(run_dir.glob("*.mcap")),
                                   chunksize=8):
            record = facts.record
            records.append(record)
            if facts.penetration is not None:
                penetrations[record.metrics.connector].append(facts.penetration)
            if facts.failure is not None:
                failures[facts.failure].append(facts.depth)
            if facts.shift is not None:
                shifts[bool(record.metrics.success)].append(facts.shift)
            if facts.socket_known:
                approaches.append(facts.approach)
            if facts.tip_in is not None:
                tip_ins[bool(record.metrics.success)].append(facts.tip_in)
        self.records[run] = records
        self.approaches[run] = approaches
        self.tip_ins[run] = tip_ins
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


@dataclass(frozen=True)
class ApproachPath:
    """How the hand came down onto the socket, in mm: its lateral distance from the socket's axis at the start and
    at first touch, and how far it moved sideways in between. The axis is the socket's offset; the grasp's own
    offset (a few tenths of a mm) is left out."""

    start_mm: float
    contact_mm: float
    travel_mm: float


@dataclass(frozen=True)
class _EpisodeFacts:
    record: EpisodeRecord
    failure: tuple[str, str, str] | None  # (connector, termination, last phase) of a failed episode
    depth: float | None  # how deep a failed episode's plug ended
    shift: float | None  # how far the plug moved in the hand
    penetration: tuple[float, float] | None  # deepest contacts: overall, into the walls
    socket_known: bool  # the episode records the socket's offset (the simulator's do)
    approach: ApproachPath | None
    tip_in: TipIn | None


def _read_run_episode(path: Path, label: str) -> _EpisodeFacts:
    """An episode's metrics and Fz trace, how far its plug moved in the hand, its deepest contacts, its way down
    and, if it failed, (connector, termination, last phase) and how deep the plug ended."""
    episode, record = load_episode(path, label, Sidecar())
    m, meta = record.metrics, episode.metadata
    penetration = ((float(meta["max_penetration_m"]), float(meta["max_wall_penetration_m"]))
                   if "max_wall_penetration_m" in meta else None)
    failed = not m.success
    return _EpisodeFacts(record, (m.connector, m.termination_reason, _last_phase(episode)) if failed else None,
                         final_depth_mm(episode) if failed else None, in_hand_shift_mm(episode), penetration,
                         "socket_offset_m" in meta.get("randomization", {}), approach_path(episode),
                         tip_in(episode))


def approach_path(episode) -> ApproachPath | None:
    """The hand's way down to first touch: the first wrench sample where Fz, averaged over the 50 ms before it,
    exceeds TOUCH_FORCE_N. The phase labels' contact (a step's median over the demonstrator's threshold) comes
    up to a few steps later, the hand already sliding. None without a touch or without the socket's offset (a
    robot's episode)."""
    offset = episode.metadata.get("randomization", {}).get("socket_offset_m")
    if offset is None or "wrench" not in episode.series or "tcp_pose" not in episode.series:
        return None
    wrench, tcp = episode.series["wrench"], episode.series["tcp_pose"]
    if len(wrench.stamps_ns) < 2:
        return None
    per_sample_ns = float(np.median(np.diff(wrench.stamps_ns)))
    n = max(1, round(TOUCH_MEAN_WINDOW_S * 1e9 / per_sample_ns))
    above = np.flatnonzero(np.convolve(wrench.values[:, 2], np.ones(n) / n, mode="valid") > TOUCH_FORCE_N)
    if above.size == 0:
        return None
    contact = min(int(np.searchsorted(tcp.stamps_ns, wrench.stamps_ns[above[0] + n - 1])), len(tcp.values) - 1)
    hand, socket = tcp.values[:, :2], np.asarray(offset[:2], dtype=float)
    return ApproachPath(*(1000.0 * float(np.linalg.norm(v)) for v in
                          (hand[0] - socket, hand[contact] - socket, hand[contact] - hand[0])))


@dataclass(frozen=True)
class TipIn:
    """How the plug's tip reached the socket's mouth (TIP_IN_MM below the face) and what the hand did after. On the
    face, from first touch to tip-in: the median Fz pressed and how far the tip had moved in the gripper (a plug
    dragged across the face rolls and shifts in hand). At tip-in: the tip's distance from the socket's axis (past
    the mouth's chamfer, the tip is in the bore; on the chamfer it is caught on its slope). After it: the hand's
    distance from the axis, then and at the end, in mm, and the largest lateral force, in N. Forces are a step's
    median over the 50 ms before it. A hand walking off the axis while the walls hold the tip builds the lateral
    force that the grasp, not the socket, gives way to."""

    face_force_n: float
    tip_shift_in_hand_mm: float
    tip_off_axis_mm: float
    hand_at_tip_in_mm: float
    hand_at_end_mm: float
    peak_lateral_force_n: float


def tip_in(episode) -> TipIn | None:
    """None where the tip never went in, or for an episode without the simulator's tip in the gripper and the
    socket's offset (a robot's)."""
    offset = episode.metadata.get("randomization", {}).get("socket_offset_m")
    if offset is None or not all(k in episode.series for k in ("plug_in_hand", "tcp_pose", "wrench")):
        return None
    steps = episode.synchronized(POLICY_RATE_HZ)
    tcp, tip_in_hand = steps.values("tcp_pose"), steps.values("plug_in_hand")
    depth_mm = -(tcp[:, 2] + tip_in_hand[:, 2]) * 1000.0
    inside = np.flatnonzero(depth_mm > TIP_IN_MM)
    if inside.size == 0:
        return None
    first = int(inside[0])
    socket = np.asarray(offset[:2], dtype=float)
    off_axis_mm = 1000.0 * np.linalg.norm(tcp[:, :2] - socket, axis=1)
    force = np.array([np.median(window[:, :3], axis=0) if len(window) else np.zeros(3)
                      for window in (steps.window("wrench", k, TOUCH_MEAN_WINDOW_S) for k in range(len(steps)))])
    pressed = np.flatnonzero(force[: first + 1, 2] > TOUCH_FORCE_N)
    touch = int(pressed[0]) if pressed.size else first
    return TipIn(face_force_n=float(np.median(force[touch: first + 1, 2])),
                 tip_shift_in_hand_mm=1000.0 * float(np.linalg.norm(tip_in_hand[first, :2] - tip_in_hand[0, :2])),
                 tip_off_axis_mm=1000.0 * float(np.linalg.norm(tcp[first, :2] + tip_in_hand[first, :2] - socket)),
                 hand_at_tip_in_mm=float(off_axis_mm[first]), hand_at_end_mm=float(off_axis_mm[-1]),
                 peak_lateral_force_n=float(np.linalg.norm(force[first:, :2], axis=1).max()))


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
    """How far the plug's tip had entered the socket when the episode ended, in mm: ~0 on the socket face, the
    mating depth when mated. Sim logs record the tip in the gripper (``plug_in_hand``): the tip's height below
    the face (at z = 0), however the plug slid up the fingers or tilted; otherwise the TCP's height above the
    recorded mated height, which counts a plug pushed up the fingers as inserted."""
    if "tcp_pose" not in episode.series:
        return None
    tcp_z = float(episode.series["tcp_pose"].values[-1, 2])
    if "plug_in_hand" in episode.series:
        return -(tcp_z + float(episode.series["plug_in_hand"].values[-1, 2])) * 1000.0
    mated = episode.metadata.get("mated_tcp_z_m")
    if mated is None:
        return None
    try:
        mating_depth_mm = _mating_depth_mm(episode.metadata["connector"])
    except (ConfigError, KeyError):
        return None
    return mating_depth_mm - (tcp_z - float(mated)) * 1000.0
