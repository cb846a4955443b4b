"""Segmentation thresholds suggested from an episode's force profile: a new robot's starting point.

The profile is Fz as the segmentation sees it (``step_force_z``: the median over its filter window)
every ``GRID_S``. Its noise floor is the spread over the first ``NOISE_SHARE`` of the episode (the
approach, before any contact); its plateaus are the levels above that floor where Fz dwells longest.
The earlier of the two longest plateaus is the alignment's press, the later the insertion's. z_th^2
(release) and z_th^1 (contact) split the gap between them in thirds, so the hysteresis is as wide as
the gap allows and each threshold stays a third of the gap from either level; z_th^1 is raised to the
noise floor where that is higher, so the approach's noise never reads as a contact. With one plateau,
the insertion's level is taken to be the noise's mean.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cdp_data.mcap_reader import Episode
from cdp_data.segment import step_force_z

GRID_S = 0.01
NOISE_SHARE = 0.1
NOISE_SIGMAS = 5.0  # a level this many standard deviations above the noise mean is contact, not noise
MIN_DWELL_SHARE = 0.05  # of the episode: shorter stays at one level are transients, not plateaus


@dataclass(frozen=True)
class Plateau:
    level_n: float
    start_s: float  # from the episode start
    end_s: float
    dwell_s: float


@dataclass(frozen=True)
class ForceProfile:
    noise_mean_n: float
    noise_std_n: float
    min_n: float
    max_n: float
    plateaus: list[Plateau] = field(default_factory=list)  # in time order
    contact_force_n: float | None = None  # the suggestion, None when the profile gives none
    release_force_n: float | None = None
    problem: str | None = None  # why there is no suggestion

    def lines(self) -> list[str]:
        """What ``cdp-inspect`` prints."""
        levels = ", ".join(f"{_n(p.level_n)} N ({p.start_s:.2f}–{p.end_s:.2f} s)" for p in self.plateaus) or "none"
        lines = [f"force profile (Fz filtered as the segmentation sees it): {_n(self.min_n)} to {_n(self.max_n)} N; "
                 f"noise floor {_n(self.noise_mean_n)} ± {_n(self.noise_std_n)} N over the first {NOISE_SHARE:.0%} of "
                 f"the episode; plateaus {levels}"]
        if self.problem:
            lines.append(f"no thresholds suggested: {self.problem}")
        else:
            lines.append(f"suggested [segmentation]: contact_force_n = {self.contact_force_n:g}, "
                         f"release_force_n = {self.release_force_n:g}")
        return lines


def _n(value: float) -> str:
    return f"{round(value, 2) + 0.0:.2f}"  # + 0.0: no "-0.00"


def force_profile(episode: Episode, filter_window_s: float) -> ForceProfile:
    """The episode's Fz profile, filtered over ``filter_window_s`` as the segmentation filters it."""
    times = np.arange(episode.start_ns, episode.end_ns + 1, int(GRID_S * 1e9), dtype=np.int64)
    fz = step_force_z(episode, times, filter_window_s)
    quiet = fz[:max(3, int(NOISE_SHARE * len(fz)))]
    mean, std = float(np.median(quiet)), float(1.4826 * np.median(np.abs(quiet - np.median(quiet))))
    profile = dict(noise_mean_n=mean, noise_std_n=std, min_n=float(fz.min()), max_n=float(fz.max()))
    floor = mean + NOISE_SIGMAS * std + 1e-6
    plateaus = _plateaus(fz[fz > floor], (times[fz > floor] - times[0]) / 1e9, max(std, 1e-3), len(fz))
    if not plateaus:
        sign = (f"; it falls to {fz.min():.2f} N: negative when pressing? map the sensor's axes onto the contract's "
                "(axes in [topics.wrench])") if mean - fz.min() > 2 * (fz.max() - mean) else ""
        return ForceProfile(**profile, problem=f"Fz never dwells above its noise floor ({floor:.2f} N){sign}")
    press, *later = sorted(sorted(plateaus, key=lambda p: -p.dwell_s)[:2], key=lambda p: p.start_s)
    insertion = later[0].level_n if later and later[0].level_n < press.level_n else mean
    gap = press.level_n - insertion
    release, contact = round(insertion + gap / 3, 2), round(max(insertion + 2 * gap / 3, floor), 2)
    if not contact < press.level_n:
        return ForceProfile(**profile, plateaus=plateaus, problem=f"the press at {_n(press.level_n)} N does not "
                                                                  f"stand out of the noise floor ({_n(floor)} N)")
    return ForceProfile(**profile, plateaus=plateaus, contact_force_n=contact, release_force_n=release)


def _plateaus(fz: np.ndarray, t_s: np.ndarray, tolerance_n: float, samples: int) -> list[Plateau]:
    """Levels Fz dwells at: peaks of a histogram of the samples, bins a few noise deviations wide."""
    if len(fz) < 2:
        return []
    width = max(4 * tolerance_n, (fz.max() - fz.min()) / 50)
    counts, edges = np.histogram(fz, bins=max(1, int(np.ceil((fz.max() - fz.min()) / width))))
    padded = np.concatenate([[0], counts, [0]])
    found = []
    for i in np.flatnonzero((counts >= padded[:-2]) & (counts > padded[2:])):
        near = np.abs(fz - (edges[i] + edges[i + 1]) / 2) <= width
        if near.sum() < MIN_DWELL_SHARE * samples:
            continue
        found.append(Plateau(float(np.median(fz[near])), float(t_s[near].min()), float(t_s[near].max()),
                             float(near.sum() * GRID_S)))
    return sorted(found, key=lambda p: p.start_s)
