"""``cellfleet dashboard``: the web dashboard as its own zenoh client.

It joins the site (a client of ``--connect``, default the demo's or the local router's
``tcp/127.0.0.1:7447``) and serves the page on ``http://127.0.0.1:8080/``: the live camera
picture with every robot, its trail, reference point and planned path, the obstacles and
their avoidance rings, the fleet and mission tables. An operator draws paths on the picture
for the selected robots, cancels missions and stops the fleet; an observer only watches.
The role is the zenoh user's (``--zenoh-config`` with ``transport.auth.usrpwd.user``:
``observer`` gives a read-only page), or ``--read-only``. The page has no login of its own:
it listens on loopback unless ``--host`` says otherwise, and whoever reaches it acts with
the dashboard's zenoh user. It answers only requests for its own names (127.0.0.1,
localhost, ``--host``, each ``--allow-host``; any other gets 421, a guard against DNS
rebinding) and opens a socket only for its own page (another site's page gets 403).
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from fleet.session import add_zenoh_args

    p = sub.add_parser(
        "dashboard", help="the web dashboard (camera picture, fleet, missions, stop-all)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    p.add_argument("--port", type=int, default=8080, help="HTTP port (default 8080; 0: any)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1: this machine only)")  # fmt: skip
    p.add_argument("--read-only", action="store_true", help="an observer's page: no actions")
    add_allow_host_arg(p)
    add_zenoh_args(p, mode="client", keys=True)
    p.set_defaults(func=_run)


def add_allow_host_arg(parser: argparse.ArgumentParser) -> None:
    """``--allow-host NAME``, repeatable (``cellfleet dashboard`` and ``cellfleet demo``)."""
    parser.add_argument(
        "--allow-host", action="append", default=[], metavar="NAME",
        help="also answer requests for NAME, a name or address this machine is reached by "
        "(e.g. its LAN name, with --host 0.0.0.0); repeatable. 127.0.0.1, localhost and "
        "--host are always answered; a request naming any other host gets 421 and the "
        "page's socket opens only for http://<an answered name>:<port>",
    )  # fmt: skip


def zenoh_user(settings) -> str | None:
    """The user a session opened with ``settings`` logs in as
    (``transport/auth/usrpwd/user``, from the config file or an override), if any."""
    import json

    from fleet.session import build_config

    try:
        user = json.loads(build_config(settings).get_json("transport/auth/usrpwd/user"))
    except Exception:  # no such entry: no user
        return None
    return user if isinstance(user, str) else None


def _run(args: argparse.Namespace) -> int:
    from common.errors import BadInput
    from fleet.dashboard.server import Dashboard, served_hosts
    from fleet.lifecycle import run_components
    from fleet.session import LOCAL_ENDPOINT, client_sealer, settings_from_args

    if not 0 <= args.port <= 65535:
        raise BadInput("--port: must be 0..65535")
    served_hosts(args.host, args.allow_host)  # a bad --allow-host before any session
    settings = settings_from_args(args, default_connect=(LOCAL_ENDPOINT,))
    read_only = args.read_only or zenoh_user(settings) == "observer"
    # verify-only: the bus drops what the site's keys do not vouch for, before the page
    sealer = client_sealer(args, "what the dashboard shows")
    return run_components(
        settings,
        lambda bus: [Dashboard(bus, host=args.host, port=args.port, read_only=read_only,
                               allow_hosts=args.allow_host)],
        grace_s=1.0, name="dashboard", sealer=sealer,
    )  # fmt: skip
