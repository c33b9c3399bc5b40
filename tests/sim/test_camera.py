"""Pinhole camera: coherent angles give positive Jacobians for every camera above the floor."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.camera import CameraGeometry, PinholeCamera, ideal_sightings


@settings(max_examples=60, deadline=None)
@given(
    tilt=st.floats(0, 60), yaw=st.floats(-180, 180), roll=st.floats(-10, 10),
    height=st.floats(1.5, 4.0), theta=st.floats(-np.pi, np.pi),
)  # fmt: skip
def test_jacobians_positive_and_match_numeric(tilt, yaw, roll, height, theta):
    cam = PinholeCamera(CameraGeometry(tilt_deg=tilt, yaw_deg=yaw, roll_deg=roll, height_m=height))
    x, y = np.array([0.2]), np.array([-0.1])
    u, v, phi, jv, jw = cam.project_pose(x, y, np.array([theta]))
    assert jv[0] > 0 and jw[0] > 0
    eps = 1e-6
    _, _, phi2, _, _ = cam.project_pose(x, y, np.array([theta + eps]))
    assert np.angle(np.exp(1j * (phi2 - phi)))[0] / eps == pytest.approx(jw[0], rel=1e-3)
    # moving along the heading moves the image point by jv per metre, along phi
    u2, v2, *_ = cam.project_pose(x + eps * np.cos(theta), y + eps * np.sin(theta), np.array([theta]))
    d = np.array([u2[0] - u[0], v2[0] - v[0]]) / eps
    assert np.hypot(*d) == pytest.approx(jv[0], rel=1e-3)
    assert np.angle(np.exp(1j * (np.arctan2(-d[1], d[0]) - phi[0]))) == pytest.approx(0.0, abs=1e-3)


def test_optical_axis_meets_floor_origin_at_image_centre_and_back_projection_inverts():
    cam = PinholeCamera(CameraGeometry(tilt_deg=45, yaw_deg=30, roll_deg=5))
    np.testing.assert_allclose(cam.project(np.zeros((1, 2))), [[640, 360]], atol=1e-9)
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, (20, 2))
    np.testing.assert_allclose(cam.back_project(cam.project(pts)), pts, atol=1e-9)
    x, y, th = cam.floor_pose(700.0, 300.0, 2.0)
    u, v, phi, _, _ = cam.project_pose(np.array([x]), np.array([y]), np.array([th]))
    np.testing.assert_allclose([u[0], v[0], phi[0]], [700, 300, 2.0], atol=1e-6)


def test_mirrored_feed_flips_the_angular_jacobian():
    cam = PinholeCamera(CameraGeometry(tilt_deg=30, mirrored=True))
    *_, jv, jw = cam.project_pose(np.array([0.0]), np.array([0.0]), np.array([0.5]))
    assert jv[0] > 0 and jw[0] < 0


def test_marker_plane_is_seen_displaced_from_the_floor():
    g = CameraGeometry(tilt_deg=45)
    floor, top = PinholeCamera(g), PinholeCamera(g, plane_z=0.05)
    pt = np.array([[0.3, 0.2]])
    uv, _ = floor.project_3d(np.array([[0.3, 0.2, 0.05]]))
    np.testing.assert_allclose(top.project(pt), uv)
    assert np.linalg.norm(top.project(pt) - floor.project(pt)) > 1.0


def test_impossible_geometry_is_refused():
    with pytest.raises(ValueError, match="tilt_deg"):
        CameraGeometry(tilt_deg=85)


@settings(max_examples=40, deadline=None)
@given(
    tilt=st.floats(0, 60), yaw=st.floats(-180, 180), roll=st.floats(-10, 10),
    x=st.floats(-0.8, 0.8), y=st.floats(-0.6, 0.8), theta=st.floats(-np.pi, np.pi),
)  # fmt: skip
def test_marker_shape_is_what_the_projected_corners_show(tilt, yaw, roll, x, y, theta):
    """The ideal camera's shape is the derivative of the projected marker square at its
    centre: what vision's ``quad_poses`` measures on exact corners, whatever the heading."""
    from vision.aruco import quad_poses

    cam = PinholeCamera(CameraGeometry(tilt_deg=tilt, yaw_deg=yaw, roll_deg=roll), plane_z=0.05)
    side = 0.08
    c, s = np.cos(theta), np.sin(theta)
    # marker order: front-left, front-right, back-right, back-left (robot x forward, y left)
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * side / 2
    corners = cam.project(local @ np.array([[c, -s], [s, c]]).T + (x, y))
    shape = cam.marker_shape(np.array([x]), np.array([y]), np.array([theta]), side)
    np.testing.assert_allclose(shape, quad_poses(corners[None])[5], rtol=1e-6, atol=1e-6)
    turned = cam.marker_shape(np.array([x]), np.array([y]), np.array([theta + 1.0]), side)
    np.testing.assert_allclose(turned, shape, rtol=1e-9, atol=1e-9)  # J Jᵀ forgets the heading
    sxx, sxy, syy = shape[0]
    assert sxx > 0 and syy > 0 and sxy * sxy <= sxx * syy


def test_far_markers_of_a_tilted_view_look_wider_than_tall():
    cam = PinholeCamera(CameraGeometry(tilt_deg=45.0), plane_z=0.05)
    (u,), (v,), *_ = cam.project_pose(np.array([0.0]), np.array([2.0]), np.array([0.0]))
    ((sxx, sxy, syy),) = cam.marker_shape(np.array([0.0]), np.array([2.0]), np.array([0.0]), 0.08)
    assert u == pytest.approx(640.0) and v < 100.0
    assert np.sqrt(sxx / syy) > 1.9 and sxy == pytest.approx(0.0, abs=1e-9)
    ((sxx0, _, syy0),) = cam.marker_shape(np.zeros(1), np.zeros(1), np.zeros(1), 0.08)
    assert 1.3 < np.sqrt(sxx0 / syy0) < np.sqrt(sxx / syy)  # less so at the image centre


def _numpy_pose_and_shape(cam: PinholeCamera, x, y, theta, side_m):
    """The vectorised numpy form ``_project_poses`` replaced (the oracle): the homography's
    derivative m at each point, the heading's image direction m (cos, sin) and its
    derivative, the shape side² m mᵀ."""
    H = cam.H
    xy = np.stack([x, y], -1)
    p = xy @ H[:, :2].T + H[:, 2]
    w = p[..., 2]
    uv = p[..., :2] / w[..., None]
    m = (H[None, :2, :2] - uv[..., :, None] * H[None, 2:3, :2]) / w[..., None, None]
    c, s = np.cos(theta), np.sin(theta)
    d = m @ np.stack([c, s], -1)[..., None]
    dp = m @ np.stack([-s, c], -1)[..., None]
    du, dv, dup, dvp = d[:, 0, 0], d[:, 1, 0], dp[:, 0, 0], dp[:, 1, 0]
    n2 = du * du + dv * dv
    a, b, c_, d_ = m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1]
    shape = np.stack([a * a + b * b, a * c_ + b * d_, c_ * c_ + d_ * d_], -1) * side_m**2
    return uv[:, 0], uv[:, 1], np.arctan2(-dv, du), np.sqrt(n2), (dv * dup - du * dvp) / n2, shape


@pytest.mark.parametrize("n", [1, 2, 16])
@pytest.mark.parametrize("mirrored", [False, True])
def test_compiled_projection_is_the_numpy_form(n, mirrored):
    """One loop gives what thirty numpy calls gave (to the last bits: numpy's matrix products
    may or may not fuse multiply-adds, depending on the machine's BLAS)."""
    rng = np.random.default_rng(n)
    for _ in range(20):
        g = CameraGeometry(tilt_deg=rng.uniform(0, 60), yaw_deg=rng.uniform(-180, 180),
                           roll_deg=rng.uniform(-10, 10), mirrored=mirrored)  # fmt: skip
        cam = PinholeCamera(g, plane_z=0.05)
        x, y, th = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(-4, 4, n)
        got = cam.project_pose_and_shape(x, y, th, 0.08)
        want = _numpy_pose_and_shape(cam, x, y, th, 0.08)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-12)
        for a, b in zip(cam.project_pose(x, y, th), got[:5], strict=True):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(cam.marker_shape(x, y, th, 0.08), got[5])


def test_projection_keeps_the_shape_of_its_arguments():
    cam = PinholeCamera(CameraGeometry())
    x = np.zeros((2, 3))
    u, v, phi, jv, jw = cam.project_pose(x, x, x)
    assert u.shape == v.shape == phi.shape == jv.shape == jw.shape == (2, 3)
    with pytest.raises(ValueError, match="shapes differ"):
        cam.project_pose(np.zeros(2), np.zeros(3), np.zeros(2))


def test_ideal_sightings_are_the_numpy_form():
    """The ideal camera's kernel: what the runner's numpy calls made of the truth and the
    draws, to the bit."""
    rng = np.random.default_rng(9)
    cam = PinholeCamera(CameraGeometry(), plane_z=0.05)
    n = 40
    x, y, th = rng.uniform(-2.5, 2.5, n), rng.uniform(-1, 3, n), rng.uniform(-4, 4, n)
    u, v, phi, jv, _, shape = cam.project_pose_and_shape(x, y, th, 0.08)
    draw, pos_noise, phi_noise = rng.random(n), rng.normal(0, 0.5, (n, 2)), rng.normal(0, 0.02, n)
    got = ideal_sightings(u, v, phi, jv, shape, draw, 0.3, pos_noise, phi_noise, 1280.0, 720.0,
                          0.15, 0.08)  # fmt: skip
    true_pos = np.column_stack([u, v])
    seen = (draw >= 0.3) & cam.in_view(true_pos)
    want = (seen, true_pos, np.where(seen[:, None], true_pos + pos_noise, np.nan),
            phi + phi_noise, jv / 0.15 * 0.08, np.where(seen[:, None], shape, np.nan))  # fmt: skip
    assert 0 < seen.sum() < n
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
