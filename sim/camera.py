"""Pinhole camera above the floor: the unknown, uncalibrated view the controller lives in.

Workplane: floor z = 0, x/y in metres, heading counter-clockwise seen from above, z up.
The optical axis meets the floor at the origin; ``tilt`` is measured from the vertical,
``yaw`` turns the camera about the vertical axis, ``roll`` about its optical axis. Images use
the usual convention (origin top-left, y down) and headings are coherent (docs/ARCHITECTURE.md):
``phi = atan2(-dv, du)``, so every camera above the floor gives positive Jacobians unless the
picture itself is mirrored.

Vectorised over points (the poses in one compiled loop: a fleet's few rows each frame);
nothing here knows about time or I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass(frozen=True, slots=True)
class CameraGeometry:
    """Intrinsics and pose of the simulated camera (the controller never sees these)."""

    width: int = 1280
    height: int = 720
    focal_px: float = 900.0
    tilt_deg: float = 45.0
    yaw_deg: float = 0.0
    roll_deg: float = 0.0
    height_m: float = 2.5
    mirrored: bool = False

    def __post_init__(self) -> None:
        if not 0.0 <= self.tilt_deg < 80.0:
            raise ValueError("tilt_deg must be in [0, 80): the camera must look down at the floor")
        if self.height_m <= 0.0 or self.focal_px <= 0.0:
            raise ValueError("height_m and focal_px must be positive")
        if self.width <= 0 or self.height <= 0:
            raise ValueError("width and height must be positive")


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


class PinholeCamera:
    """Projects floor poses to image poses; also the ground truth for metrics and rendering."""

    def __init__(self, geometry: CameraGeometry, plane_z: float = 0.0) -> None:
        """``plane_z``: height (m) of the horizontal plane the 2-D methods work on (a marker on
        top of a robot sits above the floor; its image is what vision measures)."""
        self.geometry = g = geometry
        self.plane_z = plane_z
        tilt, yaw, roll = np.radians([g.tilt_deg, g.yaw_deg, g.roll_deg])
        # Camera axes (columns) in world coordinates: straight down first, then tilt towards
        # +y, yaw about the vertical, roll about the optical axis.
        looking_down = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]).T
        cam_to_world = _rot_z(yaw) @ _rot_x(tilt) @ looking_down @ _rot_z(roll)
        self.R = cam_to_world.T  # world -> camera
        optical_axis = cam_to_world[:, 2]
        self.center = -optical_axis * (g.height_m / np.cos(tilt))  # optical centre, world
        self.t = -self.R @ self.center
        self.K = np.array(
            [[g.focal_px, 0.0, g.width / 2.0], [0.0, g.focal_px, g.height / 2.0], [0.0, 0.0, 1.0]]
        )
        if g.mirrored:  # a flipped feed: u -> width - u
            self.K = np.array([[-1.0, 0.0, g.width], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ self.K
        # Homography of the plane z = plane_z: (x, y, 1) -> image (u, v, w).
        self.H = self.K @ np.column_stack(
            [self.R[:, 0], self.R[:, 1], self.R[:, 2] * plane_z + self.t]
        )
        self.H_inv = np.linalg.inv(self.H)
        warm_up()  # the projection's machine code loaded now, not in the first frame

    # --- points ---------------------------------------------------------------------------
    def project(self, xy: np.ndarray) -> np.ndarray:
        """Floor points (N, 2) in metres -> pixels (N, 2)."""
        xy = np.asarray(xy, dtype=float)
        p = xy @ self.H[:, :2].T + self.H[:, 2]
        return p[..., :2] / p[..., 2:3]

    def back_project(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) -> floor points (N, 2) in metres (the ray meets z = 0)."""
        uv = np.asarray(uv, dtype=float)
        p = uv @ self.H_inv[:, :2].T + self.H_inv[:, 2]
        return p[..., :2] / p[..., 2:3]

    def project_3d(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixels (N, 2) and depth along the optical axis (N,)."""
        pc = np.asarray(pts, dtype=float) @ self.R.T + self.t
        uvw = pc @ self.K.T
        return uvw[..., :2] / uvw[..., 2:3], pc[..., 2]

    # --- poses ----------------------------------------------------------------------------
    def project_pose(
        self, x: np.ndarray, y: np.ndarray, theta: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Floor poses -> image ``u, v, phi`` and the true Jacobians ``jv`` (px/m), ``jw``."""
        rows, shape = self._pose_rows(x, y, theta, 0.0)
        return tuple(r.reshape(shape) for r in rows[:5])

    def project_pose_and_shape(
        self, x: np.ndarray, y: np.ndarray, theta: np.ndarray, side_m: float
    ) -> tuple[np.ndarray, ...]:
        """``project_pose`` and ``marker_shape`` of the same floor poses (N,), sharing the
        projection's derivative: the ideal camera's whole measurement of one frame."""
        rows, _ = self._pose_rows(x, y, theta, side_m)
        return rows[0], rows[1], rows[2], rows[3], rows[4], rows[6:].T

    def marker_shape(
        self, x: np.ndarray, y: np.ndarray, theta: np.ndarray, side_m: float
    ) -> np.ndarray:
        """True apparent shapes (N, 3) ``sxx, sxy, syy`` (px², as ``Pose.shape``) of square
        markers ``side_m`` a side at floor poses (x, y, theta) on this camera's plane:
        S = J Jᵀ, J's columns the images of the marker's side vectors along and across the
        heading (the projection's derivative at the centre, as vision measures it)."""
        return self._pose_rows(x, y, theta, side_m)[0][6:].T

    def _pose_rows(
        self, x: np.ndarray, y: np.ndarray, theta: np.ndarray, side_m: float
    ) -> tuple[np.ndarray, tuple[int, ...]]:
        """``_project_poses``'s rows of the poses (flattened) and their shape; the heading's
        image angle by numpy's arctan2 (the compiled one differs from it in the last bits)."""
        x, y, theta = np.asarray(x, float), np.asarray(y, float), np.asarray(theta, float)
        if x.shape != y.shape:
            raise ValueError(f"x, y: shapes differ ({x.shape} vs {y.shape})")
        if theta.size != x.size:
            raise ValueError("theta: one heading per pose")
        # flattened C-contiguous (ravel: a view when they are): the kernel's one layout
        rows = _project_poses(self.H, x.ravel(), y.ravel(), theta.ravel(), side_m * side_m)
        np.arctan2(rows[2], rows[5], out=rows[2])
        return rows, x.shape

    def floor_pose(self, u: float, v: float, phi: float) -> tuple[float, float, float]:
        """Back-projects an image pose onto the floor (for ``image_pose`` in scenarios)."""
        xy = self.back_project(np.array([[u, v]]))[0]
        # Heading: the floor direction whose image direction is phi (search on a fine grid,
        # then refine; the map is monotonic for a camera above the floor).
        thetas = np.linspace(-np.pi, np.pi, 721)
        _, _, phis, _, _ = self.project_pose(
            np.full_like(thetas, xy[0]), np.full_like(thetas, xy[1]), thetas
        )
        err = np.angle(np.exp(1j * (phis - phi)))
        theta = float(thetas[np.argmin(np.abs(err))])
        for _ in range(4):  # Newton on the coherent angle map
            _, _, p, _, jw = self.project_pose(
                np.array([xy[0]]), np.array([xy[1]]), np.array([theta])
            )
            theta -= float(np.angle(np.exp(1j * (p[0] - phi))) / jw[0])
        return float(xy[0]), float(xy[1]), theta

    def in_view(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        uv = np.asarray(uv, float)
        g = self.geometry
        return (
            (uv[..., 0] >= margin)
            & (uv[..., 0] <= g.width - margin)
            & (uv[..., 1] >= margin)
            & (uv[..., 1] <= g.height - margin)
        )


@njit(cache=True)
def _project_poses(H, x, y, theta, side2):
    """Rows (9, N) of the floor poses on the plane of homography ``H``: ``u, v``, ``-dv``
    (the caller turns it into phi = atan2(-dv, du)), ``jv, jw``, ``du``, and the marker
    shape ``sxx, sxy, syy`` (side² m mᵀ, m = d(u, v)/d(x, y)), with (du, dv) = m (cos θ,
    sin θ) the heading's image direction. One loop for what took thirty numpy calls on a
    fleet's few rows (numpy's matrix products may fuse a multiply-add where this does not:
    the values agree to the last bit or two)."""
    n = x.shape[0]
    out = np.empty((9, n))
    for i in range(n):
        xi, yi = x[i], y[i]  # (x, y) @ H[:, :2].T + H[:, 2]
        p0 = xi * H[0, 0] + yi * H[0, 1] + H[0, 2]
        p1 = xi * H[1, 0] + yi * H[1, 1] + H[1, 2]
        w = xi * H[2, 0] + yi * H[2, 1] + H[2, 2]
        u, v = p0 / w, p1 / w
        # d(u, v)/d(x, y) = (H[:2, :2] - (u, v) H[2, :2]) / w
        m00, m01 = (H[0, 0] - u * H[2, 0]) / w, (H[0, 1] - u * H[2, 1]) / w
        m10, m11 = (H[1, 0] - v * H[2, 0]) / w, (H[1, 1] - v * H[2, 1]) / w
        c, s = math.cos(theta[i]), math.sin(theta[i])
        du, dv = m00 * c + m01 * s, m10 * c + m11 * s
        dup, dvp = m00 * -s + m01 * c, m10 * -s + m11 * c
        n2 = du * du + dv * dv
        out[0, i], out[1, i], out[2, i], out[5, i] = u, v, -dv, du
        out[3, i] = math.sqrt(n2)
        out[4, i] = (dv * dup - du * dvp) / n2
        out[6, i] = (m00 * m00 + m01 * m01) * side2
        out[7, i] = (m00 * m10 + m01 * m11) * side2
        out[8, i] = (m10 * m10 + m11 * m11) * side2
    return out


@njit(cache=True)
def ideal_sightings(u, v, phi, jv, shape, draw, drop_rate, pos_noise, phi_noise, width,
                    height, k_v, side):  # fmt: skip
    """The ideal camera's frame from the true image poses ``u, v, phi`` (N,), Jacobians
    ``jv`` and shapes (N, 3): a marker is seen where its ``draw`` (uniform) is at least
    ``drop_rate`` and its centre is in view (``PinholeCamera.in_view`` of a ``width`` x
    ``height`` image); then its position plus ``pos_noise`` (N, 2) and its shape, NaN
    unseen; every heading plus ``phi_noise``, every size ``jv / k_v * side``. Returns
    ``seen, true_pos`` (N, 2), ``pos, phi, size, shape``. One loop for the runner's fifteen
    numpy calls a frame, the same arithmetic."""
    n = u.shape[0]
    seen, true_pos, pos = np.empty(n, np.bool_), np.empty((n, 2)), np.empty((n, 2))
    phi_out, size, shape_out = np.empty(n), np.empty(n), np.empty((n, 3))
    for i in range(n):
        ui, vi = u[i], v[i]
        ok = draw[i] >= drop_rate and 0.0 <= ui <= width and 0.0 <= vi <= height
        seen[i] = ok
        true_pos[i, 0], true_pos[i, 1] = ui, vi
        pos[i, 0] = ui + pos_noise[i, 0] if ok else math.nan
        pos[i, 1] = vi + pos_noise[i, 1] if ok else math.nan
        phi_out[i] = phi[i] + phi_noise[i]
        size[i] = jv[i] / k_v * side
        for c in range(3):
            shape_out[i, c] = shape[i, c] if ok else math.nan
    return seen, true_pos, pos, phi_out, size, shape_out


_warm = False


def warm_up() -> None:
    """Loads (the first time on a machine: compiles) the projection and the ideal camera's
    kernels, once per process."""
    global _warm
    if not _warm:
        one = np.zeros(1)
        rows = _project_poses(np.eye(3), one, one, one, 1.0)
        ideal_sightings(rows[0], rows[1], rows[2], rows[3], rows[6:].T, one, 0.0,
                        np.zeros((1, 2)), one, 1.0, 1.0, 1.0, 1.0)  # fmt: skip
        _warm = True
