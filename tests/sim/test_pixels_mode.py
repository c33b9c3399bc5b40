"""``vision = "pixels"``: the lockstep loop closed through rendered frames, the real detector
and the ROI tracker."""

import math

import msgspec
import pytest
from scenario_helpers import shipped

from sim.runner import run_scenario


@pytest.mark.parametrize("detector", ["aruco", "colorbars"])
def test_circle_through_pixels_stays_within_half_a_pixel_of_ideal(detector):
    scn = msgspec.structs.replace(shipped("circle"), detector=detector)
    ideal = run_scenario(scn).report["robots"]["1"]["rms_err_px"]
    pixels = run_scenario(msgspec.structs.replace(scn, vision="pixels")).report["robots"]["1"]
    assert pixels["rms_err_px"] <= ideal + 0.5, (ideal, pixels["rms_err_px"])
    assert pixels["max_err_px"] < 5.0


_FAR = b"""
name = "far"
duration = 1.0
dt = 0.05
settle = 0.5
seed = 2
[camera]
tilt_deg = 45.0
[[robots]]
id = 1
image_pose = [560.0, 95.0, 0.4]
[[robots]]
id = 2
image_pose = [760.0, 100.0, 2.5]
[[missions]]
id = "stay1"
robots = [1]
trajectory = { kind = "hold", point = [560.0, 95.0] }
[[missions]]
id = "stay2"
robots = [2]
trajectory = { kind = "hold", point = [760.0, 100.0] }
"""


def _last_poses(monkeypatch, vision: str) -> dict:
    """The poses the lockstep runner's vision step published last, by rid."""
    import sim.runner as runner
    from sim.scenario import parse_scenario
    from vision.pipeline import VisionStep

    got: dict = {}

    class Spy(VisionStep):
        def observe(self, t, s, seq):
            poses = super().observe(t, s, seq)
            got.update({p.rid: p for p in poses})
            return poses

    monkeypatch.setattr(runner, "VisionStep", Spy)
    scn = msgspec.structs.replace(parse_scenario(_FAR, "far"), vision=vision)
    run_scenario(scn)
    return got


def test_far_robots_publish_the_same_foreshortened_shape_from_pixels_and_ideal(monkeypatch):
    """Near the top of a 45-degree view a marker looks about twice as wide as tall: the
    ideal camera publishes the camera model's shape, and pixels mode (rendered frames, the
    ArUco detector, the tracker) measures the same within 15 %."""
    ideal = _last_poses(monkeypatch, "ideal")
    pixels = _last_poses(monkeypatch, "pixels")
    assert sorted(ideal) == sorted(pixels) == [1, 2]
    for rid in (1, 2):
        a, b = ideal[rid], pixels[rid]
        assert a.shape is not None and b.shape is not None and b.y < 110.0
        for p in (a, b):
            assert p.extent(1.0, 0.0) > 1.5 * p.extent(0.0, 1.0), p
        assert b.shape[0] == pytest.approx(a.shape[0], rel=0.15)
        assert b.shape[2] == pytest.approx(a.shape[2], rel=0.15)
        assert abs(b.shape[1] - a.shape[1]) < 0.15 * math.sqrt(a.shape[0] * a.shape[2])


def test_sixty_four_robots_are_drawn_and_tracked_with_markers_past_the_first_fifty():
    """Beyond 49 robots the markers come from DICT_4X4_100 (the first fifty are the same):
    the renderer draws them and the tracker finds every one, frame after frame."""
    from sim.fleet_scenarios import demo_scenario

    scn = msgspec.structs.replace(demo_scenario(64, 3.0), settle=1.0)
    ideal = run_scenario(scn).report["robots"]
    pixels = run_scenario(msgspec.structs.replace(scn, vision="pixels")).report["robots"]
    assert len(pixels) == 64
    worse = {rid: pixels[rid]["max_err_px"] - ideal[rid]["max_err_px"] for rid in ideal}
    print(f"64 robots through pixels: max err at most {max(worse.values()):+.2f} px off ideal")
    assert max(worse.values()) < 1.0  # every robot tracked, ids 50..64 included
