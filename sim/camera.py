"""Pinhole camera above the floor: the unknown, uncalibrated view the controller lives in.

Workplane: floor z = 0, x/y in metres, heading counter-clockwise seen from above, z up.
The optical axis meets the floor at the origin; ``tilt`` is measured from the vertical,
``yaw`` turns the camera about the vertical axis, ``roll`` about its optical axis. Images use
the usual convention (origin top-left, y down) and headings are coherent (docs/ARCHITECTURE.md):
``phi = atan2(-dv, du)``, so every camera above the floor gives positive Jacobians unless the
picture itself is mirrored.

Pure numpy, vectorised over points; nothing here knows about time or I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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

    def local_jacobian(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel positions (N, 2) and the 2x2 derivative d(u, v)/d(x, y) at each floor point."""
        xy = np.asarray(xy, dtype=float)
        p = xy @ self.H[:, :2].T + self.H[:, 2]
        w = p[..., 2]
        uv = p[..., :2] / w[..., None]
        # d(u)/d(x) = (H[0,:2] - u * H[2,:2]) / w, etc.
        m = (self.H[None, :2, :2] - uv[..., :, None] * self.H[None, 2:3, :2]) / w[..., None, None]
        return uv, m

    # --- poses ----------------------------------------------------------------------------
    def project_pose(
        self, x: np.ndarray, y: np.ndarray, theta: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Floor poses -> image ``u, v, phi`` and the true Jacobians ``jv`` (px/m), ``jw``."""
        uv, m = self.local_jacobian(_pairs(x, y))
        return self._pose_at(uv, m, theta)

    def project_pose_and_shape(
        self, x: np.ndarray, y: np.ndarray, theta: np.ndarray, side_m: float
    ) -> tuple[np.ndarray, ...]:
        """``project_pose`` and ``marker_shape`` of the same floor poses (N,), sharing the
        projection's derivative: the ideal camera's whole measurement of one frame."""
        uv, m = self.local_jacobian(_pairs(x, y).reshape(-1, 2))
        return (*self._pose_at(uv, m, theta), _shape_at(m, theta, side_m))

    @staticmethod
    def _pose_at(
        uv: np.ndarray, m: np.ndarray, theta: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        c, s = np.cos(theta), np.sin(theta)
        d = m @ _pairs(c, s)[..., None]  # image direction of the heading
        dp = m @ _pairs(-s, c)[..., None]  # its derivative w.r.t. theta
        du, dv = d[..., 0, 0], d[..., 1, 0]
        dup, dvp = dp[..., 0, 0], dp[..., 1, 0]
        n2 = du * du + dv * dv
        phi = np.arctan2(-dv, du)
        jv = np.sqrt(n2)
        jw = (dv * dup - du * dvp) / n2
        return uv[..., 0], uv[..., 1], phi, jv, jw

    def marker_shape(
        self, x: np.ndarray, y: np.ndarray, theta: np.ndarray, side_m: float
    ) -> np.ndarray:
        """True apparent shapes (N, 3) ``sxx, sxy, syy`` (px², as ``Pose.shape``) of square
        markers ``side_m`` a side at floor poses (x, y, theta) on this camera's plane:
        S = J Jᵀ, J's columns the images of the marker's side vectors along and across the
        heading (the projection's derivative at the centre, as vision measures it)."""
        _, m = self.local_jacobian(_pairs(x, y).reshape(-1, 2))
        return _shape_at(m, theta, side_m)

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


def _shape_at(m: np.ndarray, theta: np.ndarray, side_m: float) -> np.ndarray:
    """``marker_shape`` from the projection's derivatives ``m`` (N, 2, 2) at the markers.
    J = side · m R(theta) (R the heading's rotation, orthonormal), so S = J Jᵀ = side² m mᵀ:
    a square's apparent shape does not depend on its heading, and no trigonometry is needed
    (``theta`` only fixes how many markers there are)."""
    m = m.reshape(-1, 2, 2)
    if len(m) != np.size(theta):
        raise ValueError("theta: one heading per marker")
    a, b, c, d = m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1]
    s2 = side_m * side_m
    out = np.empty((len(m), 3))  # filled column by column: np.stack costs more than the sums
    out[:, 0], out[:, 1], out[:, 2] = a * a + b * b, a * c + b * d, c * c + d * d
    out *= s2
    return out


def _pairs(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Points (..., 2) from coordinates ``x``, ``y`` (as ``np.stack([x, y], -1)``, cheaper)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.shape != y.shape:
        raise ValueError(f"x, y: shapes differ ({x.shape} vs {y.shape})")
    xy = np.empty((*x.shape, 2))
    xy[..., 0], xy[..., 1] = x, y
    return xy
