"""A Zenoh router in a Python process (``rta-service router``).

No ``zenohd`` binary is needed: a session opened with ``mode: "router"``
routes for the clients and peers that connect to it. Its link lease
(``--lease-ms``, default ``config.DEFAULT_LEASE_MS``) is how long the replicas
and clients behind it take to notice that the router itself stopped; each
replica's own lease is how long the router takes to notice that replica
(docs/operations.md).
"""

from __future__ import annotations

import json
import threading

from rta_service.service.config import DEFAULT_LEASE_MS, apply_lease, zenoh_file_config

DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7446"


def router_config(listen: list[str], connect: list[str] | None = None, multicast_scouting: bool = False,
                  lease_ms: int = DEFAULT_LEASE_MS, config_file: str | None = None):
    """The router's ``zenoh.Config``: ``config_file`` (a Zenoh json5 file: access control, TLS,
    users; docs/deploy.md) as the base, these keys over it."""
    import zenoh

    c = zenoh_file_config("--zenoh-config", config_file) if config_file else zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    apply_lease(c, lease_ms)
    return c


def run_router(listen: list[str], connect: list[str], stop_event: threading.Event, multicast_scouting: bool = False,
               lease_ms: int = DEFAULT_LEASE_MS, config_file: str | None = None) -> None:
    import zenoh

    session = zenoh.open(router_config(listen, connect, multicast_scouting, lease_ms, config_file))
    try:
        print("READY " + json.dumps({"router": str(session.zid()), "listen": listen, "connect": connect,
                                     "lease_ms": lease_ms}), flush=True)
        while not stop_event.wait(0.2):
            pass
    finally:
        session.close()
        print("STOPPED", flush=True)
