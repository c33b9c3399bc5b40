"""The simulated world as one object: robots on the floor and the camera that watches them.

Shared by the realtime simulated-world service and by anything that needs ground truth
(tests, the demo report). Pure: time is an argument, randomness a seeded Generator.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from sim.camera import CameraGeometry, PinholeCamera
from sim.physics import RobotDynamics, RobotPhysics, hold_commands
from vision.detect import marker_style


@dataclass(frozen=True, slots=True)
class Truth:
    """Ground truth at one instant: image pose of each marker centre, floor pose."""

    t: float
    u: np.ndarray
    v: np.ndarray
    phi: np.ndarray
    floor: np.ndarray  # (N, 3) x, y, theta
    v_img: np.ndarray  # px/s along the heading
    w_img: np.ndarray  # rad/s
    jv: np.ndarray  # true Jacobians times the robots' gains (what Ĵ estimates)
    jw: np.ndarray
    # (N, 3) true apparent marker shapes (``PinholeCamera.marker_shape``), when asked for
    shape: np.ndarray | None = None


def floor_pose_of(robot, marker_cam: PinholeCamera) -> tuple[float, float, float]:
    """Floor pose of a scenario robot: its ``pose``, or its ``image_pose`` back-projected on
    the plane of the marker (the image pose is where the camera sees the marker)."""
    if robot.pose is not None:
        return tuple(robot.pose)
    return marker_cam.floor_pose(*robot.image_pose)


class SimWorld:
    """Robots ``ids`` with marker ids, wheel commands in, frames (or ideal poses) out."""

    def __init__(
        self,
        geometry: CameraGeometry,
        ids: Sequence[int],
        floor_poses: np.ndarray,
        *,
        marker_ids: Sequence[int] | None = None,
        dynamics: RobotDynamics | None = None,
        obstacles_px: Sequence[tuple[float, float, float]] = (),
        style: str = "aruco",
        marker_height_m: float = 0.05,
        render: bool = True,
        seed: int = 0,
    ) -> None:
        self.ids = list(ids)
        self.slot = {rid: i for i, rid in enumerate(self.ids)}
        self.marker_ids = list(marker_ids) if marker_ids is not None else list(self.ids)
        self.geometry = geometry
        self.camera = PinholeCamera(geometry, plane_z=marker_height_m)
        rng = np.random.default_rng(seed)
        self.physics = RobotPhysics(floor_poses, dynamics, rng)
        self.obstacles_px = [tuple(map(float, o)) for o in obstacles_px]
        self.u = np.zeros((len(self.ids), 2))  # held wheel commands (left, right)
        self.renderer = None
        if render:
            from sim.render import FrameRenderer
            from vision.aruco import dictionary_for

            extra = {"dictionary": dictionary_for(self.marker_ids)} if style == "aruco" else {}
            self.renderer = FrameRenderer(
                geometry, style, seed=seed, marker_height_m=marker_height_m, **extra
            )

    @classmethod
    def from_scenario(
        cls, scn, robots=None, marker_ids: Sequence[int] | None = None, **kw
    ) -> SimWorld:
        """The world of scenario ``scn``: its camera, robots (``robots``: a subset, in this
        order), dynamics, obstacles and marker style; markers default to the scenario's."""
        geometry = scn.camera.geometry()
        robots = list(scn.robots if robots is None else robots)
        marker_cam = PinholeCamera(geometry, plane_z=scn.camera.marker_height_m)
        floor = np.array([floor_pose_of(r, marker_cam) for r in robots], float).reshape(-1, 3)
        if marker_ids is None:
            marker_ids = [r.marker_id if r.marker_id is not None else r.id for r in robots]
        kw.setdefault("style", marker_style(scn.detector))
        return cls(
            geometry, [r.id for r in robots], floor, marker_ids=marker_ids,
            dynamics=scn.dynamics, obstacles_px=[(*o.center, o.radius) for o in scn.obstacles],
            marker_height_m=scn.camera.marker_height_m, seed=scn.seed, **kw,
        )  # fmt: skip

    def command(self, rid: int, u_left: float, u_right: float) -> None:
        """Holds a wheel command for robot ``rid``; non-finite values stop it."""
        self.command_many(((rid, u_left, u_right),))

    def command_many(self, commands: Iterable[tuple[int, float, float]]) -> None:
        """``command`` for several ``(rid, u_left, u_right)`` at once (a robot listed twice:
        the last wins): one compiled loop for the fleet's commands of a frame."""
        slot = self.slot
        rows = [(slot[rid], u_left, u_right) for rid, u_left, u_right in commands]
        if rows:
            hold_commands(self.u, np.array(rows, float))

    def stop(self, rid: int | None = None) -> None:
        if rid is None:
            self.u[:] = 0.0
        else:
            self.u[self.slot[rid]] = 0.0

    def advance(self, dt: float, substeps: int = 4) -> None:
        if dt > 0.0:
            self.physics.step(self.u[:, 0], self.u[:, 1], dt, substeps)

    def truth(self, t: float, marker_side_m: float | None = None) -> Truth:
        """Ground truth now; with ``marker_side_m``, the markers' apparent shapes too (one
        projection for both: the ideal camera's measurement)."""
        p = self.physics
        shape = None
        if marker_side_m is None:
            u, v, phi, jv, jw = self.camera.project_pose(p.x, p.y, p.theta)
        else:
            u, v, phi, jv, jw, shape = self.camera.project_pose_and_shape(
                p.x, p.y, p.theta, marker_side_m
            )
        d = p.dyn
        return Truth(t, u, v, phi, p.poses(), p.v * jv, p.w * jw, jv * d.K_v, jw * d.K_w, shape)

    def frame(self, t: float) -> np.ndarray:
        """What the camera sees now (BGR uint8)."""
        if self.renderer is None:
            raise RuntimeError("this world was built without a renderer")
        p = self.physics
        return self.renderer.render(p.x, p.y, p.theta, self.marker_ids, self.obstacles_px, t)
