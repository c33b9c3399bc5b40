"""Scenarios built in code: N robots on circles spread over the image (bench, demo)."""

from __future__ import annotations

import numpy as np

from control.specs import CircleSpec, Mission
from sim.scenario import CameraSection, RobotSection, Scenario


def circles_scenario(
    n: int, duration: float = 60.0, seed: int = 1, tilt_deg: float = 45.0
) -> Scenario:
    """``n`` robots, each on its own 40 px circle on a grid that fits a 1280×720 image."""
    cols = int(np.ceil(np.sqrt(n * 16 / 9)))
    rows = int(np.ceil(n / cols))
    xs = np.linspace(140, 1140, cols) if cols > 1 else np.array([640.0])
    ys = np.linspace(130, 590, rows) if rows > 1 else np.array([360.0])
    robots, missions = [], []
    for i in range(n):
        cx, cy = float(xs[i % cols]), float(ys[i // cols])
        rid = i + 1
        robots.append(RobotSection(id=rid, image_pose=(cx + 45.0, cy, 1.5)))
        omega = 0.25 if i % 2 == 0 else -0.25
        missions.append(
            Mission(
                id=f"circle-{rid}",
                robots=[rid],
                trajectory=CircleSpec(center=(cx, cy), radius=40.0, omega=omega),
            )
        )
    return Scenario(
        name=f"circles-{n}", robots=robots, missions=missions, duration=duration, seed=seed,
        settle=min(20.0, duration / 2), camera=CameraSection(tilt_deg=tilt_deg, yaw_deg=20.0),
    )  # fmt: skip
