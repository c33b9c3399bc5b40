"""Wheel mixing and saturation with heading priority (docs/ARCHITECTURE.md).

``u_R = (u_+ + u_-)/2``, ``u_L = (u_+ - u_-)/2``. With ``|u_L|, |u_R| <= u_max`` the pair must
satisfy ``|u_+| + |u_-| <= 2 u_max``: the differential part is kept first (a robot that
points the wrong way should turn before it speeds up), the common part gets what is left.
"""

from __future__ import annotations

import numpy as np


def saturate(
    u_plus: np.ndarray, u_minus: np.ndarray, u_max: float
) -> tuple[np.ndarray, np.ndarray]:
    """Saturated (u_+, u_-); non-finite inputs become zero (never sent)."""
    u_plus = np.where(np.isfinite(u_plus), u_plus, 0.0)
    u_minus = np.where(np.isfinite(u_minus), u_minus, 0.0)
    lim = 2.0 * u_max
    u_minus = np.minimum(np.maximum(u_minus, -lim), lim)  # np.clip, without its overhead
    room = lim - np.abs(u_minus)
    return np.minimum(np.maximum(u_plus, -room), room), u_minus


def to_wheels(u_plus: np.ndarray, u_minus: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u_left, u_right) from common and differential commands."""
    return 0.5 * (u_plus - u_minus), 0.5 * (u_plus + u_minus)


def from_wheels(u_left: np.ndarray, u_right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u_+, u_-) from wheel commands, as (2.2) defines them."""
    return u_right + u_left, u_right - u_left
