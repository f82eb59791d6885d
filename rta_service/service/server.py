"""``RTAServer``: the service as ``rta-service serve`` runs it, a host inside a Zenoh transport.

The decisions are the :class:`~rta_service.service.host.ServiceHost`'s; the
:class:`~rta_service.service.zenoh_transport.ZenohTransport` carries them; the
keys come from :mod:`~rta_service.service.keyexpr`. This module only composes
the two and keeps the start/stop order (warm up, declare, join the replica
election last; leave it first, session last). ``READY`` is printed once the
election has settled: its line says the replica's role (``replica``).
"""

from __future__ import annotations

import json
import sys
import threading

from rta_service.service.config import ServiceConfig
from rta_service.service.host import ServiceHost
from rta_service.service.keyexpr import ServiceKeys
from rta_service.service.scenario import Scenario
from rta_service.service.zenoh_transport import ZenohTransport


class RTAServer:
    """Serves one filter per agent of a scenario over Zenoh.

    Building it builds the filters (a bad scenario or filter option raises here,
    before any Zenoh session); :meth:`start` warms them up and opens the session.
    """

    def __init__(self, scenario: Scenario, cfg: ServiceConfig):
        self.scenario = scenario
        self.cfg = cfg
        self.keys = ServiceKeys(cfg.name)
        self.prefix = self.keys.prefix
        self.host = ServiceHost(scenario, cfg)
        self.agent_names = self.host.agent_names
        self.transport = ZenohTransport(self.host, self.keys, cfg.zenoh)
        self._closed = threading.Event()

    def status(self) -> dict:
        return self.host.status()

    def start(self):
        """Warm the filters up and open the transport; a failure stops what was started and is raised."""
        try:
            if self.cfg.warmup:
                self.host.warmup()
            self.transport.open()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self):
        """Withdraw the token first, then everything else; idempotent."""
        if self._closed.is_set():
            return
        self._closed.set()
        self.transport.close()  # stops the host's watchdog too (the transport started it)

    def describe(self) -> dict:
        return {"service": self.cfg.name, "scenario": str(getattr(self.scenario, "name", "?")), "agents": self.agent_names,
                "mode": self.cfg.zenoh.mode, "listen": self.cfg.zenoh.listen, "connect": self.cfg.zenoh.connect,
                "key_prefix": self.prefix, "replica": self.transport.replica()}

    def __enter__(self) -> "RTAServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def serve_forever(server: RTAServer, stop_event: threading.Event) -> None:
    server.start()
    print("READY " + json.dumps(server.describe()), flush=True)
    try:
        while not stop_event.wait(0.2):
            pass
    finally:
        server.stop()
        print("STOPPED", flush=True)
        sys.stdout.flush()
