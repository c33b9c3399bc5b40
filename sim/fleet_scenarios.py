"""Scenarios built in code: N robots on circles spread over the image (bench, demo)."""

from __future__ import annotations

from typing import Literal

import msgspec
import numpy as np

from control.specs import CircleSpec, Mission
from sim.scenario import CameraSection, RobotSection, Scenario


def circles_scenario(
    n: int, duration: float = 60.0, seed: int = 1, tilt_deg: float = 45.0,
    radius: float | None = 40.0,
) -> Scenario:
    """``n`` robots, each on its own ``radius`` px circle on a grid that fits a 1280×720
    image (None: a third of the grid's spacing, so that neighbours stay apart however many
    robots there are)."""
    cols = int(np.ceil(np.sqrt(n * 16 / 9)))
    rows = int(np.ceil(n / cols))
    xs = np.linspace(170, 1090, cols) if cols > 1 else np.array([640.0])
    ys = np.linspace(170, 590, rows) if rows > 1 else np.array([360.0])
    if radius is None:
        spacing = min(np.diff(xs).min() if cols > 1 else 300.0, np.diff(ys).min() if rows > 1
                      else 300.0)  # fmt: skip
        radius = float(min(40.0, spacing / 3.0))
    robots, missions = [], []
    for i in range(n):
        cx, cy = float(xs[i % cols]), float(ys[i // cols])
        rid = i + 1
        robots.append(RobotSection(id=rid, image_pose=(cx + radius + 5.0, cy, 1.5)))
        omega = 0.25 if i % 2 == 0 else -0.25
        missions.append(
            Mission(
                id=f"circle-{rid}",
                robots=[rid],
                trajectory=CircleSpec(center=(cx, cy), radius=radius, omega=omega),
            )
        )
    return Scenario(
        name=f"circles-{n}", robots=robots, missions=missions, duration=duration, seed=seed,
        settle=min(20.0, duration / 2), camera=CameraSection(tilt_deg=tilt_deg, yaw_deg=20.0),
    )  # fmt: skip


DESIGNED_MAX = 16  # beyond it the demo is a grid of circles (DEMO_MAX robots at most)
DEMO_MAX = 64


def demo_scenario(n: int = 4, duration: float = 60.0, seed: int = 1) -> Scenario:
    """The demo: two robots sharing a circle, a loop around an obstacle, a polynomial sweep
    that crosses it (robots avoid each other), then more circles for fleets beyond four.
    Beyond DESIGNED_MAX robots there is no room left for those: every robot gets a circle
    of its own on one grid over the picture (a third of the spacing across)."""
    from control.specs import PolynomialSpec, WaypointsSpec
    from sim.scenario import ObstacleSection

    if n > DESIGNED_MAX:
        grid = circles_scenario(n, duration, seed, radius=None)
        return msgspec.structs.replace(
            grid, name="demo", camera=CameraSection(tilt_deg=45.0, yaw_deg=30.0))

    designed = [
        (RobotSection(id=1, image_pose=(425.0, 360.0, 1.6)),
         Mission(id="circle-a", robots=[1], trajectory=CircleSpec(center=(330.0, 360.0), radius=95.0, omega=0.2))),
        (RobotSection(id=2, image_pose=(235.0, 360.0, -1.6)),
         Mission(id="circle-b", robots=[2], trajectory=CircleSpec(center=(330.0, 360.0), radius=95.0, omega=0.2, phase=3.14159))),
        (RobotSection(id=3, image_pose=(760.0, 250.0, 0.0)),
         Mission(id="loop", robots=[3], trajectory=WaypointsSpec(
             points=[(760.0, 250.0), (1060.0, 250.0), (1060.0, 470.0), (760.0, 470.0)], speed=16.0, loop=True))),
        (RobotSection(id=4, image_pose=(630.0, 612.0, 0.75)),
         Mission(id="sweep", robots=[4], trajectory=PolynomialSpec(
             coeffs=[1421.76, -1.668, 0.0006], x_start=640.0, x_end=1180.0, speed=12.0))),
    ]  # fmt: skip
    robots = [r for r, _ in designed[:n]]
    missions = [m for _, m in designed[:n]]
    if n > len(designed):
        extra = circles_scenario(n - len(designed), duration, seed)
        for r, m in zip(extra.robots, extra.missions, strict=True):
            rid = r.id + len(designed)
            robots.append(msgspec.structs.replace(r, id=rid))
            missions.append(msgspec.structs.replace(m, id=f"circle-{rid}", robots=[rid]))
    return Scenario(
        name="demo", robots=robots, missions=missions, duration=duration, seed=seed,
        settle=min(20.0, duration / 2), camera=CameraSection(tilt_deg=45.0, yaw_deg=30.0),
        obstacles=[ObstacleSection(center=(910.0, 360.0), radius=30.0)] if n >= 3 else [],
    )  # fmt: skip


def swap_scenario(
    n: int,
    radius_px: float = 220.0,
    *,
    tilt_deg: float = 45.0,
    noise_px: float = 0.0,
    seed: int = 1,
    duration: float = 120.0,
    speed: float = 20.0,
    kind: Literal["swap", "goto"] = "swap",
) -> Scenario:
    """The antipodal swap: ``n`` robots evenly on a circle, each sent to the opposite point,
    perfectly symmetric when ``noise_px`` is 0. ``kind="swap"`` (default, ``n`` even) sends
    them with one ``swap`` mission (they turn around the centre together); ``"goto"`` with a
    goto of the opposite points, without assignment (each plans its own path)."""
    from control.specs import GotoSpec, SwapSpec

    cx, cy = 640.0, 360.0
    angles = 2.0 * np.pi * np.arange(n) / n
    starts = [(cx + radius_px * np.cos(a), cy + radius_px * np.sin(a)) for a in angles]
    robots = [
        RobotSection(id=i + 1, image_pose=(float(x), float(y), float(-a + np.pi)))
        for i, ((x, y), a) in enumerate(zip(starts, angles, strict=True))
    ]
    goals = [starts[(i + n // 2) % n] if n % 2 == 0 else (2 * cx - starts[i][0], 2 * cy - starts[i][1])
             for i in range(n)]  # fmt: skip
    ids = [r.id for r in robots]
    if kind == "swap" and n % 2 == 0:
        mission = Mission(id="swap", robots=ids, swap=SwapSpec(speed=speed))
    else:
        mission = Mission(
            id="swap", robots=ids,
            goto=GotoSpec(goals=[(float(x), float(y)) for x, y in goals], assign=False, speed=speed),
        )  # fmt: skip
    return Scenario(
        name=f"swap-{n}", robots=robots, missions=[mission], duration=duration, seed=seed,
        settle=0.0,
        camera=CameraSection(tilt_deg=tilt_deg, yaw_deg=0.0, noise_px=noise_px,
                             heading_noise_deg=0.0 if noise_px == 0 else 1.0),
    )  # fmt: skip


def swap_toml(n: int, radius_px: float = 220.0, duration: float = 60.0) -> str:
    """The text of the shipped ``swap<n>`` scenario file: ``swap_scenario(n, radius_px)``,
    written out (shortest round-trip floats, so it parses back to the builder's numbers)."""
    scn = swap_scenario(n, radius_px, duration=duration)
    (m,) = scn.missions
    lines = [
        f"# The antipodal swap: {n} robots evenly on a circle of {radius_px:g} px around the image",
        "# centre, each sent to the opposite point by one swap mission, noise-free and perfectly",
        "# symmetric. Straight paths would all meet at the centre: the swap turns the robots",
        "# around it together, counter-clockwise as seen, on a lane that widens midway.",
        f"# Generated by sim.fleet_scenarios.swap_toml({n}); tests check it against the builder.",
        f'name = "swap{n}"',
        f"duration = {duration!r}",
        "seed = 1",
        "settle = 0.0",
        "",
        "[camera]",
        f"tilt_deg = {scn.camera.tilt_deg!r}",
        f"yaw_deg = {scn.camera.yaw_deg!r}",
        f"noise_px = {scn.camera.noise_px!r}",
        f"heading_noise_deg = {scn.camera.heading_noise_deg!r}",
    ]
    for r in scn.robots:
        x, y, phi = r.image_pose
        lines += ["", "[[robots]]", f"id = {r.id}", f"image_pose = [{x!r}, {y!r}, {phi!r}]"]
    lines += [
        "",
        "[[missions]]",
        f'id = "{m.id}"',
        f"robots = [{', '.join(str(r) for r in m.robots)}]",
        f"swap = {{ speed = {m.swap.speed!r} }}",
    ]
    return "\n".join(lines) + "\n"
