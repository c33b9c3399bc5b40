"""Online image-Jacobian estimation (3.14)–(3.17), made sign-safe.

The paper's ``J += alpha (v - v_w J)`` diverges when ``v_w < 0``; the normalised gradient
``J += alpha v_w (v - v_w J) / (eps + v_w²)`` converges for either sign. Updates happen only
while the robot is excited and the measurement is fresh, and the estimate is projected onto
the bounds of Property (b).
"""

from __future__ import annotations

import numpy as np


def update_jacobian(
    j: np.ndarray,
    measured: np.ndarray,
    model: np.ndarray,
    alpha: float | np.ndarray,
    eps: float | np.ndarray,
    excite: float | np.ndarray,
    bounds: tuple[float | np.ndarray, float | np.ndarray],
    mask: np.ndarray,
) -> np.ndarray:
    """One filter step for every robot; returns the new estimates (``j`` is not modified).

    ``measured``: image velocity (px/s or rad/s); ``model``: the observer's workplane
    velocity in command units; ``mask``: robots whose measurement may be used. The
    constants may be columns that broadcast over rows of ``j`` (several estimates in one
    call: the controller updates Ĵ_v and Ĵ_omega as the two rows of one array).
    """
    gate = mask & (np.abs(model) > excite) & np.isfinite(measured)
    step = alpha * model * (measured - model * j) / (eps + model * model)
    out = np.where(gate, j + step, j)
    return np.minimum(np.maximum(out, bounds[0]), bounds[1])  # np.clip, without its overhead
