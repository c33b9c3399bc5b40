"""Whole-run percentiles in bounded memory (common.histogram)."""

from __future__ import annotations

import numpy as np

from common.histogram import Histogram


def test_percentiles_match_numpy_to_one_bin_over_a_long_run():
    rng = np.random.default_rng(3)
    h = Histogram(step=0.1, top=2000.0)
    values = np.concatenate([rng.gamma(4.0, 3.0, 200_000), rng.uniform(40, 90, 2_000)])
    for chunk in np.array_split(values, 3000):  # a step's commands at a time
        h.add(chunk.tolist())
    assert h.total == len(values) and h.counts.nbytes == 20_000 * 8  # bounded, all kept
    for q in (50, 90, 99, 99.9):
        assert abs(h.percentile(q) - np.percentile(values, q)) <= 0.1, q


def test_odd_values_are_counted_at_the_ends_and_empty_is_none():
    h = Histogram(step=1.0, top=10.0)
    assert h.percentile(50) is None
    h.add([])
    h.add([float("nan"), -5.0, float("-inf"), 3.2, 50.0, float("inf")])
    assert h.total == 6
    assert h.counts[0] == 3 and h.counts[3] == 1 and h.counts[-1] == 2
    assert h.percentile(100) == 9.5 and h.percentile(1) == 0.5
