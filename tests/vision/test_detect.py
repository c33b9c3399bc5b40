"""Detectors against the renderer's ground truth: 1280x720, camera tilted 45 degrees."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.camera import CameraGeometry, PinholeCamera
from sim.render import FrameRenderer
from vision.aruco import quad_pose, quad_poses
from vision.colorbars import detect_obstacles
from vision.detect import make_detector
from vision.detection import Detection

N = 16


def _scenes(geometry: CameraGeometry, frames: int, seed: int):
    """Jittered 4 x 4 grids of robots over the whole view, random headings."""
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.linspace(-1.6, 1.6, 4), np.linspace(-1.2, 1.5, 4))
    for _ in range(frames):
        x = gx.ravel() + rng.uniform(-0.3, 0.3, N)
        y = gy.ravel() + rng.uniform(-0.25, 0.25, N)
        th = rng.uniform(-np.pi, np.pi, N)
        ids = rng.choice(50, N, replace=False)
        yield x, y, th, ids


def _sizes(cam: PinholeCamera, x, y, th, side: float) -> np.ndarray:
    """Apparent marker side (sqrt of the projected area), px."""
    out = []
    for xi, yi, ti in zip(x, y, th, strict=True):
        c, s = math.cos(ti), math.sin(ti)
        local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * side / 2
        uv = cam.project(local @ np.array([[c, -s], [s, c]]).T + (xi, yi))
        xs, ys = uv[:, 0], uv[:, 1]
        out.append(math.sqrt(0.5 * abs(np.dot(xs, np.roll(ys, -1)) - np.dot(np.roll(xs, -1), ys))))
    return np.array(out)


def _errors(style: str, geometry: CameraGeometry, frames: int, windows: bool, seed: int = 11):
    """Position (px) and heading (deg) errors of every robot fully in view, and misses."""
    renderer = FrameRenderer(geometry, style, seed=seed)
    truth = PinholeCamera(geometry, plane_z=renderer.style.marker_height_m)
    det = make_detector(style)
    pos, head, missed, mirrored = [], [], 0, []
    for x, y, th, ids in _scenes(geometry, frames, seed):
        img = renderer.render(x, y, th, ids)
        u, v, phi, _, _ = truth.project_pose(x, y, th)
        if windows:  # as the tracker does: 0.9 x the apparent size + 4 px around the truth
            half = 0.9 * _sizes(truth, x, y, th, renderer.style.marker_side_m) + 4.0
            rois = [
                (u[i] - half[i], v[i] - half[i], u[i] + half[i], v[i] + half[i]) for i in range(N)
            ]
            found = det.detect(img, rois)
        else:
            found = det.detect(img)
        for i in range(N):
            if not truth.in_view(np.array([u[i], v[i]]), 25.0):
                continue
            if style == "aruco":
                match = [d for d in found if d.marker_id == ids[i]]
            else:
                match = [d for d in found if math.hypot(d.x - u[i], d.y - v[i]) < 8.0]
            if not match:
                missed += 1
                continue
            d = match[0]
            pos.append(math.hypot(d.x - u[i], d.y - v[i]))
            head.append(math.degrees(abs(math.remainder(d.phi - phi[i], math.tau))))
            mirrored.append(d.mirrored)
    return np.array(pos), np.array(head), missed, mirrored


@pytest.mark.parametrize("style", ["aruco", "colorbars"])
@pytest.mark.parametrize("windows", [False, True], ids=["full", "windows"])
def test_accuracy_against_ground_truth(style: str, windows: bool) -> None:
    pos, head, missed, mirrored = _errors(style, CameraGeometry(), frames=5, windows=windows)
    n = len(pos) + missed
    assert n >= 60
    assert missed <= 0.1 * n
    assert math.sqrt(np.mean(pos**2)) <= 0.3  # px RMS
    assert math.sqrt(np.mean(head**2)) <= 1.0  # deg RMS
    assert not any(mirrored)


def test_mirrored_view_is_detected_and_reported() -> None:
    g = CameraGeometry(mirrored=True, yaw_deg=15.0)
    renderer = FrameRenderer(g, "aruco", seed=5)
    truth = PinholeCamera(g, plane_z=renderer.style.marker_height_m)
    det = make_detector("aruco")  # mirror="auto"
    heads, hits = [], 0
    for x, y, th, ids in _scenes(g, 4, 5):
        img = renderer.render(x, y, th, ids)
        u, v, phi, _, _ = truth.project_pose(x, y, th)
        found = {d.marker_id: d for d in det.detect(img)}
        for i, mid in enumerate(ids):
            d = found.get(int(mid))
            if d is not None and math.hypot(d.x - u[i], d.y - v[i]) < 1.0:
                hits += 1
                assert d.mirrored
                heads.append(math.degrees(abs(math.remainder(d.phi - phi[i], math.tau))))
    assert det.flipped and det.settled
    assert hits >= 40
    assert math.sqrt(np.mean(np.square(heads))) <= 1.0
    # The unmirrored view is not reported as mirrored by a detector that learnt it was.
    straight = FrameRenderer(CameraGeometry(), "aruco", seed=5)
    x, y, th, ids = next(_scenes(CameraGeometry(), 1, 6))
    found = make_detector("aruco").detect(straight.render(x, y, th, ids))
    assert found and not any(d.mirrored for d in found)


def test_window_search_sees_only_its_window() -> None:
    g = CameraGeometry()
    r = FrameRenderer(g, "aruco", seed=3)
    truth = PinholeCamera(g, plane_z=r.style.marker_height_m)
    x, y, th = np.array([-0.5, 0.5]), np.array([0.0, 0.2]), np.array([0.3, 2.0])
    img = r.render(x, y, th, [4, 9])
    u, v, _, _, _ = truth.project_pose(x, y, th)
    det = make_detector("aruco")
    one = det.detect(img, (u[1] - 20, v[1] - 20, u[1] + 20, v[1] + 20))
    assert [d.marker_id for d in one] == [9]
    assert math.hypot(one[0].x - u[1], one[0].y - v[1]) < 0.5
    assert det.detect(img, (10, 10, 60, 60)) == []  # floor only
    assert det.detect(img, (2000, 2000, 2040, 2040)) == []  # outside the frame


def test_apparent_size_is_the_projected_marker_side() -> None:
    g = CameraGeometry()
    r = FrameRenderer(g, "aruco", seed=4)
    cam = PinholeCamera(g)
    s, z = r.style.marker_side_m, r.style.marker_height_m
    img = r.render([0.2], [0.1], [0.7], [12])
    (d,) = make_detector("aruco").detect(img)
    c, sn = math.cos(0.7), math.sin(0.7)
    local = np.array([[s, s], [s, -s], [-s, -s], [-s, s]]) / 2 @ np.array([[c, -sn], [sn, c]]).T
    uv, _ = cam.project_3d(np.column_stack([local + np.array([0.2, 0.1]), np.full(4, z)]))
    xs, ys = uv[:, 0], uv[:, 1]
    area = 0.5 * abs(np.dot(xs, np.roll(ys, -1)) - np.dot(np.roll(xs, -1), ys))
    assert d.size == pytest.approx(math.sqrt(area), rel=0.03)
    assert d.corners is not None and d.corners.shape == (4, 2)
    assert 0.5 < d.quality <= 1.0
    # the shape: the true one of the marker on its plane, to a few percent
    ideal = PinholeCamera(g, plane_z=z).marker_shape([0.2], [0.1], [0.7], s)[0]
    assert d.shape is not None
    assert d.shape[0] == pytest.approx(ideal[0], rel=0.05)
    assert d.shape[2] == pytest.approx(ideal[2], rel=0.05)
    assert abs(d.shape[1] - ideal[1]) < 0.05 * math.sqrt(ideal[0] * ideal[2])


def _squashed(side: float, angle: float, squash: float, centre=(300.0, 200.0)) -> np.ndarray:
    """Corners (4, 2) of a square ``side`` px in marker order, turned by ``angle``, then
    shrunk ``squash`` times vertically (a far marker under a tilted view, to first order)."""
    c, s = math.cos(angle), math.sin(angle)
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * side / 2
    return local @ np.array([[c, -s], [s, c]]).T * (1.0, 1.0 / squash) + centre


def test_quad_shape_of_a_square_is_isotropic() -> None:
    for angle in (0.0, 0.4, 2.5):
        *_, size, mirrored, (sxx, sxy, syy) = quad_pose(_squashed(12.0, angle, 1.0))
        assert not mirrored and size == pytest.approx(12.0)
        assert math.sqrt(sxx) == pytest.approx(12.0) and math.sqrt(syy) == pytest.approx(12.0)
        assert sxy == pytest.approx(0.0, abs=1e-9)


def test_quad_shape_sees_foreshortening_whatever_the_heading() -> None:
    """A square squashed 3:1 vertically: 3 times as wide as tall along the axes, whichever
    way the marker is turned, while sqrt(area) is the one number between the two."""
    angles = np.linspace(-3.0, 3.0, 7)
    quads = np.stack([_squashed(15.0, a, 3.0) for a in angles])
    x, y, _, size, _, shape = quad_poses(quads)
    np.testing.assert_allclose(np.column_stack([x, y]), [[300.0, 200.0]] * 7, atol=1e-9)
    sxx, sxy, syy = shape.T
    np.testing.assert_allclose(sxx / syy, 9.0, rtol=1e-9)
    np.testing.assert_allclose(np.sqrt(sxx), 15.0, rtol=1e-9)  # extent along x
    np.testing.assert_allclose(np.sqrt(syy), 5.0, rtol=1e-9)  # extent along y
    np.testing.assert_allclose(sxy, 0.0, atol=1e-9)
    np.testing.assert_allclose(size, math.sqrt(15.0 * 5.0), rtol=1e-9)
    # sqrt(det S) is the area of the (affine) quad
    np.testing.assert_allclose(np.sqrt(sxx * syy - sxy * sxy), size**2, rtol=1e-9)


def test_quad_shape_of_a_sheared_quad_has_the_cross_term() -> None:
    """J maps the marker's sides to the quad's: a parallelogram with sides a = (10, 0) and
    b = (4, 6) has S = a aᵀ + b bᵀ."""
    a, b = np.array([10.0, 0.0]), np.array([4.0, 6.0])
    corners = np.array([-a - b, a - b, a + b, b - a]) / 2 + (50.0, 50.0)
    *_, shape = quad_pose(corners)
    s = np.outer(a, a) + np.outer(b, b)
    np.testing.assert_allclose(shape, [s[0, 0], s[0, 1], s[1, 1]], rtol=1e-9)


def test_following_known_markers_verifies_their_bits() -> None:
    g = CameraGeometry()
    r = FrameRenderer(g, "aruco", seed=8)
    x, y, th, ids = next(_scenes(g, 1, 8))
    det = make_detector("aruco")
    first = {d.marker_id: d for d in det.detect(r.render(x, y, th, ids))}
    assert len(first) >= 14
    # Next frame: every robot moved 1 cm and turned a little.
    img = r.render(x + 0.01, y - 0.01, th + 0.03, ids)
    truth = PinholeCamera(g, plane_z=r.style.marker_height_m)
    u, v, _, _, _ = truth.project_pose(x + 0.01, y - 0.01, th + 0.03)
    u0, v0, _, _, _ = truth.project_pose(x, y, th)
    index = {int(m): i for i, m in enumerate(ids)}
    # Predicted corners: last frame's, moved by the (true) motion of the centre.
    priors = [
        (m, d.corners + np.array([u[index[m]] - u0[index[m]], v[index[m]] - v0[index[m]]]))
        for m, d in first.items()
    ]
    followed = det.track(img, priors)
    ok = [d for d in followed if d is not None]
    assert len(ok) >= len(priors) - 1
    for d in ok:
        i = index[d.marker_id]
        assert math.hypot(d.x - u[i], d.y - v[i]) < 0.6
    # The same corners claimed for other ids fail the bit check.
    wrong = [((m + 1) % 50 if (m + 1) % 50 not in first else (m + 2) % 50, c) for m, c in priors]
    assert sum(d is not None for d in det.track(img, wrong)) <= 1
    # A read-only frame, or a view of a larger one, is followed alike (the compiled kernels
    # take one layout: such frames are copied to it).
    frozen = img.copy()
    frozen.flags.writeable = False
    wide = np.zeros((img.shape[0], img.shape[1] + 8, 3), np.uint8)
    wide[:, 4:-4] = img
    for other in (frozen, wide[:, 4:-4]):
        again = det.track(other, priors)
        assert [d is None for d in again] == [d is None for d in followed]
        for a, b in zip(again, followed, strict=True):
            if a is not None:
                assert (a.x, a.y, a.phi) == (b.x, b.y, b.phi)


def test_obstacles_become_image_circles() -> None:
    r = FrameRenderer(CameraGeometry(), seed=9)
    discs = [(300.3, 250.6, 25.0), (900.0, 500.0, 40.0), (640.0, 120.0, 12.0)]
    img = r.render([0.3], [-0.2], [1.0], [2], discs)
    found = sorted(detect_obstacles(img))
    assert len(found) == 3
    for (cx, cy, rad), (fx, fy, fr) in zip(sorted(discs), found, strict=True):
        assert math.hypot(cx - fx, cy - fy) < 0.5
        assert fr == pytest.approx(rad, rel=0.05)


def test_bad_input_is_a_clear_error() -> None:
    det = make_detector("aruco")
    with pytest.raises(ValueError, match="image"):
        det.detect(np.zeros((0, 0, 3), np.uint8))
    with pytest.raises(ValueError, match="dtype"):
        det.detect(np.zeros((64, 64, 3), np.float32))
    with pytest.raises(ValueError, match="shape"):
        make_detector("colorbars").detect(np.zeros((64, 64), np.uint8))
    with pytest.raises(ValueError, match="roi"):
        det.detect(np.zeros((64, 64, 3), np.uint8), [(0, 0, float("nan"), 10)])
    with pytest.raises(ValueError, match="detector"):
        make_detector("qr")
    with pytest.raises(ValueError, match="aruco"):
        make_detector("aruco", bogus=1)
    with pytest.raises(ValueError, match="front_hsv"):
        make_detector("colorbars", front_hsv=[(1, 2)])
    # Garbage pixels: no detections, no crash.
    noise = np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    assert det.detect(noise) == []
    assert isinstance(make_detector("colorbars").detect(noise), list)


def test_detection_fields() -> None:
    d = Detection(3, 1.0, 2.0, 0.5, 14.0, 0.9, False)
    assert (d.marker_id, d.x, d.y, d.phi, d.size, d.quality, d.mirrored) == (
        3,
        1.0,
        2.0,
        0.5,
        14.0,
        0.9,
        False,
    )
    assert d.corners is None and d.shape is None


def test_the_dictionary_grows_with_the_marker_ids_and_keeps_the_printed_ones():
    import cv2

    from vision.aruco import dictionary_for

    assert dictionary_for([1, 16]) == "DICT_4X4_50"
    assert dictionary_for(range(1, 65)) == "DICT_4X4_100"
    assert dictionary_for([300]) == "DICT_4X4_1000"
    with pytest.raises(ValueError, match="999"):
        dictionary_for([1000])
    small = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50).bytesList
    big = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_100).bytesList
    assert (big[:50] == small).all()  # a fleet that grows keeps its markers
