"""``rta-service serve`` and ``rta-service router``.

Options given on the command line override the config file.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
from dataclasses import dataclass

from rta_service import flags
from rta_service.service.config import DEFAULT_LEASE_MS, DEFAULT_LISTEN, ConfigError, ServiceConfig


def _install_signals(stop: threading.Event) -> None:
    def handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def build_config(args) -> ServiceConfig:
    from rta_service.service import config as C

    cfg = C.load(args.config) if args.config else ServiceConfig()
    factory = getattr(args, "filter_factory", None)
    if factory and args.scenario:
        raise ConfigError("--filter", "give either --scenario or --filter (a filter factory), not both")
    was_factory = cfg.filter_kind == C.FILTER_FACTORY_KIND
    if args.scenario:
        cfg.scenario = args.scenario
        if was_factory:  # the config's [filter] factory is replaced by a scenario: its kind and options go too
            cfg.filter_kind, cfg.scenario_options = "explicit_asif", {}
    if factory:
        if ":" not in factory:
            raise ConfigError("--filter", f"must be 'package.module:function', got {factory!r}")
        if args.filter_kind:
            raise ConfigError("--filter-kind", "the factory's filters are served as they are: give no --filter-kind")
        if not was_factory:  # a [scenario]'s options are not the factory's keyword arguments
            cfg.scenario_options, cfg.filter_options = {}, {}
        cfg.scenario, cfg.filter_kind = C.FILTER_FACTORY_PREFIX + factory, C.FILTER_FACTORY_KIND
    if cfg.scenario is None:
        raise ConfigError("scenario", "no scenario: give --scenario, --filter, or [scenario] name/factory or "
                                      "[filter] factory in the config")
    if args.service_name is not None:
        cfg.name = flags.service_name("--service-name", args.service_name)
    if args.filter_kind:
        if cfg.filter_kind == C.FILTER_FACTORY_KIND:
            raise ConfigError("--filter-kind", "the config's [filter] factory's filters are served as they are: "
                                               "give no --filter-kind")
        cfg.filter_kind = args.filter_kind
    if args.agents:
        cfg.agents = [a for a in args.agents.split(",") if a]
    if args.deadline is not None:
        if not args.deadline > 0:
            raise ConfigError("--deadline", "must be > 0")
        cfg.deadline = args.deadline
    for item in getattr(args, "part_deadline", None) or []:
        part, sep, val = item.partition("=")
        try:
            secs = float(val)
        except ValueError:
            secs = float("nan")
        if not sep or not part or not secs > 0 or secs == float("inf"):
            raise ConfigError("--part-deadline", f"must be PART=SECONDS with SECONDS > 0, got {item!r}")
        cfg.part_deadlines[part] = secs
    if args.zenoh_mode:
        cfg.zenoh.mode = args.zenoh_mode
    listen = flags.endpoints("--listen", args.listen)
    if listen is not None:
        cfg.zenoh.listen = listen
    connect = flags.endpoints("--connect", args.connect)
    if connect is not None:
        cfg.zenoh.connect = connect
    if args.no_listen:
        cfg.zenoh.listen = []
    lease = flags.lease_ms("--lease-ms", args.lease_ms)
    if lease is not None:
        cfg.zenoh.lease_ms = lease
    if getattr(args, "zenoh_config", None):
        cfg.zenoh.config_file = args.zenoh_config
    if cfg.zenoh.config_file:  # read now: a missing or invalid file is a usage error before anything starts
        C.zenoh_file_config("--zenoh-config" if getattr(args, "zenoh_config", None) else "zenoh.config_file",
                            cfg.zenoh.config_file)
    if args.no_warmup:
        cfg.warmup = False
    if args.watchdog_period is not None:
        cfg.watchdog_period = args.watchdog_period
    spin = flags.spin_us("--spin-us", getattr(args, "spin_us", None))
    if spin is not None:
        cfg.spin_us = spin
    audit_flags(args, cfg)
    return cfg


_AUDIT_FLAGS = {"max_bytes": "--audit-max-bytes", "keep": "--audit-keep", "flush_records": "--audit-flush-records",
                "flush_ms": "--audit-flush-ms"}


def audit_flags(args, cfg: ServiceConfig) -> None:
    """``--audit-log`` and its settings over ``[audit]`` (each checked, a bad one names its flag)."""
    from rta_service.service.config import check_audit_int

    if getattr(args, "audit_log", None):
        cfg.audit.path = args.audit_log
    for name, flag in _AUDIT_FLAGS.items():
        v = getattr(args, "audit_" + name, None)
        if v is not None:
            setattr(cfg.audit, name, check_audit_int(flag, name, v))


def _add_audit_flags(p) -> None:
    p.add_argument("--audit-log", dest="audit_log", metavar="PATH",
                   help="append every decision to this rotating audit log (docs/audit.md; default: [audit] path, else off)")
    p.add_argument("--audit-max-bytes", dest="audit_max_bytes", type=int, metavar="N", help="rotate at this file size")
    p.add_argument("--audit-keep", dest="audit_keep", type=int, metavar="N", help="audit files kept, the current one included")
    p.add_argument("--audit-flush-records", dest="audit_flush_records", type=int, metavar="N",
                   help="write a block once this many records are pending")
    p.add_argument("--audit-flush-ms", dest="audit_flush_ms", type=int, metavar="MS",
                   help="write a block at least this often (ms)")


def _replay_options(args):
    from rta_service.service.replay import ReplayOptions

    return ReplayOptions(list(args.logs), bool(args.json))


def _replay_main(options) -> int:
    from rta_service.service.replay import main as replay_main

    return replay_main(options)


def configured(args) -> ServiceConfig:
    """Logging set up, and the configuration ``serve``'s flags give (raises ConfigError)."""
    logging.basicConfig(level=getattr(logging, args.log_level.upper(), logging.WARNING), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return build_config(args)


def main(cfg: ServiceConfig, stop: threading.Event | None = None) -> int:
    """Serve ``cfg`` until ``stop`` is set (default: until SIGINT/SIGTERM). Returns the exit status."""
    if stop is None:
        stop = threading.Event()
        _install_signals(stop)
    try:
        from rta_service.service.scenario import ScenarioError, load_scenario

        try:
            scenario = load_scenario(cfg.scenario, cfg.scenario_options)
        except ScenarioError as exc:
            from rta_service.service.config import FILTER_FACTORY_PREFIX

            raise ConfigError("filter.factory" if cfg.scenario.startswith(FILTER_FACTORY_PREFIX) else "scenario",
                              str(exc)) from None
        from rta_service.service.server import RTAServer, serve_forever

        try:
            server = RTAServer(scenario, cfg)
        except ConfigError:
            raise
        except (TypeError, ValueError) as exc:
            raise ConfigError("filter", f"cannot build the filters: {exc}") from None
    except ConfigError as exc:
        print(f"rta-service serve: {exc}", file=sys.stderr)
        return 2
    if cfg.zenoh.mode == "peer" and not cfg.zenoh.listen and not cfg.zenoh.connect:
        print("rta-service serve: warning: peer mode with neither listen nor connect endpoints", file=sys.stderr)
    try:
        serve_forever(server, stop)
    except Exception as exc:  # noqa: BLE001
        print(f"rta-service serve: {type(exc).__name__}: {exc}", file=sys.stderr)
        server.stop()
        return 1
    return 0


@dataclass(frozen=True)
class RouterOptions:
    """What ``rta-service router`` runs: its endpoints and the link lease it announces."""

    listen: list[str]
    connect: list[str]
    lease_ms: int = DEFAULT_LEASE_MS
    zenoh_config: str | None = None  # a Zenoh json5 file as the base (access control, TLS; docs/deploy.md)


def router_options(args) -> RouterOptions:
    """``router``'s options from its flags (raises ConfigError naming the flag)."""
    from rta_service.service.router import DEFAULT_ROUTER_LISTEN

    lease = flags.lease_ms("--lease-ms", args.lease_ms)
    if args.zenoh_config:
        from rta_service.service.config import zenoh_file_config

        zenoh_file_config("--zenoh-config", args.zenoh_config)  # read and checked now: a bad file is a usage error
    return RouterOptions(flags.endpoints("--listen", args.listen) or [DEFAULT_ROUTER_LISTEN],
                         flags.endpoints("--connect", args.connect) or [],
                         DEFAULT_LEASE_MS if lease is None else lease, args.zenoh_config)


def router_main(options: RouterOptions, stop: threading.Event | None = None) -> int:
    """Route on ``options.listen`` (and to ``options.connect``) until ``stop`` is set (default: until
    SIGINT/SIGTERM)."""
    from rta_service.service.router import run_router

    if stop is None:
        stop = threading.Event()
        _install_signals(stop)
    try:
        run_router(options.listen, options.connect, stop, lease_ms=options.lease_ms, config_file=options.zenoh_config)
    except Exception as exc:  # noqa: BLE001
        print(f"rta-service router: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    return 0


def add_commands(subparsers) -> None:
    p = subparsers.add_parser("serve", help="serve RTA filters over Zenoh",
                              description="Serve one safety filter per agent of a scenario over Zenoh (protocol: docs/protocol.md).")
    p.add_argument("--scenario", help="registered scenario name, or 'package.module:function' returning a scenario")
    p.add_argument("--filter", dest="filter_factory", metavar="MODULE:FUNCTION",
                   help="serve your own filters: 'package.module:function' returning a filter, a mapping agent -> "
                        "filter, a TeamFilter or a ServedFilters (docs/tutorial.md); instead of --scenario")
    p.add_argument("--config", help="TOML config file (see rta_service/service/config.py)")
    flags.add_service_name(p)
    flags.add_filter_kind(p, default=None, registered_only=False)
    p.add_argument("--agents", help="comma-separated subset of the scenario's agents to serve")
    p.add_argument("--deadline", type=float, help="state deadline in seconds for the streaming watchdog (all agents)")
    p.add_argument("--part-deadline", dest="part_deadline", action="append", metavar="PART=SECONDS",
                   help="deadline of one state part (an agent's slice, or 'shared') used by every decision (repeatable)")
    p.add_argument("--watchdog-period", dest="watchdog_period", type=float, help="watchdog check period in seconds")
    flags.add_spin_us(p)
    flags.add_zenoh(p, listen_help=f"Zenoh listen endpoint (default {DEFAULT_LISTEN})",
                    connect_help="Zenoh peer/router endpoint to connect to", mode=True, no_listen=True)
    flags.add_lease(p, default_text=f"[zenoh] lease_ms, else {DEFAULT_LEASE_MS}")
    p.add_argument("--zenoh-config", dest="zenoh_config", metavar="FILE",
                   help="Zenoh json5 config file as the base (TLS, user/password, access_control; docs/deploy.md); "
                        "the endpoints, mode and lease given here or in [zenoh] are set over it")
    p.add_argument("--no-warmup", dest="no_warmup", action="store_true", help="skip compiling the filters at start-up")
    p.add_argument("--log-level", dest="log_level", default="warning")
    _add_audit_flags(p)
    p.set_defaults(func=flags.command(configured, main))

    rp = subparsers.add_parser("replay", help="recompute every decision of an audit log and report any that differ",
                               description="Rebuild the filters from an audit log's header and recompute every decision "
                                           "(docs/audit.md). Exit 0: all bit-identical; 1: a difference or missing "
                                           "records; 2: a bad or corrupt log.")
    rp.add_argument("logs", nargs="+", metavar="LOG", help="audit log files (a rotated set in any order)")
    rp.add_argument("--json", action="store_true", help="print the report as one JSON object")
    rp.set_defaults(func=flags.command(_replay_options, _replay_main))

    r = subparsers.add_parser("router", help="run a Zenoh router in this Python process")
    flags.add_zenoh(r, listen_help="listen endpoint (default tcp/127.0.0.1:7446)",
                    connect_help="other routers to connect to")
    flags.add_lease(r)
    r.add_argument("--zenoh-config", dest="zenoh_config", metavar="FILE",
                   help="a Zenoh json5 config file as the router's base (access control, TLS, users; docs/deploy.md)")
    r.set_defaults(func=flags.command(router_options, router_main))
