"""Phase segmentation from the force and position streams alone (paper, Data Collection).

approach   until Fz exceeds z_th^1 (contact),
alignment  until Fz drops below z_th^2 after contact,
insertion  until the TCP is mated (``is_mated``: ``z_r < z_th + mated_margin_m``) or the episode ends,
then the episode's outcome (``success`` / ``failure``) labels its terminal step.

``is_mated`` is the project's one definition of a mated plug seen from the TCP: the report's
success-by-height rule (``cdp_data.metrics``) uses it too.

The phase machine runs on the synchronized steps (the control steps at which a driver decides),
as the demonstrator does, so the labels mean "the phase decided from the observation at this step".
Robustness to sensor noise: Fz at a step is the median of the wrench samples in the
``filter_window_s`` before it, at whatever rate the wrench was recorded (real bags differ from the
cameras'); a switch needs its condition on ``debounce_steps`` consecutive steps; and z_th^2 < z_th^1
gives hysteresis between contact and release.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cdp_data.mcap_reader import Episode, SynchronizedSteps
from cdp_sim.demonstrator import DemonstratorConfig

PHASE_NAMES = ("approach", "alignment", "insertion", "success", "failure")
_DEMO = DemonstratorConfig()
MATED_MARGIN_M = _DEMO.mated_margin_m


def is_mated(tcp_z_m, mated_tcp_z_m: float, margin_m: float = MATED_MARGIN_M):
    """Whether the TCP height (a number or an array, m) is that of a mated plug: below the mated height plus
    the margin, as the demonstrator ends its insertion."""
    return np.asarray(tcp_z_m) < float(mated_tcp_z_m) + margin_m


@dataclass(frozen=True)
class SegmentConfig:
    contact_force_n: float = _DEMO.contact_force_n  # z_th^1
    release_force_n: float = _DEMO.release_force_n  # z_th^2
    # z_th: TCP height of a mated plug; None takes the episode's own (sim logs record it), else the
    # insertion phase runs to the end of the episode.
    mated_tcp_z_m: float | None = None
    mated_margin_m: float = MATED_MARGIN_M
    filter_window_s: float = _DEMO.force_filter_window_s
    debounce_steps: int = 1

    def __post_init__(self) -> None:
        if not self.release_force_n < self.contact_force_n:
            raise ValueError("segment: release_force_n must be below contact_force_n (hysteresis)")
        if self.debounce_steps < 1 or self.filter_window_s < 0:
            raise ValueError("segment: need debounce_steps >= 1 and filter_window_s >= 0")


@dataclass(frozen=True)
class PhaseLabels:
    """The phase of each step, without the episode's streams: small enough to keep for every episode of a report."""

    times_ns: np.ndarray
    phases: list[str]

    def at(self, times_ns: np.ndarray) -> list[str]:
        """The phase in effect at each of ``times_ns``."""
        index = np.clip(np.searchsorted(self.times_ns, times_ns, side="right") - 1, 0, len(self.phases) - 1)
        return [self.phases[i] for i in index]

    def changes(self) -> list[tuple[int, str]]:
        """(first step's time, phase) of each phase in turn."""
        return [(int(t), p) for k, (t, p) in enumerate(zip(self.times_ns, self.phases, strict=True))
                if k == 0 or p != self.phases[k - 1]]


class UnsegmentableEpisode(ValueError):
    """The episode cannot be split into phases; ``str`` is the one-line reason."""


@dataclass
class Segmentation:
    steps: SynchronizedSteps
    phases: list[str]
    contact_ns: int  # first step of each phase
    release_ns: int | None
    mated_ns: int | None
    facts: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)  # labels that are likely wrong, and why

    @property
    def times_ns(self) -> np.ndarray:
        return self.steps.times_ns

    @property
    def labels(self) -> PhaseLabels:
        return PhaseLabels(self.steps.times_ns, list(self.phases))

    def first_step(self, phase: str) -> int:
        """Index of the first step in ``phase``, or the number of steps if the phase never starts."""
        return next((i for i, p in enumerate(self.phases) if p == phase), len(self.phases))


def step_force_z(episode: Episode, times_ns: np.ndarray, window_s: float) -> np.ndarray:
    """Median Fz over the ``window_s`` before each step, and over at least three samples once the
    filter is on (a median of two is no filter); ``window_s = 0`` takes the latest sample."""
    wrench = episode.series["wrench"]
    stamps, fz = wrench.stamps_ns, wrench.values[:, 2]
    hi = np.searchsorted(stamps, times_ns, side="right")
    lo = np.searchsorted(stamps, times_ns - int(window_s * 1e9), side="right")
    lo = np.maximum(np.minimum(lo, hi - (3 if window_s > 0 else 1)), 0)
    return np.array([np.median(fz[a:max(b, a + 1)]) for a, b in zip(lo, hi, strict=True)])


def segment_episode(episode: Episode, rate_hz: float, cfg: SegmentConfig = SegmentConfig(),
                    outcome: str | None = None) -> Segmentation:
    """The phase of each step at ``rate_hz``. ``outcome`` labels the terminal step; None takes the episode
    metadata's (``cdp_data.metrics.judge_outcome`` gives the outcome every tool agrees on)."""
    steps = episode.synchronized(rate_hz)
    times = steps.times_ns
    fz = step_force_z(episode, times, cfg.filter_window_s)
    mated_z = cfg.mated_tcp_z_m if cfg.mated_tcp_z_m is not None else episode.metadata.get("mated_tcp_z_m")
    tcp_z = steps.values("tcp_pose")[:, 2]
    phases, held = [], 0
    phase = "approach"
    for k in range(len(times)):
        switch = ((phase == "approach" and fz[k] > cfg.contact_force_n)
                  or (phase == "alignment" and fz[k] < cfg.release_force_n)
                  or (phase == "insertion" and mated_z is not None
                      and is_mated(tcp_z[k], mated_z, cfg.mated_margin_m)))
        held = held + 1 if switch else 0
        if held >= cfg.debounce_steps:
            phase = {"approach": "alignment", "alignment": "insertion", "insertion": "success"}[phase]
            held = 0
        phases.append(phase)
    if "alignment" not in phases:
        raise UnsegmentableEpisode(f"never touched the socket (Fz never exceeded z_th1 = {cfg.contact_force_n} N)"
                                   f"{_sign_hint(fz, cfg)}")
    warnings = []
    if "insertion" not in phases:
        after = fz[phases.index("alignment"):]
        warnings.append(f"alignment never ended: Fz never fell below z_th2 = {cfg.release_force_n} N after the "
                        f"contact (lowest {after.min():.2f} N); is z_th2 above this robot's insertion force?")
    outcome = outcome if outcome is not None else episode.metadata.get("outcome")
    if outcome in ("success", "failure"):
        phases[-1] = outcome

    def first_time(name: str) -> int | None:
        return next((int(t) for t, p in zip(times, phases, strict=True) if p == name), None)

    wrench = episode.series["wrench"]
    facts = {
        "connector": str(episode.metadata.get("connector", "unknown")),
        "outcome": str(outcome or "unknown"),
        "termination_reason": str(episode.metadata.get("termination_reason", "unknown")),
        "duration_s": float((times[-1] - times[0]) / 1e9),
        "fz_mean_n": float(np.mean(wrench.values[:, 2])),
        "fz_max_n": float(np.max(wrench.values[:, 2])),
    }
    return Segmentation(steps, phases, first_time("alignment"), first_time("insertion"), first_time("success"), facts,
                        warnings)


def _sign_hint(fz: np.ndarray, cfg: SegmentConfig) -> str:
    """What the filtered Fz did instead; a strongly negative one is a sensor whose z points the other way."""
    lo, hi = float(fz.min()), float(fz.max())
    spans = f"; its filtered Fz spans {lo:.2f} to {hi:.2f} N"
    if -lo > cfg.contact_force_n and -lo > 2 * max(hi, 0.0):
        return (f"{spans}, negative when pressing: map the sensor's axes onto the contract's, e.g. "
                "axes = [\"x\", \"-y\", \"-z\"] in the robot's [topics.wrench] table")
    return spans


@dataclass
class BoundaryCheck:
    """Segmented phase boundaries against the demonstrator's own phase log, in steps."""

    alignment_diff: int
    insertion_diff: int

    @property
    def agrees(self) -> bool:
        return abs(self.alignment_diff) <= 1 and abs(self.insertion_diff) <= 1


def check_against_demonstrator(episode: Episode, seg: Segmentation) -> BoundaryCheck | None:
    """None when the episode has no demonstrator phase log (a policy rollout or a real bag)."""
    if "phase" not in episode.labels:
        return None
    labels = episode.labels["phase"]
    demo_steps = np.searchsorted(seg.times_ns, labels.stamps_ns)

    def first(phase: str) -> int:
        hits = [int(s) for s, v in zip(demo_steps, labels.values, strict=True) if v == phase]
        return hits[0] if hits else len(seg.times_ns)

    return BoundaryCheck(seg.first_step("alignment") - first("alignment"),
                         seg.first_step("insertion") - first("insertion"))
