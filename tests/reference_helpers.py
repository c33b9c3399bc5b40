"""Shared by the reference tests: where a finite difference of a reference can be taken."""

import numpy as np

FD_STEP_S = 1e-4  # the finite-difference step


def probe_times(ref, count: int, h: float = FD_STEP_S) -> list[float]:
    """``count`` times from 0.5 to 30 s, less those within two steps of the reference's end
    (a difference across the end would see the stop, not the derivative)."""
    ts = np.linspace(0.5, 30.0, count)
    return [float(t) for t in ts if ref.end_time is None or t <= ref.end_time - 2 * h]
