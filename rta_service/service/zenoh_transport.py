"""Zenoh as one transport around the :class:`~rta_service.service.host.ServiceHost`.

The transport declares the service's keys (:mod:`~rta_service.service.keyexpr`)
on one Zenoh session, hands every payload that arrives to the host, and sends
back what the host returns; it decides nothing itself. It is also the host's
:class:`~rta_service.service.host.Outlet` (the ``safe`` publishers and the
``error`` puts). Use it with ``with``::

    with ZenohTransport(host, ServiceKeys("rta"), cfg.zenoh):
        ...  # serving

Order: the session is opened first and closed last; the liveliness token is
declared last (its presence means every declaration is in place) and withdrawn
first. The declarations are undone in reverse order by one
:class:`contextlib.ExitStack`, whose bottom entry is the session itself
(``zenoh.Session`` is a context manager). No exception leaves a Zenoh callback.

Wildcards: a query or sample on a key expression with a wildcard chunk (``get("rta/**")``)
reaches these declarations too. Only the status queryable answers it (with its own concrete
key); the filter and reset queryables and the state/desired subscribers drop it, so it never
steps a filter, resets anything, or reaches a handler with a ``*`` for an agent.
"""

from __future__ import annotations

import contextlib
import logging
from typing import Any, Callable

import zenoh

from rta_service.service import protocol as P
from rta_service.service.config import ZenohSettings, zenoh_config
from rta_service.service.host import ServiceHost
from rta_service.service.keyexpr import ANY_AGENT, ServiceKeys, agent_of, is_wildcard, reset_agents

log = logging.getLogger("rta_service.service")

_JSON = zenoh.Encoding.APPLICATION_JSON


def _encoding_name(encoding: Any) -> str | None:
    """A Zenoh encoding as the host takes it: its string, or None when there is none (JSON)."""
    return None if encoding is None else str(encoding)


def _quietly(undeclare: Callable[[], Any]) -> Callable[[], None]:
    def run():
        try:
            undeclare()
        except Exception:  # noqa: BLE001 - shutting down: nothing left to tell
            pass

    return run


class ZenohTransport:
    """The host's queryables, subscribers, publishers and liveliness token on one session."""

    def __init__(self, host: ServiceHost, keys: ServiceKeys, settings: ZenohSettings):
        self.host = host
        self.keys = keys
        self.settings = settings
        self.session: zenoh.Session | None = None
        self._publishers: dict[str, Any] = {}
        self._encodings = {e: zenoh.Encoding(e) for e in P.ENCODINGS}  # built once, not per reply
        self._stack = contextlib.ExitStack()

    # ------------------------------------------------------------------ Outlet
    def publish_safe(self, agent: str, body: bytes, encoding: str) -> bool:
        pub = self._publishers.get(agent)
        if pub is None:
            return False
        pub.put(body, encoding=self._encodings[encoding])
        return True

    def publish_error(self, agent: str, body: bytes) -> None:
        if self.session is not None:
            self.session.put(self.keys.error(agent), body, encoding=_JSON)

    def instance_id(self) -> str | None:
        return None if self.session is None else str(self.session.zid())

    def replica(self) -> dict | None:
        return None

    # ------------------------------------------------------------------ callbacks
    def _on_filter(self, query):
        try:
            key = query.key_expr
            if is_wildcard(key):  # a discovery sweep, not a request: no answer, no state change
                return
            payload = query.payload.to_bytes() if query.payload is not None else b""
            ok, body, enc = self.host.handle_filter(agent_of(key), payload, _encoding_name(query.encoding))
            if ok:
                query.reply(key, body, encoding=self._encodings[enc])
            else:
                query.reply_err(body, encoding=self._encodings[enc])
        except Exception:  # noqa: BLE001
            log.exception("filter callback failed")

    @staticmethod
    def _answer(query, ok: bool, body: bytes, key: str):
        """Reply to a status or reset query (JSON) on ``key``; a failing reply becomes an error reply."""
        try:
            if ok:
                query.reply(key, body, encoding=_JSON)
            else:
                query.reply_err(body, encoding=_JSON)
        except Exception as exc:  # noqa: BLE001
            try:
                query.reply_err(P.error_payload(P.E_INTERNAL, str(exc)), encoding=_JSON)
            except Exception:  # noqa: BLE001
                pass

    def _on_status(self, query):
        # the status' own key: also the answer to a wildcard query (discovery) it matched
        self._answer(query, *self.host.handle_status(), self.keys.status)

    def _on_reset(self, query):
        try:
            key = query.key_expr
            if is_wildcard(key):  # only a query on the exact reset key resets
                return
            payload = query.payload.to_bytes() if query.payload is not None else b""
            ok, body = self.host.handle_reset(reset_agents(key), payload, _encoding_name(query.encoding))
            self._answer(query, ok, body, str(key))
        except Exception:  # noqa: BLE001
            log.exception("reset callback failed")

    def _on_state(self, sample):
        try:
            if is_wildcard(sample.key_expr):  # a put on a wildcard key names no agent
                return
            self.host.handle_state(agent_of(sample.key_expr), sample.payload.to_bytes(), _encoding_name(sample.encoding))
        except Exception:  # noqa: BLE001
            log.exception("state callback failed")

    def _on_desired(self, sample):
        try:
            if is_wildcard(sample.key_expr):
                return
            self.host.handle_desired(agent_of(sample.key_expr), sample.payload.to_bytes(), _encoding_name(sample.encoding))
        except Exception:  # noqa: BLE001
            log.exception("desired callback failed")

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> "ZenohTransport":
        """Open the session, declare everything, start the host, then declare the token. A failure on the
        way undoes what was done (declarations, the host's watchdog, the session) and is raised."""
        try:
            return self._open()
        except BaseException:
            self.close()
            raise

    def _open(self) -> "ZenohTransport":
        stack, keys = self._stack, self.keys
        self.session = s = stack.enter_context(zenoh.open(zenoh_config(self.settings)))
        stack.callback(self.host.stop)  # the watchdog stops before the session closes
        self.host.attach(self)
        for a in self.host.agent_names:
            pub = self._publishers[a] = s.declare_publisher(keys.safe(a), encoding=_JSON)
            stack.callback(_quietly(pub.undeclare))
        for entity in (
            s.declare_queryable(keys.filter(ANY_AGENT), self._on_filter),
            s.declare_queryable(keys.status, self._on_status),
            s.declare_queryable(keys.reset, self._on_reset),
            s.declare_queryable(keys.agent_reset(ANY_AGENT), self._on_reset),
            s.declare_subscriber(keys.state(ANY_AGENT), self._on_state),
            s.declare_subscriber(keys.desired(ANY_AGENT), self._on_desired),
        ):
            stack.callback(_quietly(entity.undeclare))
        self.host.start()
        # the token last: its presence means every declaration above is in place
        token = s.liveliness().declare_token(keys.alive)
        stack.callback(_quietly(token.undeclare))
        return self

    def close(self) -> None:
        """Withdraw the token first, then everything else, the session last; idempotent."""
        try:
            self._stack.close()
        except Exception:  # noqa: BLE001 - the session's own close failed: nothing left to do
            log.debug("closing the Zenoh session failed", exc_info=True)

    def __enter__(self) -> "ZenohTransport":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()
