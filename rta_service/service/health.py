"""``rta-service health``: exit 0 when the service answers its status queryable, 1 otherwise.

The container health check (docker/Dockerfile, compose.yaml). It opens its own Zenoh session
(the same ``[zenoh]`` settings and ``--zenoh-config`` file a client of the deployment uses: TLS,
user/password), waits for the liveliness token ``rta/<svc>/alive``, queries ``rta/<svc>/status``
with target ALL and takes every reply. It fails closed: no token, no reply, a reply that is not
protocol version 1 or serves no agent, one whose ``replica.healthy`` is false (it cannot decide:
its deciding thread gave up, docs/operations.md), or (with ``--zid``) no reply from *that* instance, is
unhealthy. ``--zid`` matters behind a router: two replicas share the key, so a status reply from
the other one must not make a dead replica look healthy; each replica gets its own Zenoh id
(``id`` in its json5 file) and its health check names it.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass

from rta_service import flags
from rta_service.service.config import ConfigError, ZenohSettings, zenoh_config, zenoh_file_config

DEFAULT_TIMEOUT = 3.0


@dataclass(frozen=True)
class HealthOptions:
    settings: ZenohSettings
    service: str = "rta"
    zid: str | None = None
    timeout: float = DEFAULT_TIMEOUT


class Unhealthy(Exception):
    """Why the check failed (printed on stderr)."""


def check(options: HealthOptions) -> dict:
    """The status reply that makes the service healthy; raises Unhealthy naming what was missing."""
    import zenoh

    from rta_service.service.client import RTAClient, RTAError

    try:
        session = zenoh.open(zenoh_config(options.settings))
    except Exception as exc:  # noqa: BLE001 - zenoh's open error (no router, refused TLS/credentials)
        raise Unhealthy(f"cannot open a Zenoh session to {options.settings.connect}: {exc}") from None
    try:
        client = RTAClient(session=session, service=options.service, timeout=options.timeout)
        try:
            client.wait_ready(options.timeout)
            replies = client.status_all(options.timeout)
        except RTAError as exc:
            raise Unhealthy(f"service {options.service!r}: {type(exc).__name__}: {exc}") from None
        finally:
            client.close()
    finally:
        session.close()
    broken = []
    for status in replies:
        instance = status.get("instance") or {}
        if options.zid is not None and instance.get("zid") != options.zid:
            continue
        if status.get("protocol_version") != 1 or not status.get("agents"):
            raise Unhealthy(f"status reply of {instance.get('zid')!r} is not a serving v1 service: "
                            f"protocol_version={status.get('protocol_version')!r}, agents={status.get('agents')!r}")
        replica = status.get("replica") or {}
        if replica.get("healthy") is False:  # it cannot decide (its deciding thread gave up); another replica may
            broken.append(f"{instance.get('zid')!r} reports healthy: false ({replica.get('decide_error')})")
            continue
        return status
    if broken:
        raise Unhealthy("no replica that can decide: " + "; ".join(broken))
    seen = [(s.get("instance") or {}).get("zid") for s in replies]
    raise Unhealthy(f"no status reply from instance {options.zid!r} (replies from {seen})")


def main(options: HealthOptions) -> int:
    try:
        status = check(options)
    except Unhealthy as exc:
        print(f"rta-service health: unhealthy: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({"healthy": True, "service": status.get("service"), "instance": status.get("instance"),
                      "agents": status.get("agents"), "uptime_s": status.get("uptime_s")}), flush=True)
    return 0


def health_options(args) -> HealthOptions:
    """The options from ``health``'s flags (raises ConfigError naming the bad flag)."""
    if not args.timeout > 0 or args.timeout == float("inf"):
        raise ConfigError("--timeout", f"must be a positive number of seconds, got {args.timeout!r}")
    connect = flags.endpoints("--connect", args.connect) or []
    if not connect:
        raise ConfigError("--connect", "give the endpoint of the service (peer) or router (client mode)")
    if args.zenoh_config:
        zenoh_file_config("--zenoh-config", args.zenoh_config)
    mode = args.zenoh_mode or "peer"
    # a client-side session: it listens on nothing and waits for its router no longer than the check
    settings = ZenohSettings(mode=mode, listen=[], connect=connect, connect_timeout_ms=int(args.timeout * 1000),
                             config_file=args.zenoh_config)
    if mode == "peer":
        settings.extra = {"listen/endpoints": []}
    return HealthOptions(settings, flags.service_name("--service-name", args.service_name), args.zid, args.timeout)


def add_commands(subparsers) -> None:
    p = subparsers.add_parser("health", help="exit 0 when the service answers its status query (a container health check)",
                              description="Query rta/<svc>/status; exit 0 when a v1 service answers (with --zid: "
                                          "that instance), 1 otherwise (docs/deploy.md).")
    flags.add_service_name(p)
    # --connect and --zenoh-mode as every command names them (flags.add_zenoh), but no --listen: a check listens on nothing
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="endpoint of the service (peer) or router (client mode) (repeatable or comma-separated)")
    p.add_argument("--zenoh-mode", dest="zenoh_mode", choices=("peer", "client"),
                   help="Zenoh mode (default peer; client: --connect names a router)")
    p.add_argument("--zenoh-config", dest="zenoh_config", metavar="FILE",
                   help="Zenoh json5 config file as the base (TLS, user/password; docs/deploy.md)")
    p.add_argument("--zid", metavar="ID", help="healthy only if the instance with this Zenoh id answers (a replica's "
                                               "own check behind a router)")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT, help=f"seconds for each step (default {DEFAULT_TIMEOUT})")
    # a usage error is unhealthy too: Docker reads exit 1 as unhealthy (2 is reserved)
    p.set_defaults(func=flags.command(health_options, main, usage_status=1))
