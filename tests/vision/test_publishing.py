"""What ``VisionStep.observe`` publishes of its filters: the compiled ``_published`` is the
numpy form it replaced, to the bit."""

from __future__ import annotations

import math

import numpy as np

from vision.estimation import PoseEstimator
from vision.pipeline import _BY_PYTHON, _published, _published_shape


def _round2(x: np.ndarray) -> np.ndarray:
    """The oracle's ``round(v, 2)``: ``rint(100 v) / 100`` except near halves and for huge
    values, where Python rounds."""
    y = x * 100.0
    out = np.rint(y) / 100.0
    frac = np.abs(y - np.trunc(y))
    odd = ~((np.abs(frac - 0.5) > 1e-6) & (np.abs(y) < 1e9))
    flat, src = out.reshape(-1), x.reshape(-1)
    for i in np.flatnonzero(odd).tolist():
        v = float(src[i])
        flat[i] = round(v, 2) if math.isfinite(v) else v
    return out


def _numpy_shapes(shape: np.ndarray) -> list:
    """The oracle: the vectorised numpy form of the published shapes."""
    finite = np.isfinite(shape)
    known = finite.all(axis=1)
    out = np.where(finite, shape, 0.0)
    out[:, ::2] = np.maximum(out[:, ::2], 0.0)
    out = _round2(out)
    sxy, bound = out[:, 1], np.sqrt(out[:, 0] * out[:, 2])
    sxy = np.where(-bound > sxy, -bound, sxy)
    out[:, 1] = np.where(bound < sxy, bound, sxy)
    return [tuple(r) if ok else None for r, ok in zip(out.tolist(), known.tolist(), strict=True)]


def _shapes(shape: np.ndarray) -> list:
    """``observe``'s use of the kernel: its rounding, ``_published_shape`` where it defers."""
    n = len(shape)
    no = np.zeros(n, bool)
    cols, _ = _published(np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n), np.zeros(n),
                         np.zeros(n), shape, no, no, no, np.zeros(n), np.zeros(n), 0.5)  # fmt: skip
    out = []
    for i, (sxx, sxy, syy, state) in enumerate(cols[9:13].T.tolist()):
        if state == _BY_PYTHON:
            out.append(_published_shape(*shape[i].tolist()))
        else:
            out.append((sxx, sxy, syy) if np.isfinite(shape[i]).all() else None)
    return out


def _same(a: list, b: list) -> bool:
    """Equal to the bit, signs of zeros included."""
    return [None if r is None else [float(v).hex() for v in r] for r in a] == [
        None if r is None else [float(v).hex() for v in r] for r in b
    ]


def test_published_shapes_are_the_numpy_form() -> None:
    rng = np.random.default_rng(7)
    shape = rng.normal(0, 300, (4000, 3))
    shape[:, 1] *= 2.0  # some beyond sqrt(sxx syy): clamped
    shape[::7] = np.round(shape[::7], 3) + 0.005  # near ties, where the exact value decides
    shape[::11, 0] = -0.0
    shape[::13, 2] = 1e12  # huge: Python rounds
    shape[::17, 1] = np.nan  # unknown
    shape[::19, 0] = np.inf
    assert _same(_shapes(shape), _numpy_shapes(shape))


def test_publishing_quality_speed_size_and_lost_tracks() -> None:
    est = PoseEstimator(3)
    est.phi = np.array([0.3, -8.0, 3.0 * np.pi])
    est.initialised = np.array([True, True, False])
    est.t, est.t_seen = np.array([2.0, 2.0, np.nan]), np.array([1.9, 1.0, -np.inf])
    phi = est.phi_wrapped
    np.testing.assert_array_equal(phi, np.pi - np.mod(np.pi - est.phi, 2.0 * np.pi))
    np.testing.assert_array_equal(est.lost, [False, True, True])
    vel = np.array([[3.0, -1.0], [0.0, 2.0], [-1.0, -1.0]])
    size = np.array([-0.0, np.nan, 20.0])
    fresh, found = np.array([True, False, False]), np.array([True, True, False])
    cols, every = _published(np.ones((3, 2)), vel, est.phi, np.zeros(3), size,
                             np.ones((3, 3)), fresh, found, est.initialised, est.t, est.t_seen,
                             0.5)  # fmt: skip
    np.testing.assert_array_equal(cols[2], phi)
    v = vel[:, 0] * np.cos(phi) + vel[:, 1] * -np.sin(phi)
    np.testing.assert_array_equal(cols[3], v)
    assert [v.hex() for v in cols[5]] == [v.hex() for v in np.maximum(size, 0.0)]
    np.testing.assert_array_equal(cols[6], [1.0, 0.75, 0.5])
    np.testing.assert_array_equal(cols[7:9], vel.T)
    np.testing.assert_array_equal(cols[13], [0.0, 1.0, 1.0])
    assert every
