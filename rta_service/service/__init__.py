"""The RTA service: safety filters served over Eclipse Zenoh.

Design: **host = logic, transport = Zenoh, keyexpr = names.**

- ``host`` (:class:`~rta_service.service.host.ServiceHost`): every decision:
  the per-agent filters (``agent``), the seq/t rules, the state assembly and
  the watchdog (``streams``), the fail-safe commands (``fail_safe``), the
  counters and the status. It takes payload bytes and returns reply bytes, and
  imports no transport, so it is driven and tested without any Zenoh session.
- ``zenoh_transport``: one transport around the host: a Zenoh session (a
  context manager) with the queryables, subscribers, publishers and the
  liveliness token, delegating every payload to the host.
- ``keyexpr``: every ``rta/<svc>/...`` key, built and parsed in one place, for
  the service and the client alike.
- ``server`` (:class:`~rta_service.service.server.RTAServer`, ``serve_forever``):
  host + Zenoh transport, as ``rta-service serve`` runs them.

A future transport (e.g. a MAVLink bridge) is another module beside
``zenoh_transport``: it decodes its messages into the protocol's requests,
calls the host's ``handle_filter`` / ``handle_state`` / ``handle_desired``, and
implements :class:`~rta_service.service.host.Outlet` for the safe commands the
host publishes on its own (see :mod:`rta_service.service.host`).

The other modules: ``replica`` (the election: only the leading replica decides), ``audit`` and
``audit_format`` (the decision audit log), ``replay`` (``rta-service replay``), ``protocol`` (pure message codecs and validation, shared by
service and client), ``layout`` (the status reply's state layout), ``config`` (TOML configuration), ``scenario`` (the
scenario protocol the service needs), ``client`` (the Python client,
:class:`~rta_service.service.client.RTAClient`), ``router`` (a Python Zenoh
router), ``cli`` (``serve`` and ``router`` commands), ``demo`` (a small
scenario for tests and demos).
"""

from rta_service.service.protocol import PROTOCOL_VERSION, ProtocolError

__all__ = ["PROTOCOL_VERSION", "ProtocolError"]
