"""The lockstep runner's camera in ``vision = "pixels"`` mode: every frame is rendered and
goes through the real detector and ROI tracker, so the closed loop is tested through pixels."""

from __future__ import annotations

import numpy as np

from sim.camera import CameraGeometry
from sim.render import FrameRenderer
from vision.detect import make_detector
from vision.tracker import Tracker


class PixelCamera:
    """``(physics, t, predicted_px) -> (detected, pos, phi, size)`` for the runner."""

    def __init__(self, scn, geometry: CameraGeometry, marker_ids: list[int]) -> None:
        style = "aruco" if scn.detector == "aruco" else "colorbars"
        self.renderer = FrameRenderer(
            geometry, style, seed=scn.seed, marker_height_m=scn.camera.marker_height_m
        )
        self.marker_ids = list(marker_ids)
        self.tracker = Tracker(make_detector(scn.detector), self.marker_ids)
        self.obstacles = [(*o.center, o.radius) for o in scn.obstacles]

    def __call__(self, physics, t: float, predicted: np.ndarray):
        image = self.renderer.render(
            physics.x, physics.y, physics.theta, self.marker_ids, self.obstacles, t
        )
        guess = {
            m: (float(p[0]), float(p[1]))
            for m, p in zip(self.marker_ids, predicted, strict=True)
            if np.all(np.isfinite(p))
        }
        dets = self.tracker.update(image, t, guess)
        n = len(self.marker_ids)
        detected = np.zeros(n, bool)
        pos = np.full((n, 2), np.nan)
        phi = np.full(n, np.nan)
        size = np.full(n, np.nan)
        for i, m in enumerate(self.marker_ids):
            d = dets.get(m)
            if d is not None:
                detected[i] = True
                pos[i] = (d.x, d.y)
                phi[i] = d.phi
                size[i] = d.size
        return detected, pos, phi, size
