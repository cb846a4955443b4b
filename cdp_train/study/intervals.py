"""The 95 % interval of a success rate pooled over training seeds: the one place the study's method is chosen.

One training seed: the Wilson interval of its episodes. Several: a Wilson interval of the pooled counts would
treat every episode as independent and ignore how much the rate moves from one training to the next, so the
interval is a two-stage percentile bootstrap instead: draw the training seeds with replacement, then each drawn
seed's episodes with replacement, and take the pooled rate's 2.5th and 97.5th percentiles. It is widened to
contain the pooled Wilson interval, which a bootstrap of all-successes (or no successes) collapses to a point.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cdp_data.report import wilson_interval

RESAMPLES = 10_000
METHOD = ("95 %: Wilson over the episodes of one training seed; over several, a percentile bootstrap of training "
          "seeds then episodes within each, widened to contain the pooled Wilson interval")


def success_interval(counts: Sequence[tuple[int, int]]) -> tuple[float, float]:
    """The 95 % interval of the success rate pooled over training seeds, from each seed's (successes, episodes);
    seeds without episodes are left out. The bootstrap draws from a fixed generator: the same counts give the same
    interval."""
    counts = [(successes, episodes) for successes, episodes in counts if episodes]
    pooled = wilson_interval(sum(s for s, _ in counts), sum(n for _, n in counts))
    if len(counts) < 2:
        return pooled
    successes, episodes = (np.array(column) for column in zip(*counts, strict=True))
    rng = np.random.default_rng(0)
    seeds = rng.integers(len(counts), size=(RESAMPLES, len(counts)))
    drawn = rng.binomial(episodes[seeds], successes[seeds] / episodes[seeds])  # each seed's episodes, redrawn
    low, high = np.percentile(drawn.sum(axis=1) / episodes[seeds].sum(axis=1), [2.5, 97.5])
    return min(float(low), pooled[0]), max(float(high), pooled[1])
