"""Scenario files (docs/SCENARIOS.md, contract): TOML decoded by msgspec into typed structs.

Unknown keys, wrong types and impossible values fail with one line naming the field
(``camera.tilt_deg: Expected float < 80.0``). Every parameter has a documented default.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

import msgspec

from common.errors import BadInput, describe_validation_error, read_input
from control.fleet_core import CoreSettings, RobotSetup
from control.missions import check_mission
from control.params import (
    Avoidance,
    ControllerParams,
    Gains,
    JacobianEstimator,
    Model,
    Safety,
)
from control.specs import Mission, Point, Radius
from sim.camera import CameraGeometry
from sim.physics import RobotDynamics
from vision.estimation import EstimatorConfig, Tracking

Pos = Annotated[float, msgspec.Meta(gt=0.0, le=1e6)]
NonNeg = Annotated[float, msgspec.Meta(ge=0.0, le=1e6)]


class CameraSection(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """The simulated camera; the controller is never told any of this."""

    width: Annotated[int, msgspec.Meta(ge=64, le=1920)] = 1280
    height: Annotated[int, msgspec.Meta(ge=64, le=1080)] = 720
    focal_px: Annotated[float, msgspec.Meta(gt=10.0, le=1e5)] = 900.0
    tilt_deg: Annotated[float, msgspec.Meta(ge=0.0, lt=80.0)] = 45.0
    yaw_deg: Annotated[float, msgspec.Meta(ge=-360.0, le=360.0)] = 0.0
    roll_deg: Annotated[float, msgspec.Meta(ge=-45.0, le=45.0)] = 0.0
    height_m: Annotated[float, msgspec.Meta(gt=0.1, le=100.0)] = 2.5
    noise_px: Annotated[float, msgspec.Meta(ge=0.0, le=50.0)] = 0.5
    heading_noise_deg: Annotated[float, msgspec.Meta(ge=0.0, le=45.0)] = 1.0
    drop_rate: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.0
    mirrored: bool = False
    marker_height_m: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.05
    marker_side_m: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.08

    def geometry(self) -> CameraGeometry:
        """The pinhole model of this camera."""
        return CameraGeometry(
            width=self.width, height=self.height, focal_px=self.focal_px,
            tilt_deg=self.tilt_deg, yaw_deg=self.yaw_deg, roll_deg=self.roll_deg,
            height_m=self.height_m, mirrored=self.mirrored,
        )  # fmt: skip


class RobotSection(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    id: Annotated[int, msgspec.Meta(ge=0, le=65535)]
    pose: tuple[float, float, float] | None = None  # workplane x (m), y (m), heading (rad)
    image_pose: tuple[float, float, float] | None = None  # px, px, image heading (rad)
    marker_id: Annotated[int, msgspec.Meta(ge=0, le=999)] | None = None
    jv0: Pos | None = None  # overrides model.jv0 for this robot
    jw0: Pos | None = None

    def __post_init__(self) -> None:
        if (self.pose is None) == (self.image_pose is None):
            raise ValueError("give exactly one of pose, image_pose")
        for v in self.pose or self.image_pose or ():
            if v != v or abs(v) > 1e6:
                raise ValueError("pose values must be finite")


class ObstacleSection(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    center: Point
    radius: Radius


class Scenario(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    name: Annotated[str, msgspec.Meta(min_length=1, max_length=200)]
    robots: Annotated[list[RobotSection], msgspec.Meta(min_length=1, max_length=256)]
    duration: Annotated[float, msgspec.Meta(gt=0.0, le=86400.0)] = 60.0
    dt: Annotated[float, msgspec.Meta(ge=0.001, le=1.0)] = 0.05
    seed: Annotated[int, msgspec.Meta(ge=0)] = 1
    settle: NonNeg = 20.0
    vision: Literal["ideal", "pixels"] = "ideal"
    detector: Literal["aruco", "colorbars"] = "aruco"
    substeps: Annotated[int, msgspec.Meta(ge=1, le=100)] = 4
    arrive_tol_px: Pos = 5.0
    camera: CameraSection = CameraSection()
    controller: Gains = Gains()  # the paper's second experiment
    model: Model = Model()
    estimator: JacobianEstimator = JacobianEstimator()
    avoidance: Avoidance = Avoidance()
    safety: Safety = Safety()
    tracking: Tracking = Tracking()
    dynamics: RobotDynamics = RobotDynamics()
    obstacles: list[ObstacleSection] = []
    missions: list[Mission] = []

    def __post_init__(self) -> None:
        ids = [r.id for r in self.robots]
        if len(set(ids)) != len(ids):
            raise ValueError("robots: ids must be unique")
        if self.settle >= self.duration:
            raise ValueError("settle must be shorter than duration")

    # -- the settings every driver of this scenario uses (one place, no retyped defaults) --

    def controller_params(self) -> ControllerParams:
        return ControllerParams(
            gains=self.controller, model=self.model, estimator=self.estimator,
            avoidance=self.avoidance, safety=self.safety,
        )  # fmt: skip

    def core_settings(self) -> CoreSettings:
        return CoreSettings(arrive_tol_px=self.arrive_tol_px, image_w_px=float(self.camera.width),
                            image_h_px=float(self.camera.height))  # fmt: skip

    def robot_setups(self) -> list[RobotSetup]:
        return [RobotSetup(r.id, r.jv0, r.jw0) for r in self.robots]

    def estimator_config(self, fps: float | None = None) -> EstimatorConfig:
        """The alpha-beta filters at ``fps`` (default: the scenario's rate). With the ideal
        camera the noise it adds is known; through pixels the detector's default applies."""
        dt = self.dt if fps is None else 1.0 / fps
        if self.vision == "ideal":
            return self.tracking.config(
                dt,
                pos_noise_px=max(self.camera.noise_px, 0.05),
                heading_noise_rad=max(math.radians(self.camera.heading_noise_deg), 1e-3),
            )
        return self.tracking.config(dt)

    @property
    def cameras(self) -> dict[str, tuple[int, int]]:
        """Image sizes by camera name (a scenario has one camera, ``cam0``)."""
        return {"cam0": (self.camera.width, self.camera.height)}

    def mission_list(self) -> list[Mission]:
        """The missions with their ids: ``m<i>`` (from 1) for those that give none."""
        return [
            m if m.id != "m" else msgspec.structs.replace(m, id=f"m{i + 1}")
            for i, m in enumerate(self.missions)
        ]


def check_scenario(scn: Scenario) -> Scenario:
    """The missions through the fleet's one validator (robots, camera, image bounds), and
    unique ids; BadInput names the field (``missions[0].trajectory.start: ...``)."""
    ids = [r.id for r in scn.robots]
    seen: set[str] = set()
    for i, m in enumerate(scn.mission_list()):
        if m.id in seen:
            raise BadInput(f"missions[{i}].id: mission {m.id!r} is used twice")
        seen.add(m.id)
        obstacles = [(*o.center, o.radius) for o in scn.obstacles]
        errors = check_mission(m, ids, scn.cameras, obstacles=obstacles)
        if errors:
            e = errors[0]
            more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
            raise BadInput(f"missions[{i}].{e.field}: {e.detail}{more}")
    return scn


def load_scenario(path: str | Path) -> Scenario:
    """Reads and validates a scenario file; :class:`BadInput` names the field."""
    return parse_scenario(read_input(path, str(path)), str(path))


def parse_scenario(data: bytes | str, origin: str = "<scenario>") -> Scenario:
    try:
        scn = msgspec.toml.decode(data, type=Scenario)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise BadInput(f"{origin}: {describe_validation_error(exc)}") from exc
    try:
        return check_scenario(scn)
    except BadInput as exc:
        raise BadInput(f"{origin}: {exc}") from exc
