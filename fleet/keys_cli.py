"""``cellfleet keys new DIR``: a site's signing keys, one per component role, and the file of
their public keys that every host and operator gets (docs/SECURITY.md)."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    keys = subparsers.add_parser(
        "keys", help="make a site's signing keys", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    sub = keys.add_subparsers(dest="keys_command", metavar="COMMAND", required=True)
    new = sub.add_parser(
        "new", help="one private key per role (mode 0600) and the public-key file",
        description="Writes DIR/<role>.key for vision, controller, missions, radio and world "
        "(mode 0600; copy each only to the hosts that run that role) and DIR/site.pub, the "
        "public keys every host and operator verifies with. Never overwrites a key.",
    )  # fmt: skip
    new.add_argument("dir", type=Path, metavar="DIR", help="an empty or new folder")
    new.set_defaults(func=cmd_new)


def cmd_new(args: argparse.Namespace) -> int:
    from fleet.seal import SIGNING_ROLES, new_site_keys

    public = new_site_keys(args.dir)
    print(f"cellfleet keys: {', '.join(f'{r}.key' for r in SIGNING_ROLES)} and {public.name} "
          f"in {args.dir}")  # fmt: skip
    print("components ([security] of fleet.toml, each host only its roles' .key files):")
    print(f'  keys = "{public}"\n  private_keys = "{public.parent}"')
    print(f"operators and dashboards: --keys {public}  (or CELLFLEET_KEYS={public})")
    return 0
