"""Vision's one per-frame step (``vision.pipeline.VisionStep``) on rendered frames: poses
against the renderer's ground truth, lost robots silent, corrupt frames skipped; and the
vision component and the lockstep runner's pixels path get the same poses from it."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scenario_helpers import shipped

from fleet.vision_service import VisionService
from sim.camera import CameraGeometry, PinholeCamera
from sim.render import FrameRenderer
from sim.world import SimWorld
from vision.detect import marker_style
from vision.estimation import EstimatorConfig
from vision.pipeline import (
    FOUND_QUALITY,
    PREDICTED_QUALITY,
    RESTART_QUALITY,
    Sightings,
    VisionStep,
    tracker_for,
)

GEOMETRY = CameraGeometry()
DT = 0.05
# Three robots near the middle of the view; marker 9 is configured but never in the picture.
X, Y, TH = np.array([-0.4, 0.0, 0.35]), np.array([0.1, -0.2, 0.3]), np.array([0.3, 2.0, -1.0])
MARKERS = [4, 7, 12]


def _scene(style: str, shown=(0, 1, 2)):
    renderer = FrameRenderer(GEOMETRY, style, seed=3)
    truth = PinholeCamera(GEOMETRY, plane_z=renderer.style.marker_height_m)
    u, v, phi, _, _ = truth.project_pose(X, Y, TH)
    k = list(shown)
    image = renderer.render(X[k], Y[k], TH[k], [MARKERS[i] for i in k])
    return image, u, v, phi


def _step(style: str) -> VisionStep:
    # robot ids 1, 2, 3, 5 carry markers 4, 7, 12, 9
    markers = [*MARKERS, 9]
    return VisionStep(
        [1, 2, 3, 5], EstimatorConfig(dt=DT), markers=markers, tracker=tracker_for(style, markers)
    )


@pytest.mark.parametrize("style", ["aruco", "colorbars"])
def test_rendered_frames_give_poses_within_half_a_pixel_of_the_truth(style: str) -> None:
    step = _step(style)
    image, u, v, phi = _scene(style)
    if style == "colorbars":  # anonymous markers: identities come from the first prediction
        step.tracker.update(image, -DT, {m: (u[i], v[i]) for i, m in enumerate(MARKERS)})
    for k in range(3):  # the robots stand still: restart, then measured updates
        s = step.track(image, k * DT)
        assert s is not None and list(s.found) == [True, True, True, False]
        poses = step.observe(k * DT, s, seq=k)
        assert [p.rid for p in poses] == [1, 2, 3]  # robot 5 was never seen: no pose
        quality = RESTART_QUALITY if k == 0 else FOUND_QUALITY
        for i, p in enumerate(poses):
            assert math.hypot(p.x - u[i], p.y - v[i]) < 0.5, (k, p)
            assert abs(math.remainder(p.phi - phi[i], math.tau)) < math.radians(2.0)
            assert (p.seq, p.t, p.cam, p.quality) == (k, k * DT, "cam0", quality)
            assert p.vx is not None and p.vy is not None and p.size > 5.0
            assert (p.shape is None) == (style == "colorbars")  # bars: one length, no shape


def test_published_shape_near_the_top_of_a_tilted_view_is_the_foreshortened_one() -> None:
    """Far robots of a 45-degree view: markers about 14 px wide and 7 px tall, seen by the
    detector in rendered frames, published as the shape the camera model gives (which the
    lockstep runner's ideal camera publishes), whatever the heading."""
    renderer = FrameRenderer(GEOMETRY, "aruco", seed=3)
    cam = PinholeCamera(GEOMETRY, plane_z=renderer.style.marker_height_m)
    x, y, th = np.array([-0.6, 0.0, 0.6]), np.array([2.0, 2.1, 1.95]), np.array([0.4, 2.0, -1.2])
    markers = [3, 8, 21]
    _, v, *_ = cam.project_pose(x, y, th)
    assert (v < 0.15 * GEOMETRY.height).all()  # near the top of the picture
    ideal = cam.marker_shape(x, y, th, renderer.style.marker_side_m)
    step = VisionStep([1, 2, 3], EstimatorConfig(dt=DT), markers=markers,
                      tracker=tracker_for("aruco", markers))  # fmt: skip
    image = renderer.render(x, y, th, markers)
    for k in range(10):
        poses = step.observe(k * DT, step.track(image, k * DT), k)
    assert [p.rid for p in poses] == [1, 2, 3]
    dirs = [(math.cos(a), math.sin(a)) for a in np.linspace(0.0, math.pi, 8, endpoint=False)]
    for p, s in zip(poses, ideal, strict=True):
        assert p.shape is not None
        horizontal, vertical = p.extent(1.0, 0.0), p.extent(0.0, 1.0)
        assert horizontal > 1.5 * vertical, (horizontal, vertical)
        assert vertical < p.size < horizontal  # sqrt(area) lies between the two
        assert p.shape[0] == pytest.approx(s[0], rel=0.15)
        assert p.shape[2] == pytest.approx(s[2], rel=0.15)
        assert abs(p.shape[1] - s[1]) < 0.15 * math.sqrt(s[0] * s[2])
        for nx, ny in dirs:
            true = math.sqrt(s[0] * nx * nx + 2 * s[1] * nx * ny + s[2] * ny * ny)
            assert p.extent(nx, ny) == pytest.approx(true, rel=0.1), (p.rid, nx, ny)


def test_a_robot_out_of_sight_is_predicted_then_lost() -> None:
    step = _step("aruco")
    image, *_ = _scene("aruco")
    step.observe(0.0, step.track(image, 0.0), 0)
    hidden, *_ = _scene("aruco", shown=(0, 2))  # robot 2 (marker 7) leaves the picture
    t, seq = 0.0, 0
    while t < step.est.cfg.lost_after_s - DT:  # within the lost time: the prediction
        t, seq = t + DT, seq + 1
        poses = {p.rid: p for p in step.observe(t, step.track(hidden, t), seq)}
        assert poses[2].quality == PREDICTED_QUALITY and poses[1].quality == FOUND_QUALITY
        assert not step.found[1] and step.found[0]
    for _ in range(3):  # past it: no pose at all, so its controller stops
        t, seq = t + DT, seq + 1
        assert sorted(p.rid for p in step.observe(t, step.track(hidden, t), seq)) == [1, 3]


def test_a_corrupt_frame_returns_none_and_keeps_the_filters() -> None:
    step = _step("aruco")
    image, *_ = _scene("aruco")
    step.observe(0.0, step.track(image, 0.0), 0)
    state = [a.copy() for a in (step.est.pos, step.est.vel, step.est.t, step.est.t_seen)]
    bad = [None, image[:100], image.astype(np.float32), np.zeros((720, 1280), np.uint8)]
    for frame in bad:
        assert step.track(frame, DT) is None
    assert step.track(image, math.nan) is None
    assert step.tracker.stats.corrupt_frames == len(bad) + 1
    after = (step.est.pos, step.est.vel, step.est.t, step.est.t_seen)
    for a, b in zip(state, after, strict=True):
        np.testing.assert_array_equal(a, b)
    s = step.track(image, DT)  # and the next good frame carries on
    assert s is not None and s.found[:3].all()


def test_sightings_from_detections_keep_slot_order_and_count_mirrored() -> None:
    d = SimpleNamespace(x=1.0, y=2.0, phi=0.5, size=10.0, mirrored=True)
    s = Sightings.from_detections([5, 6, 7], {7: d, 5: d})
    assert list(s.found) == [True, False, True] and s.mirrored == 2
    assert np.isnan(s.pos[1]).all() and s.pos[2].tolist() == [1.0, 2.0]


class _Collect:
    def __init__(self) -> None:
        self.got: list = []

    def put(self, msg) -> None:
        self.got.append(msg)


@pytest.mark.parametrize("detector", ["aruco", "colorbars"])
def test_vision_service_and_pixels_path_give_the_same_poses(detector: str) -> None:
    """The vision component and the runner's pixels mode run the same step: on the same
    rendered frames they publish the very same poses."""
    import msgspec

    scn = msgspec.structs.replace(shipped("circle"), detector=detector)
    g = scn.camera.geometry()
    cfg = EstimatorConfig(dt=scn.dt)
    world = SimWorld.from_scenario(scn)  # what the runner's pixels mode renders
    shape = (g.height, g.width)
    runner_step = VisionStep([1], cfg, markers=[1],
                             tracker=tracker_for(detector, [1], frame_shape=shape))  # fmt: skip
    service = VisionService(
        SimpleNamespace(post=lambda fn, *a: fn(*a),
                        put_many=lambda items: [pub.put(msg) for pub, msg in items]),
        {1: 1}, detector=detector,
        fps=1.0 / scn.dt, width=g.width, height=g.height, estimator=cfg,
    )  # fmt: skip
    service.step.tracker = tracker_for(detector, [1])
    service.pose_pub = {1: _Collect()}
    service.batch_pub = _Collect()
    service.info_pub = _Collect()
    from_runner = []
    for k in range(12):  # a robot driving a gentle arc
        t = k * scn.dt
        p = world.physics
        p.x[:], p.y[:], p.theta[:] = 0.1 + 0.2 * t, 0.05 * t, 0.3 * t
        image = world.frame(t)
        s = runner_step.track(image, t)
        assert s is not None and s.found.all()
        from_runner += runner_step.observe(t, s, k)
        service._process_frame(image, t, k, False)
    assert service.frames == 12 and service.corrupt == 0
    assert service.pose_pub[1].got == from_runner
    assert [p for b in service.batch_pub.got for p in b.poses] == from_runner  # one per frame
    assert [b.seq for b in service.batch_pub.got] == list(range(12))
    assert marker_style(detector) == world.renderer.style.style
    service._process_frame(image[:10], 1.0, 99, False)  # the service's own size check
    assert service.corrupt == 1 and len(service.pose_pub[1].got) == 12
