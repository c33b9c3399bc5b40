"""The fleet config file (TOML): site, camera, robots, gains, avoidance, radios, zenoh.

Decoded with msgspec into typed structs: unknown keys are rejected, every number has a
range, and every error names its field (``robots[1].address: Expected int >= 0``). Checks
that span fields (unique ids, a robot's radio must exist) run after decoding and name the
field the same way. The controller's parameter structs are reused from ``control.params``
so a gain has one definition and one default.
"""

from __future__ import annotations

import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Literal

import msgspec

from common.errors import BadInput, describe_validation_error, read_input
from common.keys import DEFAULT_SITE, Name
from control.fleet_core import CoreSettings, RobotSetup
from control.missions import (
    DEFAULT_FAIL_AFTER_S,
    DEFAULT_FLEET_MISSIONS,
    DEFAULT_KEEP_FINISHED,
    DEFAULT_MAX_QUEUED,
    DEFAULT_SUBMIT_BURST,
    DEFAULT_SUBMIT_RATE_HZ,
)
from control.params import Avoidance, ControllerParams, Gains, JacobianEstimator, Model, Safety
from fleet.session import LOCAL_ENDPOINT, Mode, ZenohSettings, check_endpoint
from vision.estimation import EstimatorConfig, Tracking

Pos = Annotated[float, msgspec.Meta(gt=0.0, le=1e6)]


class _Cfg(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    pass


class CameraConfig(_Cfg):
    """One fixed camera: where frames come from and how they are searched for markers."""

    name: Name = "cam0"
    source: str = "0"  # cv2.VideoCapture index or URL, or "sim" (frames from the sim camera)
    detector: Literal["aruco", "colorbars"] = "aruco"  # marker kind; the ROI tracker always runs
    width: Annotated[int, msgspec.Meta(gt=0, le=16384)] = 1280  # px
    height: Annotated[int, msgspec.Meta(gt=0, le=16384)] = 720  # px
    fps: Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)] = 30.0
    mirrored: bool = False  # the feed is flipped (vision also detects it)


class RobotConfig(_Cfg):
    """A robot: its id on the bus, its radio address, its marker, its identified model."""

    id: Annotated[int, msgspec.Meta(ge=0, le=65535)]
    address: Annotated[int, msgspec.Meta(ge=0, le=255)]  # radio address
    marker: Annotated[int, msgspec.Meta(ge=0, le=4095)]  # ArUco marker id
    radio: Name | None = None  # radio name; None = the first [[radios]] entry
    T_v: Pos | None = None  # s, linear time constant (None: the [model] default)
    T_w: Pos | None = None  # s, rotational time constant (T_omega)
    jv0: Pos | None = None  # initial Ĵ_v, px/s per unit of u_+
    jw0: Pos | None = None  # initial Ĵ_omega, rad/s per unit of u_-

    def model(self, defaults: Model) -> Model:
        """The controller model of this robot: its own constants over the fleet defaults."""
        own = {
            k: getattr(self, k)
            for k in ("T_v", "T_w", "jv0", "jw0")
            if getattr(self, k) is not None
        }
        return msgspec.structs.replace(defaults, **own)


class RadioConfig(_Cfg):
    """A serial radio dongle (pyserial URL: /dev/ttyUSB0, socket://host:port, loop://)."""

    name: Name
    url: str
    baud: Annotated[int, msgspec.Meta(ge=1200, le=4_000_000)] = 115200
    rate_hz: Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)] = (
        40.0  # frames/s per robot, above the camera fps
    )
    # one broadcast frame per control step for every robot of this radio (protocol
    # extension 1); false for robots on firmware without it (radio/PROTOCOL.md 3.1)
    fleet_frames: bool = True
    batch_ms: Annotated[float, msgspec.Meta(ge=0.0, le=50.0)] = 2.0  # wait for a step's rest


class ZenohConfig(_Cfg):
    """How components reach each other; ``config_file`` carries TLS / auth / ACL.

    Nothing given (no table): a client of ``tcp/127.0.0.1:7447``, the local router's port,
    which is what the operator commands dial too, so one host needs no ``[zenoh]`` at all.
    """

    # None: the config_file's mode; without a file, peer if listen is given, else client
    mode: Literal["peer", "client", "router"] | None = None
    connect: list[str] = []  # a client without endpoints (or file) dials LOCAL_ENDPOINT
    listen: list[str] = []
    config_file: str | None = None
    multicast: bool = False

    def settings(
        self,
        site: str,
        *,
        mode: Mode | None = None,
        connect: Sequence[str] = (),
        listen: Sequence[str] = (),
        config_file: str | None = None,
        multicast: bool = False,
    ) -> ZenohSettings:
        """Session settings for ``fleet.session.session``; the keyword arguments are the
        command-line flags, which override the table. A client waits for its router."""
        config_file = config_file or self.config_file
        connect = tuple(connect) or tuple(self.connect)
        listen = tuple(listen) or tuple(self.listen)
        mode = mode or self.mode
        if mode is None and not config_file:
            mode = "peer" if listen else "client"
        if mode == "client" and not connect and not config_file:
            connect = (LOCAL_ENDPOINT,)
        return ZenohSettings(
            mode=mode,
            connect=connect,
            listen=listen,
            config_file=config_file,
            multicast=multicast or self.multicast,
            site=site,
            wait_for_router=True,
        )


class MissionsConfig(_Cfg):
    """The mission manager's limits (docs/ZENOH_API.md): a flood is answered, not queued."""

    fail_after_s: Pos = DEFAULT_FAIL_AFTER_S  # lost/error/silent this long fails a mission
    keep_finished: Annotated[int, msgspec.Meta(ge=0, le=100_000)] = DEFAULT_KEEP_FINISHED
    # missions waiting for their robots or start time; beyond: rejected "queue_full"
    max_queued: Annotated[int, msgspec.Meta(ge=0, le=10_000)] = DEFAULT_MAX_QUEUED
    # submissions from the bus (PUTs and queries), a global token bucket: "rate_limited"
    submit_rate_hz: Annotated[float, msgspec.Meta(gt=0.0, le=10_000.0)] = DEFAULT_SUBMIT_RATE_HZ
    submit_burst: Annotated[int, msgspec.Meta(ge=1, le=100_000)] = DEFAULT_SUBMIT_BURST
    # open missions listed in fleet/state (underway first); P/missions lists every one
    fleet_missions: Annotated[int, msgspec.Meta(ge=0, le=10_000)] = DEFAULT_FLEET_MISSIONS


class ObstacleConfig(_Cfg):
    """A static obstacle on the image (px), published latched on ``P/obstacle/<id>``."""

    id: Name
    center: tuple[
        Annotated[float, msgspec.Meta(ge=-1e5, le=1e5)],
        Annotated[float, msgspec.Meta(ge=-1e5, le=1e5)],
    ]
    radius: Pos


class SimConfig(_Cfg):
    """The simulated world (``cellfleet run --only world``): camera pose, robots' start poses
    and obstacles come from a scenario file (or a shipped scenario's name); its missions are
    not used — missions come from operators."""

    scenario: str | None = None
    fps: Annotated[float, msgspec.Meta(gt=0.0, le=120.0)] = 20.0
    radio: bool = False  # drive the simulated robots through the radio bytes (sim firmware)
    radio_url: str | None = None  # the robots' side of the radio (a pty or socket:// URL)


class SecurityConfig(_Cfg):
    """Message seals (docs/SECURITY.md): each component role signs with its own key, every
    host holds the site's public keys. Without ``keys`` nothing is sealed or checked, and any
    client on the bus can move robots."""

    keys: str | None = None  # the site's public-key file (`cellfleet keys new DIR`: DIR/site.pub)
    private_keys: str | None = None  # folder of the roles' <role>.key files (mode 0600)
    window_s: Annotated[float, msgspec.Meta(gt=0.0, le=30.0)] = 5.0  # clock skew allowed
    key_file: str | None = None  # the shared key of earlier releases: refused, with the fix

    def sealer(self, roles=()):
        """The :class:`fleet.seal.Sealer` of a process running ``roles``, or None without
        keys."""
        from common.errors import BadInput

        if self.key_file is not None:
            raise BadInput("security.key_file: one shared site key was replaced by a key per "
                           "role: run `cellfleet keys new DIR`, then set security.keys = "
                           '"DIR/site.pub" and security.private_keys = "DIR"')  # fmt: skip
        if self.keys is None:
            return None
        from fleet.seal import site_sealer

        return site_sealer(self.keys, self.private_keys, roles, window_s=self.window_s)


class FleetConfig(_Cfg):
    site: Name = DEFAULT_SITE
    camera: CameraConfig = CameraConfig()
    robots: list[RobotConfig] = []
    gains: Gains = Gains()
    model: Model = Model()
    estimator: JacobianEstimator = JacobianEstimator()
    avoidance: Avoidance = Avoidance()
    safety: Safety = Safety()
    tracking: Tracking = Tracking()
    radios: list[RadioConfig] = []
    zenoh: ZenohConfig = ZenohConfig()
    missions: MissionsConfig = MissionsConfig()
    sim: SimConfig = SimConfig()
    obstacles: list[ObstacleConfig] = []
    security: SecurityConfig = SecurityConfig()

    def zenoh_settings(self) -> ZenohSettings:
        return self.zenoh.settings(self.site)

    # -- the settings the components use (one place, as a scenario's) -----------------

    def controller_params(self) -> ControllerParams:
        return ControllerParams(
            gains=self.gains, model=self.model, estimator=self.estimator,
            avoidance=self.avoidance, safety=self.safety,
        )  # fmt: skip

    def robot_setups(self) -> list[RobotSetup]:
        return [RobotSetup(r.id, r.jv0, r.jw0) for r in self.robots]

    def core_settings(self) -> CoreSettings:
        """The fleet core's rules; the camera's picture bounds where robots may drive."""
        return CoreSettings(image_w_px=float(self.camera.width),
                            image_h_px=float(self.camera.height))  # fmt: skip

    def estimator_config(self) -> EstimatorConfig:
        """The alpha-beta filters at the camera's rate (vision and the controllers' match)."""
        return self.tracking.config(1.0 / self.camera.fps)

    def robot(self, rid: int) -> RobotConfig:
        for r in self.robots:
            if r.id == rid:
                return r
        raise KeyError(rid)

    def robot_radio(self, robot: RobotConfig) -> RadioConfig | None:
        name = robot.radio or (self.radios[0].name if self.radios else None)
        return next((r for r in self.radios if r.name == name), None)


def _dupes(items: list[object]) -> int | None:
    seen: set[object] = set()
    for i, item in enumerate(items):
        if item in seen:
            return i
        seen.add(item)
    return None


def check(cfg: FleetConfig) -> FleetConfig:
    """Cross-field checks; BadInput names the field."""
    for attr in ("id", "marker"):
        i = _dupes([getattr(r, attr) for r in cfg.robots])
        if i is not None:
            raise BadInput(f"robots[{i}].{attr}: {getattr(cfg.robots[i], attr)} is used twice")
    i = _dupes([r.name for r in cfg.radios])
    if i is not None:
        raise BadInput(f"radios[{i}].name: {cfg.radios[i].name!r} is used twice")
    names = {r.name for r in cfg.radios}
    for i, robot in enumerate(cfg.robots):
        if robot.radio is not None and robot.radio not in names:
            raise BadInput(f"robots[{i}].radio: no radio named {robot.radio!r}")
    i = _dupes(
        [(cfg.robot_radio(r).name if cfg.robot_radio(r) else None, r.address) for r in cfg.robots]
    )
    if i is not None:
        raise BadInput(f"robots[{i}].address: {cfg.robots[i].address} is used twice on its radio")
    for attr in ("connect", "listen"):
        for i, endpoint in enumerate(getattr(cfg.zenoh, attr)):
            check_endpoint(endpoint, f"zenoh.{attr}[{i}]")
    return cfg


def parse(text: str | bytes, source: str = "config") -> FleetConfig:
    """Decodes TOML text; BadInput (``field: reason``) on any error."""
    try:
        cfg = msgspec.toml.decode(text, type=FleetConfig)
    except msgspec.ValidationError as exc:
        raise BadInput(f"{source}: {describe_validation_error(exc)}") from exc
    except (msgspec.DecodeError, tomllib.TOMLDecodeError) as exc:
        raise BadInput(f"{source}: not valid TOML: {exc}") from exc
    try:
        return check(cfg)
    except BadInput as exc:
        raise BadInput(f"{source}: {exc}") from exc


def load(path: str | Path) -> FleetConfig:
    """Reads and validates a fleet config file."""
    return parse(read_input(path, "--config"), str(path))
