"""Opening the one zenoh session of a process (docs/ARCHITECTURE.md).

Settings come from flags (``--mode``, ``--connect``, ``--listen``), optionally on top of a zenoh
config file that carries what flags should not (TLS certificates, user/password, access
control). Multicast scouting is off unless asked for: a lab network full of robots is not the
place for surprise peers, and tests must never find each other by accident. The session is a
context manager and is always closed; an open session with callback subscribers would keep
the interpreter from exiting.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import re
import socket
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import zenoh

from common.errors import BadInput
from common.keys import DEFAULT_SITE, check_chunk

if TYPE_CHECKING:
    from fleet.bus import QuietTrust
    from fleet.seal import Sealer

Mode = Literal["peer", "client", "router"]
DEFAULT_PORT = 7447
LOCAL_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"  # the embedded default: loopback only
LOOPBACK_ANY = "tcp/127.0.0.1:0"  # a peer's default listener: loopback, any free port
RETRY_MAX_S = 5.0  # a client waiting for its router retries at least this often
RETRY_LOG_EVERY_S = 30.0  # ... and says so in the log this often
KEYS_ENV = "CELLFLEET_KEYS"  # the site's public-key file, for the client commands' --keys

log = logging.getLogger("cellfleet.session")


class SessionError(RuntimeError):
    """The session could not be opened (nothing listening, bad certificate...): exit code 1."""


@dataclass(frozen=True)
class ZenohSettings:
    """Everything needed to open a session; ``config_file`` is applied first, flags on top."""

    mode: Mode | None = "peer"  # None: the config file's mode
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    multicast: bool = False
    site: str = DEFAULT_SITE
    extra: dict[str, object] = field(default_factory=dict)  # json5 path -> value, applied last
    # A client whose router is not reachable (yet) waits for it, retrying, instead of failing:
    # services started before their router (boot order, a router restart) just connect late.
    wait_for_router: bool = False

    def with_(self, **changes: object) -> ZenohSettings:
        return replace(self, **changes)


def embedded(port: int = DEFAULT_PORT, site: str = DEFAULT_SITE) -> ZenohSettings:
    """The demo's own session: a peer listening on loopback only, no scouting."""
    return ZenohSettings(mode="peer", listen=(f"tcp/127.0.0.1:{port}",), site=site)


def loopback(endpoint: str, *, listen: bool, site: str = DEFAULT_SITE) -> ZenohSettings:
    """Test settings: a peer listening on (or connecting to) one loopback endpoint.

    ``scouting/delay`` 0: with multicast off a peer otherwise waits up to 0.5 s in ``open``
    for scouted peers that cannot come; tests wait on liveliness/state instead.
    """
    ends = (endpoint,)
    return ZenohSettings(
        mode="peer",
        listen=ends if listen else (),
        connect=() if listen else ends,
        site=site,
        extra={"scouting/delay": 0},
    )


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A loopback endpoint on a currently free port (tests, ephemeral demos)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")


def check_endpoint(endpoint: object, label: str) -> str:
    """``proto/host:port`` for the IP transports (a zenoh endpoint otherwise only fails when
    the session opens); BadInput ``label: reason``. Other transports pass to zenoh as given."""
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise BadInput(f"{label}: {endpoint!r} is not an endpoint (e.g. tcp/127.0.0.1:7447)")
    proto, _, address = endpoint.partition("/")
    address = re.split(r"[?#]", address, maxsplit=1)[0]
    if proto not in _IP_PROTOCOLS:
        return endpoint
    host, sep, port = address.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise BadInput(f"{label}: {endpoint!r} is not {proto}/<host>:<port> with port 0..65535")
    return endpoint


def load_config_file(path: str, label: str = "--zenoh-config") -> zenoh.Config:
    """A zenoh JSON5 config file; BadInput (one line, ``label: reason``) if missing or bad."""
    p = Path(path)
    if not p.is_file():
        raise BadInput(f"{label}: no such file {path!r}")
    try:
        return zenoh.Config.from_file(str(p))
    except zenoh.ZError as exc:
        raise BadInput(f"{label}: {p}: {_clean(exc, located=True)}") from exc


def build_config(settings: ZenohSettings) -> zenoh.Config:
    """The zenoh Config for ``settings``; BadInput names a bad file or endpoint."""
    config = load_config_file(settings.config_file) if settings.config_file else zenoh.Config()
    mode = settings.mode or ("peer" if not settings.config_file else None)
    if mode is not None:
        _insert(config, "mode", mode, "--mode")
    if settings.connect:
        _insert(config, "connect/endpoints", list(settings.connect), "--connect")
    if settings.listen:
        _insert(config, "listen/endpoints", list(settings.listen), "--listen")
    elif not settings.config_file and mode == "peer":
        # zenoh's default listens on every interface; cellfleet's peers listen on loopback
        # (a random port, so peers of one host still mesh through gossip). Multi-host
        # peers pass --listen on the lab interface, or run as clients of a router.
        _insert(config, "listen/endpoints", [LOOPBACK_ANY], "--listen")
    _insert(config, "scouting/multicast/enabled", settings.multicast, "--multicast")
    for path_, value in settings.extra.items():
        _insert(config, path_, value, path_)
    return config


def _clean(exc: zenoh.ZError, *, located: bool = False) -> str:
    """zenoh's message on one line, without the Rust source locations or the caret art;
    ``located``: with the line and column (of a file; an inserted snippet's are noise)."""
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(exc))
    m = re.search(r'msg: "([^"]*)"', text)
    if m:
        where = located and re.search(r"line: (\d+), column: (\d+)", text)
        prefix = f"line {where.group(1)}, column {where.group(2)}: " if where else ""
        return prefix + m.group(1).strip()
    pest = re.search(r"-->\s*(\d+):(\d+).*?=\s*([^\n]+)", text, re.S)  # JSON5 syntax error
    if pest:
        return f"line {pest.group(1)}, column {pest.group(2)}: {pest.group(3).strip()}"
    return " ".join(text.split())


def _insert(config: zenoh.Config, path: str, value: object, label: str) -> None:
    try:
        config.insert_json5(path, json.dumps(value))
    except zenoh.ZError as exc:
        raise BadInput(f"{label}: {_clean(exc)}") from exc


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Opens a session; the caller closes it (prefer :func:`session`).

    With ``wait_for_router``, a router that cannot be reached is waited for (backoff up to
    ``RETRY_MAX_S``, a warning every ``RETRY_LOG_EVERY_S``); any other failure raises.
    """
    where = ", ".join(settings.connect or settings.listen) or "the configured endpoints"
    delay, started, logged = 0.25, time.monotonic(), -math.inf
    while True:
        config = build_config(settings)  # zenoh.open consumes it: a fresh one per attempt
        try:
            s = zenoh.open(config)
        except zenoh.ZError as exc:
            reason = _clean(exc)
            if not (settings.wait_for_router and reason.startswith("Unable to connect")):
                raise SessionError(
                    f"cannot open zenoh session ({settings.mode}, {where}): {reason}"
                ) from exc
            now = time.monotonic()
            if now - logged >= RETRY_LOG_EVERY_S:
                logged = now
                log.warning(
                    "no zenoh router reachable at %s (%.0f s so far); retrying every %.0f s "
                    "at most: start `cellfleet router` there or fix [zenoh] connect",
                    where, now - started, RETRY_MAX_S,
                )  # fmt: skip
            time.sleep(delay)
            delay = min(delay * 2.0, RETRY_MAX_S)
            continue
        if logged > -math.inf:
            log.warning("connected to the zenoh router at %s after %.1f s", where,
                        time.monotonic() - started)  # fmt: skip
        return s


@contextlib.contextmanager
def session(settings: ZenohSettings) -> Iterator[zenoh.Session]:
    """``with session(settings) as s:`` — the session is closed whatever happens."""
    s = open_session(settings)
    try:
        yield s
    finally:
        close(s)


def close(s: zenoh.Session) -> None:
    """Closes ``s`` once (closing twice is harmless)."""
    if not s.is_closed():
        s.close()


# ----------------------------------------------------------------------------------- argparse


def add_zenoh_args(
    parser: argparse.ArgumentParser, *, mode: Mode = "peer", keys: bool = False
) -> None:
    """Adds ``--connect``, ``--listen``, ``--zenoh-config``, ``--mode``, ``--multicast``,
    ``--site``; with ``keys`` (a client that reads the bus) also ``--keys``, which
    :func:`client_sealer` reads."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--zenoh-config",
        metavar="FILE",
        default=None,
        help="zenoh JSON5 config file (TLS, user/password, access control); "
        "flags given here override it",
    )
    group.add_argument(
        "--mode",
        choices=("peer", "client", "router"),
        default=None,
        help=f"zenoh mode (default {mode}, or the --zenoh-config file's)",
    )
    parser.set_defaults(zenoh_default_mode=mode)
    group.add_argument(
        "--multicast", action="store_true", help="enable multicast scouting (off by default)"
    )
    group.add_argument(
        "--site",
        default=DEFAULT_SITE,
        help=f"site name, the key prefix is cellfleet/<site> (default {DEFAULT_SITE})",
    )
    if keys:
        group.add_argument(
            "--keys",
            metavar="FILE",
            default=None,
            help=f"the site's public keys (site.pub of `cellfleet keys new`): show only what "
            f"the fleet's components signed (default ${KEYS_ENV}; `cellfleet demo` prints "
            "the line that sets it). Without keys, what is shown is unverified",
        )


def settings_from_args(
    args: argparse.Namespace, default_connect: Sequence[str] = ()
) -> ZenohSettings:
    """Settings from :func:`add_zenoh_args` flags; ``default_connect`` applies when neither
    ``--connect`` nor ``--zenoh-config`` says where to go (operator commands use loopback)."""
    try:
        site = check_chunk(args.site, "--site")
    except ValueError as exc:
        raise BadInput(str(exc)) from exc
    connect = tuple(args.connect)
    if not connect and not args.zenoh_config:
        connect = tuple(default_connect)
    mode = args.mode
    if mode is None and not args.zenoh_config:
        mode = getattr(args, "zenoh_default_mode", "peer")
    return ZenohSettings(
        mode=mode,
        connect=connect,
        listen=tuple(args.listen),
        config_file=args.zenoh_config,
        multicast=args.multicast,
        site=site,
    )


def client_sealer(args: argparse.Namespace, what: str = "what follows") -> Sealer | None:
    """The verify-only sealer of a client command (it can check seals, not make them): the
    public keys of ``--keys``, else of ``$CELLFLEET_KEYS``; a bad file is BadInput naming
    it (exit 2, before anything opens). Without keys: None, after one line on stderr saying
    that ``what`` is unverified."""
    path = getattr(args, "keys", None) or os.environ.get(KEYS_ENV) or None
    if path is None:
        print(f"cellfleet: no --keys: {what} is unverified (anyone on the bus could have "
              "said it)", file=sys.stderr, flush=True)  # fmt: skip
        return None
    from fleet.seal import Sealer, load_public_keys

    return Sealer(load_public_keys(path))


def client_trust(args: argparse.Namespace, site: str, what: str = "what follows") -> QuietTrust:
    """What a client command believes (:func:`client_sealer`'s keys): a
    :class:`~fleet.bus.QuietTrust` for ``get_sync(..., trust=)`` and ``screened``."""
    from common.keys import Keys
    from fleet.bus import QuietTrust

    return QuietTrust(Keys(site), client_sealer(args, what))
