"""Model observer of the workplane velocities (2.2), driven by the commands actually sent.

With K_v = K_omega = 1 the observer's outputs are in command units; the unknown gains fold
into the estimated Jacobians (docs/ARCHITECTURE.md), so only the time constants must be identified.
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
        self._gains: tuple[tuple[float, float, float], tuple[float, float]] | None = None

    def advance(self, u_plus: np.ndarray, u_minus: np.ndarray, dt: float) -> None:
        """Advances by ``dt`` with the saturated common/differential commands held."""
        g_v, g_w = self.gains(dt)
        self.v_w += g_v * (u_plus - self.v_w)
        self.w_w += g_w * (u_minus - self.w_w)

    def gains(self, dt: float) -> tuple[float, float]:
        """The step's blend ``1 - exp(-dt / T)`` of each lag (``v_w`` and ``w_w``), kept for
        the next step with the same ``dt`` (a controller at a steady frame rate)."""
        key = (dt, self.t_v, self.t_w)
        if self._gains is None or self._gains[0] != key:
            self._gains = key, (1.0 - np.exp(-dt / self.t_v), 1.0 - np.exp(-dt / self.t_w))
        return self._gains[1]

    def reset(self, mask: np.ndarray) -> None:
        self.v_w[mask] = 0.0
        self.w_w[mask] = 0.0


class MatchedRate:
    """The model's velocity seen through the same alpha-beta filter as the measurement.

    The measured image rates come out of an alpha-beta filter, which attenuates what the
    model velocity still contains at high frequency (the controller's reaction to pose
    noise). Regressing filtered measurements on unfiltered model velocities biases the
    Jacobian low; feeding the integral of the model velocity through an identical filter
    gives a regressor with the same response, since the Jacobian maps one linearly onto
    the other.

    ``shape`` is N robots, or (R, N) for R rates at once, with ``alpha`` and ``beta`` then
    (R, 1) columns (the controller filters its linear and angular rates as two rows).
    """

    def __init__(
        self, shape: int | tuple[int, ...], alpha: float | np.ndarray, beta: float | np.ndarray
    ) -> None:
        self.alpha, self.beta = alpha, beta
        self.integral = np.zeros(shape)
        self.level = np.zeros(shape)
        self.rate = np.zeros(shape)
        self._last = np.zeros(shape)

    def update(self, model_velocity: np.ndarray, dt: float) -> np.ndarray:
        """Integrates the model velocity over ``dt`` (trapezoid) and filters it."""
        self.integral += 0.5 * (model_velocity + self._last) * dt
        self._last = model_velocity.copy()
        pred = self.level + self.rate * dt
        resid = self.integral - pred
        self.level = pred + self.alpha * resid
        self.rate = self.rate + (self.beta / dt) * resid
        return self.rate

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(integral, last, level, rate)``: the state :meth:`update` steps, for a caller
        that steps it in place with the same arithmetic (``kernels.jacobian_update``)."""
        return self.integral, self._last, self.level, self.rate

    def reset(self, mask: np.ndarray) -> None:
        for arr in (self.integral, self.level, self.rate, self._last):
            arr[..., mask] = 0.0
