"""``rta-service fmu ...`` sub-commands."""

from __future__ import annotations

import argparse
import sys


def _build(args: argparse.Namespace) -> int:
    from .build import build_fmu
    from .errors import FMUError, FMUVersionUnavailableError

    try:
        path = build_fmu(args.out, fmi_version=args.fmi_version, model=args.model, force=args.force)
    except FMUError as exc:
        msg = exc.cli_message() if isinstance(exc, FMUVersionUnavailableError) else str(exc)
        print(f"rta-service fmu build: {type(exc).__name__}: {msg}", file=sys.stderr)
        return 2
    print(path)
    return 0


def add_commands(subparsers) -> None:
    p = subparsers.add_parser("fmu", help="FMU tools (build the bundled plant FMUs)")
    sub = p.add_subparsers(dest="fmu_command", metavar="FMU_COMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    b = sub.add_parser("build", help="compile a bundled source FMU and print the .fmu path")
    b.add_argument("--out", default=None, help="output folder (default: the user cache dir)")
    b.add_argument("--model", default="cwh", help="model folder under fmu/ (default: cwh), or the PATH of a model folder elsewhere "
                        "(C sources + modelDescription.xml for FMI 2.0 / modelDescription3.xml for FMI 3.0)")
    b.add_argument("--fmi-version", default="2.0", choices=["2.0", "3.0"],
                   help="FMI version: 2.0 (default; <model>.fmu) or 3.0 (<model>-fmi3.fmu, models with modelDescription3.xml)")
    b.add_argument("--force", action="store_true", help="rebuild even if the cached archive is up to date")
    b.set_defaults(func=_build)
