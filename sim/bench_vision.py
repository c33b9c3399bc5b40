"""``cellfleet bench vision``: detection + tracking per frame, N robots, W x H (README, benchmarks).

Here in ``sim`` because it renders its frames with the simulated camera (vision itself never
imports sim). ``add_args``/``run`` are the ``cellfleet bench`` entry points.

One run renders a short clip of N robots driving small circles (the simulated camera of
``sim.render``, default 45-degree tilt, the field of view of the 1280 px camera at any
resolution) and times, on the same frames:

- ``track``: the ROI tracker (ArUco: markers followed from their predicted corners, windows
  and whole-frame scans when needed),
- ``full``: this project's full-frame ArUco search (native decode, then a re-read of every
  candidate through the window search),
- ``baseline_aruco``: plain ``cv2.aruco.ArucoDetector`` with default parameters on the
  whole grey frame (what a lab would run out of the box),

and the same tracker on a colour-bar clip (``colorbars_*`` keys). The methods take the clip
in blocks of frames in turn, for a few rounds, so that load from the rest of a shared machine
spreads over all of them alike. Medians in ms; ``speedup`` is baseline / track. Accuracy
against the renderer's ground truth and detection rates are reported too, so a fast but
blind tracker shows up as such.
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

import numpy as np

from common.errors import BadInput
from sim.camera import CameraGeometry, PinholeCamera


def add_args(parser: argparse.ArgumentParser) -> None:
    """Vision-only options (``--robots``, ``--width``, ``--height`` are the bench command's)."""
    parser.add_argument(
        "--frames", type=int, default=120, help="frames rendered and timed (vision)"
    )


def run(args: argparse.Namespace) -> dict[str, Any]:
    """``cellfleet bench vision``: the flags checked (BadInput names the bad one), then
    ``bench_vision``."""
    robots = int(getattr(args, "robots", 16) or 16)
    width = int(getattr(args, "width", 1280) or 1280)
    height = int(getattr(args, "height", 720) or 720)
    frames = int(getattr(args, "frames", 120) or 120)
    if not 1 <= robots <= 250:
        raise BadInput(f"--robots: must be between 1 and 250 (ArUco ids), got {robots}")
    if not (64 <= width <= 3840 and 64 <= height <= 2160):
        raise BadInput(f"--width/--height: must be 64..3840 x 64..2160, got {width}x{height}")
    if frames < 10:
        raise BadInput(f"--frames: must be >= 10, got {frames}")
    return bench_vision(robots=robots, width=width, height=height, frames=frames)


def _scene(robots: int, frames: int, fps: float, seed: int) -> tuple[np.ndarray, ...]:
    """Floor poses (frames, robots) of robots circling on a grid around the optical axis."""
    rng = np.random.default_rng(seed)
    cols = math.ceil(math.sqrt(robots))
    rows = math.ceil(robots / cols)
    # Up to the whole view of the default camera (3 m x 2.4 m of floor), 1 m apart at most.
    hx, hy = min(1.5, 0.5 * (cols - 1)), min(1.2, 0.5 * (rows - 1))
    gx = np.linspace(-hx, hx, cols) if cols > 1 else np.zeros(1)
    gy = np.linspace(0.1 - hy, 0.1 + hy, rows) if rows > 1 else np.zeros(1)
    cx, cy = (a.ravel()[:robots] for a in np.meshgrid(gx, gy))
    spacing = min(2 * hx / max(cols - 1, 1), 2 * hy / max(rows - 1, 1)) if robots > 1 else 1.0
    radius = min(0.2, 0.3 * spacing)
    phase = rng.uniform(0.0, 2.0 * np.pi, robots)
    omega = rng.choice([-1.0, 1.0], robots) * rng.uniform(0.4, 0.8, robots)  # rad/s
    t = np.arange(frames)[:, None] / fps
    a = phase + omega * t
    x = cx + radius * np.cos(a)
    y = cy + radius * np.sin(a)
    theta = a + np.sign(omega) * np.pi / 2.0
    return t[:, 0], x, y, theta


def _ms(samples: list[float]) -> float:
    return round(float(np.median(samples)) * 1e3, 3)


def _time_frames(fn, span, warmup: int, times: list[float], after=None) -> None:
    """Times ``fn(k)`` for each frame ``k`` of ``span``; past the warm-up, keeps the time
    and hands the result to ``after(k, result)``."""
    for k in span:
        t0 = time.perf_counter()
        result = fn(k)
        dt = time.perf_counter() - t0
        if k >= warmup:
            times.append(dt)
            if after is not None:
                after(k, result)


def bench_vision(
    robots: int = 16,
    width: int = 1280,
    height: int = 720,
    *,
    frames: int = 120,
    fps: float = 30.0,
    seed: int = 1,
    warmup: int = 5,
    rounds: int = 3,
    block: int = 10,
) -> dict[str, object]:
    """The bench dict; see the module docstring for the keys."""
    import cv2  # OpenCV, the renderer and the tracker only when the bench runs

    from sim.render import FrameRenderer
    from vision.aruco import dictionary_for
    from vision.detect import make_detector
    from vision.tracker import Tracker

    if robots < 1 or width < 64 or height < 64 or frames <= warmup:
        raise ValueError("robots >= 1, width/height >= 64, frames > warmup")
    # Keep the field of view of the default 1280 px camera at any resolution.
    geometry = CameraGeometry(width=width, height=height, focal_px=900.0 * width / 1280.0)
    truth_cam = PinholeCamera(geometry, plane_z=0.05)
    t, x, y, theta = _scene(robots, frames, fps, seed)
    dictionary = dictionary_for(range(robots))
    ids = np.arange(robots)
    out: dict[str, object] = {"robots": robots, "width": width, "height": height}

    aruco_renderer = FrameRenderer(geometry, "aruco", seed=seed, dictionary=dictionary)
    render_s: list[float] = []
    clip = []
    for k in range(frames):
        t0 = time.perf_counter()
        clip.append(aruco_renderer.render(x[k], y[k], theta[k], ids, [(80.0, 80.0, 20.0)], t[k]))
        render_s.append(time.perf_counter() - t0)
    u, v, phi, _, _ = truth_cam.project_pose(x, y, theta)

    first = {int(i): (float(u[0, j]), float(v[0, j])) for j, i in enumerate(ids)}
    baseline = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)),
        cv2.aruco.DetectorParameters(),
    )
    track_s: list[float] = []
    full_s: list[float] = []
    base_s: list[float] = []
    seen = full_seen = base_seen = full_false = 0
    scene_ids = set(ids.tolist())
    pos_err: list[float] = []
    head_err: list[float] = []
    # Each method over the same frames, in blocks of ``block`` frames taken in turn, for a
    # few rounds: load from the rest of a shared machine spreads over all three alike, and
    # every method meets each frame cold, as it would arrive from a camera.
    for r in range(rounds):
        tracker = Tracker(make_detector("aruco", dictionary=dictionary), ids.tolist())
        full_detector = make_detector("aruco", dictionary=dictionary)

        def tracked(k, found, r=r):
            nonlocal seen
            if r == 0:
                seen += len(found)
                for j, i in enumerate(ids):
                    d = found.get(int(i))
                    if d is not None:
                        pos_err.append(math.hypot(d.x - u[k, j], d.y - v[k, j]))
                        head_err.append(
                            math.degrees(abs(math.remainder(d.phi - phi[k, j], math.tau)))
                        )

        def fully(k, found, r=r):
            nonlocal full_seen, full_false
            if r == 0:
                got = {d.marker_id for d in found}
                full_seen += len(got & scene_ids)
                full_false += len(got - scene_ids)

        def based(k, found, r=r):
            nonlocal base_seen
            if r == 0 and found is not None:
                base_seen += len(set(found.ravel().tolist()) & scene_ids)

        for b0 in range(0, frames, block):
            span = range(b0, min(b0 + block, frames))
            _time_frames(
                lambda k, tr=tracker: tr.update(clip[k], float(t[k]), first if k == 0 else None),
                span, warmup, track_s, tracked,
            )  # fmt: skip
            _time_frames(
                lambda k, fd=full_detector: fd.detect(clip[k]), span, warmup, full_s, fully
            )
            _time_frames(
                lambda k: baseline.detectMarkers(cv2.cvtColor(clip[k], cv2.COLOR_BGR2GRAY))[1],
                span, warmup, base_s, based,
            )  # fmt: skip
        if r == 0:
            full_scans = tracker.stats.full_scans
            followed = tracker.stats.followed / max(tracker.stats.detections, 1)
    n = (frames - warmup) * robots
    track = _ms(track_s)
    base = _ms(base_s)
    out.update(
        track_ms_median=track,
        full_ms_median=_ms(full_s),
        baseline_aruco_ms_median=base,
        speedup=round(base / track, 2) if track > 0 else None,
        frames=frames - warmup,
        track_ms_p90=round(float(np.percentile(track_s, 90)) * 1e3, 3),
        detection_rate=round(seen / n, 4),
        full_detection_rate=round(full_seen / n, 4),
        full_false_ids=full_false,  # ids decoded that no robot carries (texture, misreads)
        baseline_detection_rate=round(base_seen / n, 4),
        pos_rms_px=round(math.sqrt(float(np.mean(np.square(pos_err)))), 4) if pos_err else None,
        heading_rms_deg=round(math.sqrt(float(np.mean(np.square(head_err)))), 4)
        if head_err
        else None,
        full_scans=full_scans,
        followed_rate=round(followed, 4),
        render_ms_median=_ms(render_s),
        render_fps=round(1.0 / float(np.median(render_s)), 1),
    )

    # The paper's colour bars, same scene.
    bars_renderer = FrameRenderer(geometry, "colorbars", seed=seed)
    bars_clip = [
        bars_renderer.render(x[k], y[k], theta[k], ids, [(80.0, 80.0, 20.0)], t[k])
        for k in range(frames)
    ]
    bt: list[float] = []
    bf: list[float] = []
    bseen = bswaps = 0
    bpos: list[float] = []
    for r in range(rounds):
        bars = Tracker(make_detector("colorbars"), ids.tolist())
        bars_full = make_detector("colorbars")

        def bars_tracked(k, found, r=r):
            nonlocal bseen, bswaps
            if r == 0:
                bseen += len(found)
                for j, i in enumerate(ids):
                    d = found.get(int(i))
                    if d is not None:
                        e = math.hypot(d.x - u[k, j], d.y - v[k, j])
                        bpos.append(e)
                        bswaps += e > 5.0  # reported as robot i, but it is another

        for b0 in range(0, frames, block):
            span = range(b0, min(b0 + block, frames))
            _time_frames(
                lambda k, tr=bars: tr.update(bars_clip[k], float(t[k]), first if k == 0 else None),
                span, warmup, bt, bars_tracked,
            )  # fmt: skip
            _time_frames(lambda k, fd=bars_full: fd.detect(bars_clip[k]), span, warmup, bf)
    out.update(
        colorbars_track_ms_median=_ms(bt),
        colorbars_full_ms_median=_ms(bf),
        colorbars_detection_rate=round(bseen / n, 4),
        colorbars_pos_rms_px=round(math.sqrt(float(np.mean(np.square(bpos)))), 4) if bpos else None,
        colorbars_wrong_identity=bswaps,
    )
    return out
