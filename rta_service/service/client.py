"""Python client for the RTA service (``rta-service serve``).

It lives beside the protocol it speaks: the messages come from
:mod:`~rta_service.service.protocol`, the keys from
:mod:`~rta_service.service.keyexpr`, the same functions the service uses.

::

    from rta_service.service.client import RTAClient

    with RTAClient(connect=["tcp/127.0.0.1:7447"]) as c:
        c.wait_ready(timeout=10)
        r = c.filter("deputy1", x, u_des, dt=1.0, t=0.0)
        r.u, r.intervening, r.status

Errors are typed: :class:`RTATimeout` (no answer within the timeout),
:class:`RTAUnavailable` (no service answers on that key),
:class:`RTARequestError` (the service rejected the request; ``.code`` is one
of :data:`rta_service.service.protocol.ERROR_CODES`).
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from rta_service.service import protocol as P
from rta_service.service.keyexpr import ServiceKeys


class RTAError(Exception):
    """Base class of client errors."""


class RTATimeout(RTAError, TimeoutError):
    """No reply arrived within the timeout."""


class RTAUnavailable(RTAError):
    """No service is up (no liveliness token / no queryable answered)."""


class RTARequestError(RTAError):
    """The service rejected the request."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


@dataclass(frozen=True)
class FilterReply:
    seq: int
    u: np.ndarray
    intervening: bool
    active: tuple
    values: dict
    status: str
    fallback: str | None
    latency_us: float
    raw: dict

    @classmethod
    def from_message(cls, obj: dict) -> "FilterReply":
        obj = P.parse_reply(obj)
        return cls(int(obj["seq"]), np.asarray(obj["u"], dtype=np.float64), bool(obj["intervening"]),
                   tuple(obj["active"]), dict(obj["values"]), str(obj["status"]), obj["fallback"],
                   float(obj["latency_us"]), obj)


def _zconfig(mode: str, connect: list[str], listen: list[str] | None, connect_timeout_ms: int):
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if mode == "client":
        c.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_ms)))
        c.insert_json5("connect/exit_on_failure", "false")
    if listen and mode != "client":
        c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif mode == "peer":
        c.insert_json5("listen/endpoints", "[]")
    return c


class RTAClient:
    """Client of one service (``rta/<service>/...``).

    Args:
        connect: Zenoh endpoints of the service (peer) or router.
        service: the service name, the ``<svc>`` in ``rta/<svc>/...`` (default ``rta``).
        mode: ``"peer"`` (default) or ``"client"`` (through a router).
        timeout: default per-request timeout in seconds.
        encoding: ``"json"`` (default) or ``"msgpack"``.
        retries: extra attempts on timeout/no answer (each within ``timeout``),
            used to ride over a replica going away.
        session: an already open ``zenoh.Session`` to use (not closed by us).
    """

    def __init__(self, connect: list[str] | str | None = None, service: str = "rta", *, mode: str = "peer",
                 listen: list[str] | None = None, timeout: float = 1.0, encoding: str = "json", retries: int = 0,
                 connect_timeout_ms: int = -1, session=None):
        import zenoh

        self._zenoh = zenoh
        if isinstance(connect, str):
            connect = [connect]
        self.service = service
        self.keys = ServiceKeys(service)
        self.prefix = self.keys.prefix
        self.timeout = float(timeout)
        self.retries = int(retries)
        if encoding not in ("json", "msgpack"):
            raise ValueError("encoding must be 'json' or 'msgpack'")
        self.encoding = P.MSGPACK if encoding == "msgpack" else P.JSON
        self._zenc = zenoh.Encoding(self.encoding)
        self._own_session = session is None
        self.session = session if session is not None else zenoh.open(_zconfig(mode, connect or [], listen, connect_timeout_ms))
        self._seq: dict[str, int] = {}
        self._alive = threading.Event()
        self._alive_count = 0
        self._alive_lock = threading.Lock()
        self._live_sub = self.session.liveliness().declare_subscriber(self.keys.alive, self._on_alive, history=True)
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []

    # ------------------------------------------------------------------ liveliness
    def _on_alive(self, sample):
        with self._alive_lock:
            if sample.kind == self._zenoh.SampleKind.PUT:
                self._alive_count += 1
                self._alive.set()
            else:
                self._alive_count = max(0, self._alive_count - 1)
                if self._alive_count == 0:
                    self._alive.clear()

    def wait_ready(self, timeout: float = 10.0) -> None:
        """Block until the service's liveliness token is seen; RTAUnavailable otherwise."""
        if not self._alive.wait(timeout):
            raise RTAUnavailable(f"no liveliness token {self.keys.alive} within {timeout} s")

    @property
    def alive(self) -> bool:
        return self._alive.is_set()

    # ------------------------------------------------------------------ queries
    def _query(self, key: str, payload: bytes | None, timeout: float, encoding=None) -> tuple[bytes, Any]:
        """First OK reply's (payload, encoding); raises typed errors."""
        attempts = 1 + self.retries
        last_exc: Exception | None = None
        for _ in range(attempts):
            t_end = time.monotonic() + timeout
            kwargs = {"timeout": timeout}
            if payload is not None:
                kwargs["payload"] = payload
                kwargs["encoding"] = encoding or self._zenc
            replies = self.session.get(key, **kwargs)
            err = None
            got_any = False
            for reply in replies:
                got_any = True
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes(), reply.ok.encoding
                e = reply.err
                if e is not None and err is None:
                    err = e
            if err is not None:
                code, msg = P.parse_error(err.payload.to_bytes(), err.encoding)
                if code == "timeout" or "timeout" in msg.lower() and code == P.E_INTERNAL:
                    last_exc = RTATimeout(f"{key}: {msg}")
                    continue
                raise RTARequestError(code, msg)
            if not got_any and time.monotonic() < t_end - 1e-3:
                last_exc = RTAUnavailable(f"no service answers on {key}")
                time.sleep(min(0.05, max(0.0, t_end - time.monotonic())))
            else:
                last_exc = RTATimeout(f"{key}: no reply within {timeout} s")
        assert last_exc is not None
        raise last_exc

    def _decode(self, body: bytes, enc) -> Any:
        return P.loads(body, P.normalize_encoding(enc))

    def next_seq(self, agent: str) -> int:
        s = self._seq.get(agent, -1) + 1
        self._seq[agent] = s
        return s

    def filter(self, agent: str, x, u_des, dt: float, t: float | None = None, seq: int | None = None,
               timeout: float | None = None) -> FilterReply:
        """One filter request; ``seq`` defaults to a per-agent counter, ``t`` to wall time."""
        seq = self.next_seq(agent) if seq is None else int(seq)
        if seq > self._seq.get(agent, -1):
            self._seq[agent] = seq
        t = time.time() if t is None else float(t)
        body = P.encode_filter_request(seq, t, x, u_des, dt, self.encoding)
        return self.filter_raw(agent, body, timeout=timeout)

    def filter_raw(self, agent: str, payload: bytes, timeout: float | None = None, encoding=None) -> FilterReply:
        """Send a pre-encoded request body (tests use it to send malformed requests)."""
        out, enc = self._query(self.keys.filter(agent), payload, self.timeout if timeout is None else timeout, encoding)
        return FilterReply.from_message(self._decode(out, enc))

    def status(self, timeout: float | None = None) -> dict:
        out, enc = self._query(self.keys.status, None, self.timeout if timeout is None else timeout)
        return self._decode(out, enc)

    def status_all(self, timeout: float | None = None) -> list[dict]:
        """The status of every replica that answers."""
        out = []
        for reply in self.session.get(self.keys.status, target=self._zenoh.QueryTarget.ALL, consolidation=self._zenoh.ConsolidationMode.NONE,
                                      timeout=self.timeout if timeout is None else timeout):
            if reply.ok is not None:
                out.append(self._decode(reply.ok.payload.to_bytes(), reply.ok.encoding))
        return out

    def reset(self, agent: str | None = None, timeout: float | None = None) -> list[str]:
        """Reset the filter state and seq/t bookkeeping (one agent, or all)."""
        key = self.keys.reset if agent is None else self.keys.agent_reset(agent)
        out, enc = self._query(key, None, self.timeout if timeout is None else timeout)
        if agent is None:
            self._seq.clear()
        else:
            self._seq.pop(agent, None)
        return list(self._decode(out, enc)["reset"])

    # ------------------------------------------------------------------ streams
    def _pub(self, key: str):
        p = self._pubs.get(key)
        if p is None:
            p = self._pubs[key] = self.session.declare_publisher(key, encoding=self._zenc)
        return p

    def publish_state(self, agent: str, t: float, x, shared=None) -> None:
        """Publish the agent's own part of the state (or the full state)."""
        msg = {"v": P.PROTOCOL_VERSION, "t": float(t), "x": [float(e) for e in np.ravel(x)]}
        if shared is not None:
            msg["shared"] = [float(e) for e in np.ravel(shared)]
        self._pub(self.keys.state(agent)).put(P.dumps(msg, self.encoding), encoding=self._zenc)

    def publish_desired(self, agent: str, u_des, dt: float, t: float, seq: int | None = None) -> int:
        seq = self.next_seq(agent) if seq is None else int(seq)
        msg = {"v": P.PROTOCOL_VERSION, "seq": seq, "t": float(t), "u_des": [float(e) for e in np.ravel(u_des)], "dt": float(dt)}
        self._pub(self.keys.desired(agent)).put(P.dumps(msg, self.encoding), encoding=self._zenc)
        return seq

    def subscribe_safe(self, agent: str, callback: Callable[[FilterReply], None]):
        """Call ``callback(FilterReply)`` for each ``rta/<svc>/<agent>/safe`` message."""

        def on_sample(sample):
            try:
                callback(FilterReply.from_message(self._decode(sample.payload.to_bytes(), sample.encoding)))
            except Exception:  # noqa: BLE001 - never raise into zenoh
                pass

        sub = self.session.declare_subscriber(self.keys.safe(agent), on_sample)
        self._subs.append(sub)
        return sub

    def subscribe_errors(self, agent: str, callback: Callable[[str, str], None]):
        def on_sample(sample):
            try:
                callback(*P.parse_error(sample.payload.to_bytes(), sample.encoding))
            except Exception:  # noqa: BLE001
                pass

        sub = self.session.declare_subscriber(self.keys.error(agent), on_sample)
        self._subs.append(sub)
        return sub

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        for obj in list(self._subs) + list(self._pubs.values()) + [self._live_sub]:
            try:
                obj.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._subs.clear()
        self._pubs.clear()
        if self._own_session:
            try:
                self.session.close()
            except Exception:  # noqa: BLE001
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
