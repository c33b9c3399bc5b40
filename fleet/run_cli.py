"""``cellfleet run --config FILE [--only COMPONENTS]``: production components in this process.

Components: ``world`` (simulated robots + camera, from the config's ``[sim]`` scenario),
``vision`` (camera source + detector + tracker -> poses), ``controller`` (every configured
robot), ``missions`` (the mission manager), ``radio`` (one gateway per ``[[radios]]``).
Without ``--only``: everything but ``world``. Each process joins the bus given by the
config's ``[zenoh]`` table or the flags; without either it is a client of the router on
``tcp/127.0.0.1:7447`` (deploy/INSTALL.md, one host), and a client waits for its router.
``--check`` validates the config and exits: 0, or 2 with the error on one line.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from collections.abc import Sequence
from importlib import resources
from pathlib import Path

COMPONENTS = ("world", "vision", "controller", "missions", "radio")
DEFAULT = ("vision", "controller", "missions", "radio")


def register(sub: argparse._SubParsersAction) -> None:
    from fleet.session import add_zenoh_args

    run = sub.add_parser(
        "run", help="run production components (connected to a router)", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    run.add_argument("--config", required=True, metavar="FILE", help="fleet config (TOML)")
    run.add_argument(
        "--only", metavar="COMPONENTS", default=None,
        help=f"comma-separated subset of {','.join(COMPONENTS)} (default: {','.join(DEFAULT)})",
    )  # fmt: skip
    run.add_argument(
        "--robots", metavar="IDS", default=None,
        help="comma-separated robot ids the controller drives (default: every robot of the "
             "config); run one controller per subset, each avoids the others' robots from "
             "their published poses",
    )  # fmt: skip
    run.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    run.add_argument(
        "--check", action="store_true",
        help="check the config (and zenoh settings) and exit: 0 OK, 2 the error on one line",
    )  # fmt: skip
    run.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    add_zenoh_args(run)
    run.set_defaults(func=_run)


def parse_only(text: str | None) -> list[str]:
    from common.errors import BadInput

    if text is None:
        return list(DEFAULT)
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in COMPONENTS]
    if unknown or not names:
        raise BadInput(f"--only: unknown component {unknown[0] if unknown else text!r} "
                       f"(choose from {', '.join(COMPONENTS)})")  # fmt: skip
    return names


def _run(args: argparse.Namespace) -> int:
    """Exit codes (deploy/INSTALL.md): 0 stopped as asked; 2 a configuration error, one line
    before anything opens (systemd does not restart it); 1 a runtime failure (restarted)."""
    from fleet.session import SessionError

    try:
        return _serve(args)
    except SessionError as exc:  # e.g. a listen port in use: one line, not a traceback
        print(f"cellfleet: error: {exc}", file=sys.stderr)
        return 1


def _serve(args: argparse.Namespace) -> int:
    from fleet.lifecycle import run_components

    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s: %(message)s")
    only = parse_only(args.only)
    cfg, settings = load_checked(args, only)  # bad config: exit 2 before anything opens
    robots = parse_robots(getattr(args, "robots", None), cfg)
    sealer = cfg.security.sealer(only)  # bad keys: exit 2 before anything opens
    if sealer is None:
        logging.getLogger("cellfleet.run").warning(
            "no [security] keys: messages are not signed, so any client on the bus can "
            "command robots (see docs/SECURITY.md)"
        )
    if args.check:
        where = ", ".join(settings.connect or settings.listen) or settings.config_file
        print(f"cellfleet: {args.config}: OK ({'+'.join(only)}; zenoh {settings.mode or 'from file'}"
              f" {where})")  # fmt: skip
        return 0
    client = settings.mode == "client"
    # The lifecycle takes over both signals once the session is open. Until then (a client
    # waits for its router in a blocking retry loop) a signal must stop it at once: asyncio's
    # own SIGINT handler would only cancel the main task, which does not yield while it
    # waits, so the first Ctrl-C would be swallowed (it installs none when one is set).
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _stop_before_start)
    return run_components(
        settings, lambda bus: build_components(bus, cfg, only, client=client, robots=robots),
        duration=args.duration,
        name="cellfleet-" + "+".join(only), sealer=sealer,
    )  # fmt: skip


def _stop_before_start(signum: int, frame: object) -> None:
    """SIGINT or SIGTERM while still waiting for the router: a requested stop, exit code 0
    (as after the lifecycle's first signal), said on one line."""
    logging.getLogger("cellfleet.run").info(
        "stopped (%s) while waiting for the router", signal.Signals(signum).name
    )
    raise SystemExit(0)


def parse_robots(text: str | None, cfg) -> list[int] | None:
    """``--robots``: ids of the config's ``[[robots]]`` (None: all of them)."""
    from common.errors import BadInput

    if text is None:
        return None
    known = {r.id for r in cfg.robots}
    ids: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        if not part.isdigit() or int(part) not in known:
            raise BadInput(f"--robots: {part!r} is not a robot id of the config's [[robots]] "
                           f"({', '.join(str(i) for i in sorted(known)) or 'none'})")  # fmt: skip
        ids.append(int(part))
    return ids


def load_checked(args: argparse.Namespace, only: Sequence[str]):
    """The config and the session settings, every check that needs no network or device
    done (zenoh endpoints and config file, scenario, radio capacity): BadInput otherwise,
    always ``FILE: field: reason`` on one line."""
    from common.errors import BadInput
    from common.keys import DEFAULT_SITE, check_chunk
    from fleet import config as fleet_config
    from fleet.session import build_config, check_endpoint, load_config_file

    cfg = fleet_config.load(args.config)
    for flag in ("connect", "listen"):
        for endpoint in getattr(args, flag):
            check_endpoint(endpoint, f"--{flag}")
    try:
        site = check_chunk(args.site, "--site") if args.site != DEFAULT_SITE else cfg.site
    except ValueError as exc:
        raise BadInput(str(exc)) from exc
    settings = cfg.zenoh.settings(
        site, mode=args.mode, connect=args.connect, listen=args.listen,
        config_file=args.zenoh_config, multicast=args.multicast,
    )  # fmt: skip
    if not args.zenoh_config and cfg.zenoh.config_file:
        load_config_file(cfg.zenoh.config_file, f"{args.config}: zenoh.config_file")
    build_config(settings)  # what zenoh itself refuses (the file's contents, the flags)
    if settings.mode == "peer" and not (settings.connect or settings.listen or settings.multicast):
        logging.getLogger("cellfleet.run").warning(
            "zenoh: a peer with no connect or listen endpoint and multicast off reaches no "
            "other process (one host: leave [zenoh] out and run `cellfleet router`)"
        )
    try:
        _check(cfg, only)
    except BadInput as exc:
        raise BadInput(f"{args.config}: {exc}") from exc
    return cfg, settings


def _check(cfg, only: Sequence[str]) -> None:
    from common.errors import BadInput
    from radio.scheduler import check_capacity

    if "world" in only:
        if cfg.sim.scenario is None:
            raise BadInput("sim.scenario: the world component needs a scenario (file or name)")
        load_sim_scenario(cfg.sim.scenario)
        if cfg.sim.radio and not cfg.sim.radio_url:
            raise BadInput("sim.radio_url: sim.radio = true needs the robots' side of the radio")
    for i, radio in enumerate(cfg.radios):
        robots = [r for r in cfg.robots if cfg.robot_radio(r) is radio]
        try:
            check_capacity(len(robots), radio.rate_hz, radio.baud)
        except BadInput as exc:
            raise BadInput(f"radios[{i}].{exc}") from exc
    if "radio" in only:
        if not cfg.radios:
            raise BadInput("radios: the radio component needs at least one [[radios]] entry")
        if not cfg.robots:
            raise BadInput("robots: no [[robots]] for the radio component to drive")
        for i, radio in enumerate(cfg.radios):
            if not any(cfg.robot_radio(r) is radio for r in cfg.robots):
                logging.getLogger("cellfleet.run").warning(
                    "radios[%d] (%s): no robot uses it; it is not opened", i, radio.name
                )


def load_sim_scenario(name: str):
    from common.errors import BadInput
    from sim.scenario import parse_scenario

    path = Path(name)
    if not path.exists():
        path = resources.files("sim.scenarios") / f"{name.removesuffix('.toml')}.toml"
        if not path.is_file():
            raise BadInput(f"sim.scenario: no such scenario {name!r}")
    return parse_scenario(path.read_bytes(), f"sim.scenario ({name})")


def build_components(
    bus, cfg, only: Sequence[str], *, client: bool = False, robots: Sequence[int] | None = None
) -> list:
    """The components named in ``only`` for config ``cfg``; ``client``: the session is a
    router's client (the radio then also stops every robot when no router is reachable);
    ``robots``: the subset the controller drives (its instance is named after it)."""
    from fleet.controller_service import ControllerService
    from fleet.mission_service import MissionService
    from fleet.vision_service import VisionService

    comps: list = []
    cam = cfg.camera
    if "world" in only:
        comps.append(_world(bus, cfg))
    if "missions" in only:
        comps.append(MissionService.from_config(bus, cfg))
    est = cfg.estimator_config()
    if "controller" in only:
        setups = [s for s in cfg.robot_setups() if robots is None or s.rid in robots]
        comps.append(
            ControllerService(
                bus, setups, cfg.controller_params(), measurement_gains=est.gains(),
                settings=cfg.core_settings(),
                instance="0" if robots is None else "r" + "-".join(str(r) for r in robots),
            )
        )
    if "radio" in only:
        comps.extend(_radios(bus, cfg, client))
    if "vision" in only:
        source = (
            "zenoh"
            if cam.source == "sim"
            else (int(cam.source) if cam.source.isdigit() else cam.source)
        )
        comps.append(
            VisionService(
                bus,
                {r.id: r.marker for r in cfg.robots},
                cam=cam.name,
                detector=cam.detector,
                fps=cam.fps,
                width=cam.width,
                height=cam.height,
                source=source,
                estimator=est,
                settings=cfg.core_settings(),  # the controllers' frame gate
            )
        )
    return comps


def _radios(bus, cfg, client: bool) -> list:
    from fleet.radio_service import RadioService

    out = []
    for radio in cfg.radios:
        addresses = {r.id: r.address for r in cfg.robots if cfg.robot_radio(r) is radio}
        if addresses:
            out.append(
                RadioService(
                    bus,
                    radio.name,
                    radio.url,
                    addresses,
                    baud=radio.baud,
                    rate_hz=radio.rate_hz,
                    fleet_frames=radio.fleet_frames,
                    batch_ms=radio.batch_ms,
                    watch_router=client,
                )
            )
    return out


def _world(bus, cfg):
    from common.errors import BadInput
    from fleet.world_service import WorldService
    from sim.world import SimWorld
    from vision.detect import marker_style

    scn = load_sim_scenario(cfg.sim.scenario)
    by_id = {r.id: r for r in scn.robots}
    missing = [r.id for r in cfg.robots if r.id not in by_id]
    if missing:
        raise BadInput(f"sim.scenario: robot {missing[0]} of the config is not in the scenario")
    world = SimWorld.from_scenario(
        scn, [by_id[r.id] for r in cfg.robots], marker_ids=[r.marker for r in cfg.robots],
        style=marker_style(cfg.camera.detector),
    )  # fmt: skip
    radio_kw = {}
    if cfg.sim.radio and cfg.sim.radio_url:
        radio_kw = {"radio_url": cfg.sim.radio_url,
                    "radio_addresses": {r.address: r.id for r in cfg.robots}}  # fmt: skip
    return WorldService(bus, world, cam=cfg.camera.name, fps=cfg.sim.fps, **radio_kw)
