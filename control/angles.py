"""Angle helpers: wrapping and the image-plane rotation (y down, counter-clockwise as seen)."""

from __future__ import annotations

import numpy as np


def wrap(a: np.ndarray | float) -> np.ndarray:
    """Angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, float), 2.0 * np.pi)


def heading_vector(phi: np.ndarray) -> np.ndarray:
    """Image direction (N, 2) of a coherent heading: phi = atan2(-dy, dx)."""
    return np.stack([np.cos(phi), -np.sin(phi)], axis=-1)


def rotate_image(vec: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """Rotates image vectors (N, 2) by psi counter-clockwise as the picture is seen."""
    c, s = np.cos(psi), np.sin(psi)
    x, y = vec[..., 0], vec[..., 1]
    return np.stack([c * x + s * y, -s * x + c * y], axis=-1)
