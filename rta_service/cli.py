"""The ``rta-service`` command line.

Each area registers its own sub-commands: a module listed in
``_COMMAND_MODULES`` exposes ``add_commands(subparsers)`` which adds parsers
whose ``func`` default is called with the parsed arguments and returns an
exit code. Modules are imported only when the CLI starts, and a module that
fails to import is reported, not hidden.
"""

from __future__ import annotations

import argparse
import importlib
import sys

_COMMAND_MODULES = [
    "rta_service.example",
    "rta_service.sim.cli",
    "rta_service.analysis.cli",
    "rta_service.service.cli",
    "rta_service.service.health",
    "rta_service.fmu.cli",
    "rta_service.cosim.cli",
    "rta_service.demo",
    "rta_mavlink.vehicle_cli",
    "rta_mavlink.bridge_cli",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rta-service", description="Run-time assurance safety filters and service.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name or name.startswith(str(exc.name) + "."):
                continue  # area not installed in this build
            raise
        module.add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
