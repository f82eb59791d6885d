"""``rta-mavlink-bridge`` and ``rta-service bridge mavlink``: flags → :class:`RunOptions` → :func:`main`.

::

    rta-service serve --config svc.toml --listen tcp/127.0.0.1:7447
    rta-mavlink-bridge --offboard udpout:127.0.0.1:14541 --autopilot udpin:127.0.0.1:14540 \\
        --agent uav1 --service-config svc.toml --connect tcp/127.0.0.1:7447

Prints ``rta-mavlink-bridge ready agent=… offboard=… autopilot=…`` once it
bridges, runs until SIGINT/SIGTERM (or ``--duration``), then prints
``rta-mavlink-bridge done {json counters}``. Exit status 0, 1 (failed while
running), 2 (bad flags, an unreadable key or config, a service that does not
fit, a fence that differs from the vehicle's).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from dataclasses import dataclass

from rta_mavlink.mavlink_io import LinkSpec

# Building the parser (``--help``, a bad flag) imports nothing of ``rta_service``, whose ``__init__``
# imports JAX (about 2 s): the flags' checks, ``ConfigError`` and ``BridgeOptions`` (whose decider
# imports the service's client) are imported where the parsed flags are read. Bridging still
# imports JAX, through the client (rta_service's package ``__init__``).
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
PROG = "rta-mavlink-bridge"
# --lease-ms as rta_service.flags.add_lease shows it (LEASE_MS_RANGE, DEFAULT_LEASE_MS of rta_service.service.config;
# tests/test_bridge_cli_light.py checks both flags read as flags.py defines them)
_LEASE_MS_TEXT = "100 to 600000; default 1000"


@dataclass(frozen=True)
class RunOptions:
    """What one run does: bridge (``write_service_config`` None) or write the fence's service config."""

    bridge: "BridgeOptions"  # noqa: F821 - rta_mavlink.bridge.BridgeOptions (imported where it is built)
    service_config: str | None = None  # the service's TOML: its [scenario] options (k_v, fence, ...)
    fence: str = "config"  # "config", or "vehicle": download it and refuse to bridge if it differs
    write_service_config: str | None = None  # download the fence, write this service config, exit
    n_vehicles: int = 1  # the scenario's vehicle count in a written config
    duration: float | None = None
    log_level: str = "warning"


def _positive(flag: str, value: float | None, default: float) -> float:
    from rta_service.service.config import ConfigError

    if value is None:
        return default
    if not (value > 0 and value != float("inf")):
        raise ConfigError(flag, f"must be a positive number of seconds (or Hz), got {value!r}")
    return float(value)


def scenario_options(path: str | None) -> dict:
    """The ``[scenario] options`` of a service configuration (empty without one); the scenario must be the
    multirotor."""
    if path is None:
        return {}
    from rta_service.service import config as C
    from rta_service.service.config import ConfigError

    cfg = C.load(path)
    if cfg.scenario not in (None, "multirotor", "rta_service.zoo.multirotor:make"):
        raise ConfigError("--service-config", f"{path!r} serves scenario {cfg.scenario!r}: the bridge speaks the "
                                              "multirotor scenario ([scenario] name = \"multirotor\")")
    return dict(cfg.scenario_options)


def options_from_args(args: argparse.Namespace) -> RunOptions:
    """The options the flags give (raises ConfigError naming the flag)."""
    from rta_service import flags
    from rta_service.service.config import ConfigError

    from rta_mavlink.bridge import BridgeOptions

    if not args.autopilot:
        raise ConfigError("--autopilot", "give the autopilot's endpoint, e.g. udpin:127.0.0.1:14540")
    if not args.offboard and not args.write_service_config:
        raise ConfigError("--offboard", "give the offboard controller's endpoint, e.g. udpout:127.0.0.1:14541")
    opts = scenario_options(args.service_config)
    k_v = float(opts.get("k_v", 2.0))
    if not k_v > 0:
        raise ConfigError("--service-config", f"scenario option k_v must be > 0, got {k_v!r}")
    connect = flags.endpoints("--connect", args.connect) or [DEFAULT_CONNECT]
    lease = flags.lease_ms("--lease-ms", args.lease_ms)
    bridge = BridgeOptions(
        offboard=LinkSpec("offboard", args.offboard or "udpout:127.0.0.1:9", args.offboard_key,
                          not args.offboard_allow_unsigned),
        autopilot=LinkSpec("autopilot", args.autopilot, args.autopilot_key, not args.autopilot_allow_unsigned),
        agent=args.agent, service=flags.service_name("--service-name", args.service_name), connect=tuple(connect),
        zenoh_mode=args.zenoh_mode or "peer", lease_ms=1000 if lease is None else lease, k_v=k_v,
        rate=_positive("--rate", args.rate, 50.0), deadline=_positive("--deadline", args.deadline, 0.1),
        offboard_timeout=_positive("--offboard-timeout", args.offboard_timeout, 0.5),
        state_timeout=_positive("--state-timeout", args.state_timeout, 0.2),
        scenario_options=opts, zenoh_config=args.zenoh_config, pass_estimates=args.pass_estimates)
    if args.zenoh_config:
        from rta_service.service.config import zenoh_file_config

        zenoh_file_config("--zenoh-config", args.zenoh_config)  # read and checked now: a bad file is a usage error
    if args.fence == "vehicle" and not args.service_config:
        raise ConfigError("--fence", "vehicle: give --service-config too (the fence the service enforces, to compare)")
    if args.n_vehicles < 1:
        raise ConfigError("--n-vehicles", f"must be ≥ 1, got {args.n_vehicles}")
    return RunOptions(bridge, args.service_config, args.fence, args.write_service_config, args.n_vehicles,
                      None if args.duration is None else _positive("--duration", args.duration, 1.0), args.log_level)


def add_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--offboard", metavar="URL", help="the offboard controller's side (pymavlink: udpin:HOST:PORT, "
                                                     "udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, DEVICE,BAUD)")
    p.add_argument("--autopilot", metavar="URL", help="the autopilot's side (same forms)")
    p.add_argument("--agent", default="uav1", help="this vehicle's agent in the service's scenario (default uav1)")
    p.add_argument("--service-config", dest="service_config", metavar="TOML",
                   help="the service's config file: its [scenario] options (k_v, fence, keep-outs) are the bridge's")
    p.add_argument("--fence", choices=("config", "vehicle"), default="config",
                   help="config (default): the fence of --service-config; vehicle: download the vehicle's fence at "
                        "start-up and refuse to bridge unless it equals the service's")
    p.add_argument("--write-service-config", dest="write_service_config", metavar="TOML",
                   help="download the vehicle's fence and home, write a service config for them, and exit")
    p.add_argument("--n-vehicles", dest="n_vehicles", type=int, default=1,
                   help="vehicles in the scenario of a written config (default 1)")
    p.add_argument("--service-name", dest="service_name", default=None, metavar="NAME",
                   help="service name, the <svc> in rta/<svc>/... (default rta)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"the service's Zenoh endpoint (default {DEFAULT_CONNECT}; repeatable or comma-separated)")
    p.add_argument("--zenoh-mode", dest="zenoh_mode", choices=("peer", "client"),
                   help="Zenoh mode (default peer; client: --connect is a router)")
    p.add_argument("--lease-ms", dest="lease_ms", metavar="MS",
                   help=f"Zenoh link lease this process announces, in ms ({_LEASE_MS_TEXT}): "
                        "a peer drops it after this long without hearing from it (stopped, hung, cut off)")
    p.add_argument("--zenoh-config", dest="zenoh_config", metavar="FILE",
                   help="a Zenoh json5 config file as the base of the bridge's session (user/password, TLS; docs/deploy.md)")
    for side in ("offboard", "autopilot"):
        p.add_argument(f"--{side}-key", dest=f"{side}_key", metavar="FILE",
                       help=f"sign the {side} link with this key (64 hex digits or 32 bytes) and require signed messages on it")
        p.add_argument(f"--{side}-allow-unsigned", dest=f"{side}_allow_unsigned", action="store_true",
                       help=f"with --{side}-key: sign, but also accept unsigned messages")
    p.add_argument("--rate", type=float, help="setpoints per second sent to the autopilot at least (default 50)")
    p.add_argument("--deadline", type=float, help="a decision later than this holds, in s (default 0.1)")
    p.add_argument("--offboard-timeout", dest="offboard_timeout", type=float,
                   help="no setpoint for this long holds, in s (default 0.5)")
    p.add_argument("--state-timeout", dest="state_timeout", type=float,
                   help="no LOCAL_POSITION_NED for this long holds, in s (default 0.2)")
    p.add_argument("--pass-estimates", dest="pass_estimates", action="store_true",
                   help="forward external estimates (VISION_POSITION_ESTIMATE, ODOMETRY, GPS_INPUT, ...) from the "
                        "offboard side: for a trusted source only (docs/mavlink.md)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: run until a signal)")
    p.add_argument("--log-level", dest="log_level", default="warning")


def _write_config(run: RunOptions, link) -> int:
    from rta_mavlink import fence, fence_download

    items, home = fence_download.download(link, run.bridge.component)
    fence_opts = fence.fence_options(items, home)
    options = {**{k: v for k, v in run.bridge.scenario_options.items() if k not in fence_download.FENCE_KEYS},
               **fence_opts, "n_vehicles": run.n_vehicles}
    text = fence_download.service_config_text(options, header=f"written by {PROG} from the fence of "
                                                              f"{run.bridge.autopilot.url} (home {home})")
    with open(run.write_service_config, "w") as fh:
        fh.write(text)
    print(f"{PROG} wrote {run.write_service_config} fence_items={len(items)} home={home}", flush=True)
    return 0


def main(run: RunOptions, stop: threading.Event | None = None) -> int:
    """Bridge until ``stop`` (default: SIGINT/SIGTERM) or ``duration``; or write the fence's config."""
    logging.basicConfig(level=getattr(logging, run.log_level.upper(), logging.WARNING), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from rta_service.service.config import ConfigError

    from rta_mavlink import fence_download, geometry
    from rta_mavlink.bridge import Bridge
    from rta_mavlink.decider import ServiceDecider, ServiceMismatch
    from rta_mavlink.mavlink_io import Link, LinkError, read_key

    if stop is None:
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    o = run.bridge
    try:
        for spec in (o.offboard, o.autopilot):  # an unreadable key is said before any connection is tried
            if spec.key_file:
                read_key(spec.key_file, f"--{spec.name}-key")
        if run.write_service_config:
            link = Link(o.autopilot)
            try:
                return _write_config(run, link)
            finally:
                link.close()
        if run.fence == "vehicle":
            from rta_mavlink import fence

            link = Link(o.autopilot)
            try:
                items, home = fence_download.download(link, o.component)
            finally:
                link.close()
            why = fence_download.fence_mismatch(fence.fence_options(items, home), o.scenario_options)
            if why is not None:
                print(f"{PROG}: the vehicle's fence is not the service's ({why}): write the service config from it "
                      f"with --write-service-config and restart the service", file=sys.stderr)
                return 2
        decider = ServiceDecider(o.agent, list(o.connect), o.service, o.zenoh_mode, o.lease_ms, o.ready_timeout,
                                 o.zenoh_config)
        try:
            bridge = Bridge(o, decider, geometry.path_checker(o.scenario_options))
        except Exception:
            decider.close()
            raise
    except (LinkError, ServiceMismatch, ConfigError, fence_download.FenceError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - the service unreachable, a socket refused: said, not a traceback
        print(f"{PROG}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    end = None if run.duration is None else time.monotonic() + run.duration
    with bridge:
        print(f"{PROG} ready agent={o.agent} offboard={o.offboard.url} autopilot={o.autopilot.url} "
              f"fence={geometry.fence_summary(o.scenario_options)!r}", flush=True)
        while not stop.is_set() and bridge.running and (end is None or time.monotonic() < end):
            stop.wait(0.1)
        failed = not bridge.running and not stop.is_set() and (end is None or time.monotonic() < end)
    print(f"{PROG} done {json.dumps(summary(bridge))}", flush=True)
    return 1 if failed else 0


def summary(bridge) -> dict:
    """The counters as plain data."""
    c = bridge.counters
    lat = sorted(c.latency_us)
    pct = (lambda q: lat[min(len(lat) - 1, int(q * len(lat)))] if lat else None)
    return {"forwarded": dict(c.forwarded), "setpoints": c.setpoints, "decisions": c.decisions, "passed": c.passed,
            "interventions": c.interventions, "replaced": c.replaced, "holds": c.holds,
            "hold_reasons": dict(c.hold_reasons), "refused": dict(c.refused), "fallbacks": dict(c.fallbacks),
            "statustexts": [t for _, t in c.statustexts][-50:], "latency_us": {"n": len(lat), "p50": pct(0.5), "p99": pct(0.99)},
            "service_us_p50": sorted(c.service_us)[len(c.service_us) // 2] if c.service_us else None,
            "rejected": {"offboard": bridge.offboard.rejected, "autopilot": bridge.autopilot.rejected}}


def _command(args: argparse.Namespace) -> int:
    try:
        run = options_from_args(args)
    except ValueError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    return main(run)


def add_commands(subparsers) -> None:
    """``rta-service bridge mavlink`` (listed in ``rta_service/cli.py``)."""
    b = subparsers.add_parser("bridge", help="bridges between the RTA service and vehicles (mavlink)",
                              description="Bridges that put the RTA service between a controller and a vehicle.")
    sub = b.add_subparsers(dest="bridge", metavar="BRIDGE")
    m = sub.add_parser("mavlink", help="a MAVLink 2 proxy that filters offboard setpoints (docs/mavlink.md)",
                       description=__doc__.split("\n\n")[0])
    add_flags(m)
    m.set_defaults(func=_command)
    b.set_defaults(func=lambda args: (b.print_help(), 2)[1])


def console_main(argv: list[str] | None = None) -> int:
    """The ``rta-mavlink-bridge`` console script."""
    p = argparse.ArgumentParser(prog=PROG, description="A MAVLink 2 proxy between an offboard controller and an "
                                                       "autopilot that filters setpoints through the RTA service "
                                                       "(docs/mavlink.md).")
    add_flags(p)
    return _command(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(console_main())

