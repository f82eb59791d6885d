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
    if args.scenario:
        cfg.scenario = args.scenario
    if cfg.scenario is None:
        raise ConfigError("scenario", "no scenario: give --scenario or [scenario] name/factory in the config")
    if args.service_name is not None:
        cfg.name = flags.service_name("--service-name", args.service_name)
    if args.filter_kind:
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
    return cfg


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
            raise ConfigError("scenario", str(exc)) from None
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


def router_options(args) -> RouterOptions:
    """``router``'s options from its flags (raises ConfigError naming the flag)."""
    from rta_service.service.router import DEFAULT_ROUTER_LISTEN

    lease = flags.lease_ms("--lease-ms", args.lease_ms)
    return RouterOptions(flags.endpoints("--listen", args.listen) or [DEFAULT_ROUTER_LISTEN],
                         flags.endpoints("--connect", args.connect) or [],
                         DEFAULT_LEASE_MS if lease is None else lease)


def router_main(options: RouterOptions, stop: threading.Event | None = None) -> int:
    """Route on ``options.listen`` (and to ``options.connect``) until ``stop`` is set (default: until
    SIGINT/SIGTERM)."""
    from rta_service.service.router import run_router

    if stop is None:
        stop = threading.Event()
        _install_signals(stop)
    try:
        run_router(options.listen, options.connect, stop, lease_ms=options.lease_ms)
    except Exception as exc:  # noqa: BLE001
        print(f"rta-service router: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    return 0


def add_commands(subparsers) -> None:
    p = subparsers.add_parser("serve", help="serve RTA filters over Zenoh",
                              description="Serve one safety filter per agent of a scenario over Zenoh (protocol: docs/protocol.md).")
    p.add_argument("--scenario", help="registered scenario name, or 'package.module:function' returning a scenario")
    p.add_argument("--config", help="TOML config file (see rta_service/service/config.py)")
    flags.add_service_name(p)
    flags.add_filter_kind(p, default=None, registered_only=False)
    p.add_argument("--agents", help="comma-separated subset of the scenario's agents to serve")
    p.add_argument("--deadline", type=float, help="state deadline in seconds for the streaming watchdog (all agents)")
    p.add_argument("--part-deadline", dest="part_deadline", action="append", metavar="PART=SECONDS",
                   help="deadline of one state part (an agent's slice, or 'shared') used by every decision (repeatable)")
    p.add_argument("--watchdog-period", dest="watchdog_period", type=float, help="watchdog check period in seconds")
    flags.add_zenoh(p, listen_help=f"Zenoh listen endpoint (default {DEFAULT_LISTEN})",
                    connect_help="Zenoh peer/router endpoint to connect to", mode=True, no_listen=True)
    flags.add_lease(p, default_text=f"[zenoh] lease_ms, else {DEFAULT_LEASE_MS}")
    p.add_argument("--zenoh-config", dest="zenoh_config", metavar="FILE",
                   help="Zenoh json5 config file as the base (TLS, user/password, access_control; docs/deploy.md); "
                        "the endpoints, mode and lease given here or in [zenoh] are set over it")
    p.add_argument("--no-warmup", dest="no_warmup", action="store_true", help="skip compiling the filters at start-up")
    p.add_argument("--log-level", dest="log_level", default="warning")
    p.set_defaults(func=flags.command(configured, main))

    r = subparsers.add_parser("router", help="run a Zenoh router in this Python process")
    flags.add_zenoh(r, listen_help="listen endpoint (default tcp/127.0.0.1:7446)",
                    connect_help="other routers to connect to")
    flags.add_lease(r)
    r.set_defaults(func=flags.command(router_options, router_main))
