"""The simulated camera's frames: right size, seeded, robots and obstacles where the pinhole
model puts them, noise and motion blur as configured."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sim.camera import CameraGeometry, PinholeCamera
from sim.render import FrameRenderer, RenderStyle, marker_patch


def _top_quad(cam: PinholeCamera, x: float, y: float, th: float, half: float, z: float):
    c, s = np.cos(th), np.sin(th)
    local = np.array([[half, half], [half, -half], [-half, -half], [-half, half]])
    pts = local @ np.array([[c, -s], [s, c]]).T + (x, y)
    uv, _ = cam.project_3d(np.column_stack([pts, np.full(4, z)]))
    return uv


@pytest.mark.parametrize("size", [(320, 240), (1280, 720), (1920, 1080)])
def test_frame_size_and_type(size: tuple[int, int]) -> None:
    w, h = size
    r = FrameRenderer(CameraGeometry(width=w, height=h, focal_px=900.0 * w / 1280), seed=1)
    img = r.render([0.0, 0.3], [0.0, 0.2], [0.0, 1.0], [1, 2], [(w / 4, h / 4, 10.0)])
    assert img.shape == (h, w, 3)
    assert img.dtype == np.uint8


def test_seeded_and_noisy() -> None:
    g = CameraGeometry()
    a = FrameRenderer(g, seed=7).render([0.0], [0.0], [0.5], [3])
    b = FrameRenderer(g, seed=7).render([0.0], [0.0], [0.5], [3])
    assert np.array_equal(a, b)  # same seed, same frame
    r = FrameRenderer(g, seed=7, noise_std=3.0)
    f1 = r.render([], [], [], []).astype(float)
    f2 = r.render([], [], [], []).astype(float)
    d = (f1 - f2)[100:600, 100:1100]
    # Two independent noise draws: the difference has std sqrt(2) * sigma.
    assert 3.0 * np.sqrt(2) * 0.85 < d.std() < 3.0 * np.sqrt(2) * 1.15
    assert abs(d.mean()) < 0.2


def test_marker_drawn_on_the_projected_top_face() -> None:
    g = CameraGeometry(yaw_deg=20.0)
    r = FrameRenderer(g, seed=2, noise_std=0.0)
    cam = PinholeCamera(g)
    st = r.style
    empty = r.render([], [], [], []).astype(int)
    img = r.render([0.4], [-0.3], [0.8], [5]).astype(int)
    changed = np.abs(img - empty).sum(axis=2) > 30
    quad = _top_quad(cam, 0.4, -0.3, 0.8, st.marker_side_m / 2, st.marker_height_m)
    mask = np.zeros(changed.shape, np.uint8)
    cv2.fillConvexPoly(mask, np.round(quad).astype(np.int32), 1)
    inner = cv2.erode(mask, np.ones((3, 3), np.uint8)) > 0
    # Inside the projected marker (black and white cells on a grey floor) most pixels
    # changed; far from the robot nothing did.
    assert changed[inner].mean() > 0.6
    ys, xs = np.nonzero(changed)
    centre = quad.mean(axis=0)
    assert np.all(np.hypot(xs - centre[0], ys - centre[1]) < 40)


def test_marker_patch_is_the_aruco_marker() -> None:
    st = RenderStyle()
    patch = marker_patch(7, st)
    d = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    _, ids, _ = d.detectMarkers(cv2.cvtColor(patch[..., :3], cv2.COLOR_BGR2GRAY))
    assert ids is not None and ids.ravel().tolist() == [7]


def test_colour_bars_front_red_back_blue() -> None:
    g = CameraGeometry()
    r = FrameRenderer(g, "colorbars", seed=3, noise_std=0.0)
    cam = PinholeCamera(g, plane_z=r.style.marker_height_m)
    img = r.render([0.0], [0.0], [np.pi / 2], [0])
    s = r.style.marker_side_m
    (fu, fv), (bu, bv) = cam.project(np.array([[0.0, s / 3], [0.0, -s / 3]]))
    front = img[round(fv), round(fu)].astype(int)
    back = img[round(bv), round(bu)].astype(int)
    assert front[2] > front[0] + 80 and front[2] > front[1] + 80  # red
    assert back[0] > back[2] + 80  # blue


def test_obstacle_disc_colour_and_place() -> None:
    r = FrameRenderer(CameraGeometry(), seed=4, noise_std=0.0)
    img = r.render([], [], [], [], [(400.5, 300.25, 20.0)])
    px = img[300, 400].astype(float)
    expect = np.array(r.style.obstacle_bgr, float)
    ratio = px / expect  # the lighting gain, same for every channel
    assert np.ptp(ratio) < 0.05 and 0.5 < ratio.mean() < 1.25
    assert not np.array_equal(img[300, 440], img[300, 400])  # outside the disc: floor


def test_motion_blur_smears_a_moving_robot() -> None:
    g = CameraGeometry()
    sharp = FrameRenderer(g, seed=5, noise_std=0.0)
    blurred = FrameRenderer(g, seed=5, noise_std=0.0, exposure_s=0.03)
    frames = {}
    for name, r in (("sharp", sharp), ("blurred", blurred)):
        r.render([0.0], [0.0], [0.0], [1], t=0.0)
        frames[name] = r.render([0.05], [0.0], [0.0], [1], t=1 / 30)  # 1.5 m/s
    u, v = PinholeCamera(g, plane_z=0.05).project(np.array([[0.05, 0.0]]))[0]
    box = (slice(int(v) - 20, int(v) + 20), slice(int(u) - 30, int(u) + 30))

    def edges(img: np.ndarray) -> float:
        gray = cv2.cvtColor(img[box], cv2.COLOR_BGR2GRAY).astype(np.float32)
        return float(np.abs(cv2.Sobel(gray, cv2.CV_32F, 1, 0)).sum())

    assert edges(frames["blurred"]) < 0.8 * edges(frames["sharp"])
    assert np.array_equal(frames["sharp"][:50], frames["blurred"][:50])  # only the robot


def test_bad_input_names_the_field() -> None:
    r = FrameRenderer(CameraGeometry(width=320, height=240, focal_px=225.0), seed=1)
    with pytest.raises(ValueError, match="marker_ids"):
        r.render([0.0, 1.0], [0.0], [0.0], [1])
    with pytest.raises(ValueError, match="finite"):
        r.render([float("nan")], [0.0], [0.0], [1])
    with pytest.raises(ValueError, match="style"):
        RenderStyle(style="qr")
    with pytest.raises(ValueError, match="marker_side_m"):
        RenderStyle(marker_side_m=0.2)


def test_nearer_robot_drawn_over_the_farther_one() -> None:
    """Robots are drawn far first: where two overlap, the nearer one's top face shows
    exactly as it does alone, and the farther one is hidden there."""
    g = CameraGeometry()
    r = FrameRenderer(g, seed=6, noise_std=0.0)
    cam = PinholeCamera(g)
    near, far = (0.0, 0.0, 0.3), (0.02, 0.07, -0.4)  # +y is away from the camera
    alone = r.render([near[0]], [near[1]], [near[2]], [1])
    for xs, ys, ths, ids in (
        ([near[0], far[0]], [near[1], far[1]], [near[2], far[2]], [1, 2]),
        ([far[0], near[0]], [far[1], near[1]], [far[2], near[2]], [2, 1]),  # any order given
    ):
        both = r.render(xs, ys, ths, ids)
        quad = _top_quad(cam, *near, r.style.body_size_m / 2, r.style.marker_height_m)
        mask = np.zeros(both.shape[:2], np.uint8)
        cv2.fillConvexPoly(mask, np.round(quad).astype(np.int32), 1)
        inner = cv2.erode(mask, np.ones((5, 5), np.uint8)) > 0
        assert inner.sum() > 200
        assert np.array_equal(both[inner], alone[inner])
        assert not np.array_equal(both, alone)  # the far robot is in the picture


def test_obstacle_disc_is_the_same_every_frame_and_checked_every_time() -> None:
    r = FrameRenderer(CameraGeometry(), seed=4, noise_std=0.0)
    disc = [(400.5, 300.25, 20.0)]
    first = r.render([], [], [], [], disc)
    assert np.array_equal(r.render([], [], [], [], disc), first)
    assert np.array_equal(r.render([], [], [], []), r.floor)  # nothing left behind
    with pytest.raises(ValueError, match="obstacles_px"):
        r.render([], [], [], [], [(float("nan"), 300.0, 20.0)])
    with pytest.raises(ValueError, match="obstacles_px"):
        r.render([], [], [], [], [(400.0, 300.0, -1.0)])
