"""The ``cellfleet`` command line (README).

Each command group lives in its own module with a ``register(subparsers)`` function; this
file only assembles them, so a command's imports (zenoh, OpenCV, matplotlib) are paid only
when it runs. Exit codes: 0 success, 2 bad input (one line naming what is wrong), 1 runtime
failure.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from common.errors import BadInput

# Modules that contribute sub-commands, each with ``register(subparsers)``.
COMMAND_MODULES = [
    "sim.cli",  # sim run
    "fleet.bench_cli",  # bench NAME
    "fleet.demo_cli",  # demo
    "fleet.ops_cli",  # router, mission, status
    "fleet.run_cli",  # run --config FILE --only COMPONENTS
    "fleet.record_cli",  # record FILE.mcap, plot FILE.mcap --out DIR
    "fleet.dashboard_cli",  # dashboard
    "fleet.keys_cli",  # keys new DIR
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cellfleet",
        description="Drive a fleet of differential-drive robots from one uncalibrated camera.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except BadInput as exc:
        print(f"cellfleet: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
