"""Percentiles of a long run in bounded memory: counts in fixed bins.

Why: a realtime run's latencies are too many to keep (64 robots at 30 fps are 115 000 a
minute) and a window of the last few thousand reports only the last seconds. Counting them
in bins of ``step`` keeps every sample of the whole run in a fixed array, and a percentile
is then exact to one bin."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np


class Histogram:
    """Counts of values in ``[0, top)`` in bins of ``step``; larger values count in the last
    bin, negative and non-finite ones in the first (a clock step must not crash a report)."""

    def __init__(self, step: float = 0.1, top: float = 2000.0) -> None:
        self.step = float(step)
        self.counts = np.zeros(int(np.ceil(top / step)), np.int64)

    @property
    def total(self) -> int:
        return int(self.counts.sum())

    def add(self, values: Iterable[float]) -> None:
        v = np.fromiter(values, float)
        if not len(v):
            return
        bins = np.nan_to_num(v / self.step, nan=0.0, posinf=len(self.counts), neginf=0.0)
        bins = np.clip(bins, 0, len(self.counts) - 1).astype(np.int64)
        np.add.at(self.counts, bins, 1)

    def percentile(self, q: float) -> float | None:
        """The ``q``-th percentile (0-100), as the middle of its bin; None when empty."""
        total = self.total
        if total == 0:
            return None
        rank = max(1, int(np.ceil(q / 100.0 * total)))
        k = int(np.searchsorted(np.cumsum(self.counts), rank))
        return (k + 0.5) * self.step
