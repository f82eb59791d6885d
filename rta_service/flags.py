"""The command-line flags every command shares, defined once (as the zenoh-python examples' common helper).

One name per option in every command: ``--filter-kind`` (``serve``,
``simulate``, ``verify``, ``cosim``), ``--service-name`` (the ``<svc>`` in
``rta/<svc>/...``: ``serve``, ``cosim``, ``demo``), ``--listen`` /
``--connect`` (Zenoh endpoints, repeatable or comma-separated) and
``--zenoh-mode`` (``peer`` or ``client``), ``--lease-ms`` (the Zenoh link lease:
``serve``, ``router``). The choices come from
:mod:`rta_service.registry`, so a registered kind or scenario is accepted
everywhere. Each command module turns its parsed flags into an options object
and calls its ``main(options)``; nothing below the parser reads ``argparse``.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any, Callable

from rta_service import registry
from rta_service.service.config import (DEFAULT_LEASE_MS, DEFAULT_LISTEN, LEASE_MS_RANGE, SPIN_US_RANGE, ConfigError,
                                        check_endpoint, check_lease_ms, check_service_name, check_spin_us)

DEFAULT_FILTER_KIND = "explicit_asif"


def add_filter_kind(p: argparse.ArgumentParser, *, default: str | None = DEFAULT_FILTER_KIND,
                    registered_only: bool = True, help_extra: str = "") -> None:
    """``--filter-kind``; ``registered_only=False`` leaves the check to the scenario (``serve``: a scenario
    loaded by ``module:function`` may offer kinds of its own)."""
    kinds = registry.filter_kinds()
    shown = f"default {default}" if default else "default: the configuration's, else explicit_asif"
    p.add_argument("--filter-kind", dest="filter_kind", default=default, metavar="KIND",
                   choices=kinds if registered_only else None,
                   help=f"filter kind ({', '.join(kinds)}{', or one the scenario offers' if not registered_only else ''}; "
                        f"{shown}){help_extra}")


def add_scenario(p: argparse.ArgumentParser, *, positional: bool = False, tag: str | None = None,
                 default: str | None = None, help_extra: str = "") -> None:
    """The scenario, from the registry (those with ``tag``, if given)."""
    names = registry.scenario_names(tag)
    text = f"registered scenario ({', '.join(names)}){help_extra}"
    if positional:
        p.add_argument("scenario", choices=names, metavar="SCENARIO", help=text)
    else:
        p.add_argument("--scenario", default=default, choices=names, metavar="SCENARIO",
                       help=text + (f"; default {default}" if default else ""))


def add_service_name(p: argparse.ArgumentParser, *, default: str | None = None) -> None:
    p.add_argument("--service-name", dest="service_name", default=default, metavar="NAME",
                   help=f"service name, the <svc> in rta/<svc>/... (default {default or 'rta'})")


def add_zenoh(p: argparse.ArgumentParser, *, listen_help: str, connect_help: str, mode: bool = False,
              no_listen: bool = False) -> None:
    """``--listen``, ``--connect`` (repeatable, comma-separated) and optionally ``--zenoh-mode``, ``--no-listen``."""
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help=f"{listen_help} (repeatable or comma-separated)")
    if no_listen:
        p.add_argument("--no-listen", dest="no_listen", action="store_true", help="listen on nothing (connect only)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help=f"{connect_help} (repeatable or comma-separated)")
    if mode:
        p.add_argument("--zenoh-mode", dest="zenoh_mode", choices=("peer", "client"),
                       help="Zenoh mode (default peer; client needs --connect to a router)")


def add_lease(p: argparse.ArgumentParser, *, default_text: str = f"{DEFAULT_LEASE_MS}") -> None:
    """``--lease-ms``, read as text and checked by :func:`lease_ms` (a bad value is a ConfigError naming the flag)."""
    lo, hi = LEASE_MS_RANGE
    p.add_argument("--lease-ms", dest="lease_ms", metavar="MS",
                   help=f"Zenoh link lease this process announces, in ms ({lo} to {hi}; default {default_text}): "
                        "a peer drops it after this long without hearing from it (stopped, hung, cut off)")


def lease_ms(flag: str, value: str | None) -> int | None:
    """The ``--lease-ms`` value as an integer, checked; ``None`` when the flag is absent."""
    if value is None:
        return None
    text = value.strip()
    if not (text.isascii() and text.isdigit()):
        raise ConfigError(flag, f"must be an integer number of milliseconds, got {value!r}")
    return check_lease_ms(flag, int(text))


def add_spin_us(p: argparse.ArgumentParser) -> None:
    """``--spin-us`` (``[service] spin_us``, the low-latency option), read as text and checked by :func:`spin_us`."""
    lo, hi = SPIN_US_RANGE
    p.add_argument("--spin-us", dest="spin_us", metavar="US",
                   help=f"low latency for fast loops: the deciding thread busy-polls this many µs for the next query "
                        f"before it blocks ({lo} to {hi}; 1500 for 1 kHz; about a core busy while the loop runs; "
                        f"default: [service] spin_us, else 0, off)")


def spin_us(flag: str, value: str | None) -> int | None:
    """The ``--spin-us`` value as an integer, checked; ``None`` when the flag is absent."""
    if value is None:
        return None
    text = value.strip()
    if not (text.isascii() and text.isdigit()):
        raise ConfigError(flag, f"must be an integer number of microseconds, got {value!r}")
    return check_spin_us(flag, int(text))


def endpoints(flag: str, values: list[str] | None) -> list[str] | None:
    """The endpoints of a repeatable, comma-separated flag, each checked; ``None`` when the flag is absent."""
    if values is None:
        return None
    out = []
    for value in values:
        for part in value.split(","):
            if part.strip():
                out.append(check_endpoint(flag, part.strip()))
    return out


def service_name(flag: str, value: str | None, default: str = "rta") -> str:
    return default if value is None else check_service_name(flag, value)


def command(options_from_args: Callable[[argparse.Namespace], Any], main: Callable[[Any], int],
            usage_status: int = 2) -> Callable[[argparse.Namespace], int]:
    """The argparse entry of ``main(options)``: flags that do not make valid options (a ``ValueError``,
    e.g. a ``ConfigError`` naming the flag) are a usage error, printed as ``rta-service <command>: ...``."""

    def run(args: argparse.Namespace) -> int:
        try:
            opts = options_from_args(args)
        except ValueError as exc:
            print(f"rta-service {args.command}: {exc}", file=sys.stderr)
            return usage_status
        return main(opts)

    return run


__all__ = ["DEFAULT_FILTER_KIND", "DEFAULT_LISTEN", "ConfigError", "add_filter_kind", "add_lease", "add_scenario",
           "add_service_name", "add_spin_us", "add_zenoh", "command", "endpoints", "lease_ms", "service_name", "spin_us"]
