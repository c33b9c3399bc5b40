"""Angle helpers: wrapping and the image-plane rotation (y down, counter-clockwise as seen)."""

from __future__ import annotations

import numpy as np


def wrap(a: np.ndarray | float) -> np.ndarray:
    """Angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, float), 2.0 * np.pi)


def heading_vector(phi: np.ndarray) -> np.ndarray:
    """Image direction (N, 2) of a coherent heading: phi = atan2(-dy, dx)."""
    return _pair(np.cos(phi), -np.sin(phi))


def rotate_image(vec: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """Rotates image vectors (N, 2) by psi counter-clockwise as the picture is seen."""
    c, s = np.cos(psi), np.sin(psi)
    x, y = vec[..., 0], vec[..., 1]
    return _pair(c * x + s * y, -s * x + c * y)


def _pair(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``np.stack([x, y], axis=-1)`` for two arrays of one shape, without its overhead (the
    control step calls this every frame)."""
    out = np.empty((*np.shape(x), 2))
    out[..., 0] = x
    out[..., 1] = y
    return out
