"""Model observer of the workplane velocities (2.2), driven by the commands actually sent.

With K_v = K_omega = 1 the observer's outputs are in command units; the unknown gains fold
into the estimated Jacobians (DESIGN.md §5), so only the time constants must be identified.
The first-order lag is discretised exactly for the command held over one period.
"""

from __future__ import annotations

import numpy as np


class VelocityObserver:
    def __init__(self, n: int, t_v: float, t_w: float) -> None:
        self.t_v = t_v
        self.t_w = t_w
        self.v_w = np.zeros(n)
        self.w_w = np.zeros(n)

    def advance(self, u_plus: np.ndarray, u_minus: np.ndarray, dt: float) -> None:
        """Advances by ``dt`` with the saturated common/differential commands held."""
        self.v_w += (1.0 - np.exp(-dt / self.t_v)) * (u_plus - self.v_w)
        self.w_w += (1.0 - np.exp(-dt / self.t_w)) * (u_minus - self.w_w)

    def reset(self, mask: np.ndarray) -> None:
        self.v_w[mask] = 0.0
        self.w_w[mask] = 0.0
