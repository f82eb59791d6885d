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
of :data:`rta_service.service.protocol.ERROR_CODES`). A call never returns
``None`` or an empty answer.

How a query is read (what any client must do, docs/protocol.md "Transport"):
replies are taken as they arrive (consolidation NONE), so the leading replica's
answer is taken at once and a stopped standby behind a router costs nothing (only
the elected leader of the replicas answers filter and reset queries; each reply's
attachment names it and its election term: ``FilterReply.replica`` / ``.term``); an OK reply is
preferred to an error reply; a reply set that ends with no reply at all (in
peer mode, what a killed service gives: no queryable is left on the key) is
:class:`RTAUnavailable` at once, not a timeout; Zenoh's own ``Timeout`` error
reply is :class:`RTATimeout`, or :class:`RTAUnavailable` when the liveliness
token went away meanwhile (the service was dropped after its lease).
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from rta_service.service import protocol as P
from rta_service.service.config import DEFAULT_LEASE_MS, apply_lease, check_lease_ms
from rta_service.service.keyexpr import ServiceKeys
from rta_service.service.team_requests import parse_team_reply, team_request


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
    # the replica that decided (the reply's attachment, docs/protocol.md "Replicas and failover"):
    # its Zenoh id and its election term. A new term means a failover: that replica started every
    # agent from its filter's initial state, as after a reset.
    replica: str | None = None
    term: int | None = None

    @classmethod
    def from_message(cls, obj: dict, attachment: bytes | None = None) -> "FilterReply":
        return cls._checked(P.parse_reply(obj), *_decider(attachment))

    @classmethod
    def _checked(cls, obj: dict, replica: str | None, term: int | None) -> "FilterReply":
        """From a message :func:`protocol.parse_reply` has accepted (a team reply's entries share one
        attachment: it is read once, not per agent)."""
        return cls(int(obj["seq"]), np.array(obj["u"], dtype=np.float64), bool(obj["intervening"]),
                   tuple(obj["active"]), dict(obj["values"]), str(obj["status"]), obj["fallback"],
                   float(obj["latency_us"]), obj, replica, term)


@dataclass(frozen=True)
class TeamReply:
    """A team request's answer (docs/protocol.md, "Team requests"): per agent a reply or an error."""

    seq: int
    replies: dict  # agent -> FilterReply (its decision, or its service fail-safe)
    errors: dict  # agent -> RTARequestError (that agent's request was refused; the others' stand)
    vmapped: int  # how many agents the service's vmapped team program decided
    latency_us: float
    raw: dict
    replica: str | None = None
    term: int | None = None


class PendingTeamReply:
    """A team request in flight (:meth:`RTAClient.filter_team_send`); ``result()`` waits for its reply
    (the client's retries and errors as :meth:`RTAClient.filter_team`) and checks it. Read once."""

    def __init__(self, client: "RTAClient", key: str, payload: bytes, agents: list[str], timeout: float,
                 encoding: Any, replies: Any, seqs: tuple[int, dict] | None = None):
        self._client, self._key, self._payload, self.agents = client, key, payload, agents
        self._timeout, self._encoding, self._replies = timeout, encoding, replies
        self._seqs = seqs  # (the request's seq, agent -> the seq sent for it): what the reply must echo

    def result(self) -> TeamReply:
        replies, self._replies = self._replies, None
        if replies is None:
            raise RuntimeError("this team request's result() was already read")
        c = self._client
        out, enc, att = c._query(self._key, self._payload, self._timeout, self._encoding, sent=replies)
        return c._team_reply(out, enc, att, self.agents, self._seqs)


def _decider(attachment: bytes | None) -> tuple[str | None, int | None]:
    """``(zid, term)`` from a reply's attachment ``{"zid": str, "term": int}``; ``(None, None)`` when it
    is absent or not that (the decision itself is in the payload; the attachment only says who)."""
    if not attachment:
        return None, None
    try:
        obj = json.loads(attachment)
        zid, term = obj["zid"], obj["term"]
    except (ValueError, TypeError, KeyError):
        return None, None
    ok = isinstance(zid, str) and type(term) is int
    return (zid, term) if ok else (None, None)


def _check_seq(got: int, sent: int, what: str) -> None:
    """A reply must echo the seq of the request it answers (docs/protocol.md "Python"): one that does not
    answers another request, and its command is never handed on (Zenoh's per-query channel is what
    matches them; this is the fail-closed backstop)."""
    if got != sent:
        raise P.ProtocolError(P.E_SEQ, f"{what}: the reply's seq {got} is not the request's seq {sent} "
                                       "(a reply to another request: not applied)")


def _attachment(sample: Any) -> bytes | None:
    att = getattr(sample, "attachment", None)
    return None if att is None else att.to_bytes()


def _zconfig(mode: str, connect: list[str], listen: list[str] | None, connect_timeout_ms: int,
             lease_ms: int = DEFAULT_LEASE_MS, config_file: str | None = None):
    import zenoh

    from rta_service.service.config import zenoh_file_config

    # the file (TLS, user/password; docs/deploy.md) as the base, the client's own keys over it
    c = zenoh_file_config("zenoh_config_file", config_file) if config_file else zenoh.Config()
    apply_lease(c, lease_ms)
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


def _service_error(body: bytes, encoding: Any) -> tuple[str, str] | None:
    """``(code, message)`` when an error reply is the service's (an object with ``"error"``); None when
    it is Zenoh's own (e.g. its ``Timeout`` reply, a plain string)."""
    try:
        obj = P.loads(body, P.normalize_encoding(encoding))
    except Exception:  # noqa: BLE001 - not ours to read: Zenoh's
        return None
    if not isinstance(obj, dict) or "error" not in obj:
        return None
    return str(obj["error"]), str(obj.get("message", ""))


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
        lease_ms: the Zenoh link lease this client's session announces (the service or
            router drops this client after that long without hearing from it).
        session: an already open ``zenoh.Session`` to use (not closed by us).
    """

    def __init__(self, connect: list[str] | str | None = None, service: str = "rta", *, mode: str = "peer",
                 listen: list[str] | None = None, timeout: float = 1.0, encoding: str = "json", retries: int = 0,
                 connect_timeout_ms: int = -1, lease_ms: int = DEFAULT_LEASE_MS, session=None,
                 zenoh_config_file: str | None = None):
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
        lease_ms = check_lease_ms("lease_ms", lease_ms)
        self._own_session = session is None
        self.session = session if session is not None else zenoh.open(
            _zconfig(mode, connect or [], listen, connect_timeout_ms, lease_ms, zenoh_config_file))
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
        """Block until the service's liveliness token is seen (declared by the replica that leads, so:
        until a replica decides); RTAUnavailable otherwise."""
        if not self._alive.wait(timeout):
            raise RTAUnavailable(f"no liveliness token {self.keys.alive} within {timeout} s")

    @property
    def alive(self) -> bool:
        return self._alive.is_set()

    # ------------------------------------------------------------------ queries
    def _query(self, key: str, payload: bytes | None, timeout: float, encoding=None,
               sent: Any = None) -> tuple[bytes, Any, bytes | None]:
        """The first OK reply's (payload, encoding, attachment), with ``retries`` more attempts on a timeout or an
        empty reply set; raises RTARequestError, RTATimeout or RTAUnavailable, never returns nothing.
        ``sent``: the reply handler of the first attempt, already sent (:meth:`_send`)."""
        last_exc: RTAError | None = None
        for attempt in range(1 + self.retries):
            if attempt and isinstance(last_exc, RTAUnavailable):
                time.sleep(min(0.05, timeout))  # a moment for another replica's declarations to arrive
            try:
                replies = sent if attempt == 0 and sent is not None else self._send(key, payload, timeout, encoding)
                return self._collect(key, replies, timeout)
            except (RTATimeout, RTAUnavailable) as exc:
                last_exc = exc
        assert last_exc is not None
        raise last_exc

    def _send(self, key: str, payload: bytes | None, timeout: float, encoding=None) -> Any:
        """Send the query now; returns its reply handler (Zenoh's FIFO channel, read by :meth:`_collect`)."""
        # consolidation NONE: each reply as it arrives. Zenoh's default for a plain key waits for
        # every queryable that was sent the query to answer or time out, so one stopped replica
        # behind a router held every answer of the live one to the full timeout (2 Hz at 0.5 s).
        kwargs = {"timeout": timeout, "consolidation": self._zenoh.ConsolidationMode.NONE}
        if payload is not None:
            kwargs["payload"] = payload
            kwargs["encoding"] = encoding or self._zenc
        return self.session.get(key, **kwargs)

    def _collect(self, key: str, replies: Any, timeout: float) -> tuple[bytes, Any, bytes | None]:
        service_err: tuple[str, str] | None = None
        transport_err: str | None = None
        for reply in replies:
            ok = reply.ok
            if ok is not None:  # the first OK decides; leaving the loop drops the other replies
                return ok.payload.to_bytes(), ok.encoding, _attachment(ok)
            err = reply.err
            if err is None:
                continue
            parsed = _service_error(err.payload.to_bytes(), err.encoding)
            if parsed is None:  # Zenoh's own error reply, e.g. "Timeout": nobody answered in time
                transport_err = err.payload.to_bytes().decode(errors="replace") or "error"
            elif service_err is None:  # kept until the set ends: another replica may still say OK
                service_err = parsed
        if service_err is not None:
            raise RTARequestError(*service_err)
        if transport_err is not None:
            if not self.alive:  # dropped meanwhile (its lease expired): not coming back for this request
                raise RTAUnavailable(f"{key}: the service's liveliness token {self.keys.alive} went away "
                                     f"while waiting ({transport_err})")
            raise RTATimeout(f"{key}: no reply within {timeout} s ({transport_err})")
        # an empty reply set: no queryable holds the key any more (in peer mode, a killed service)
        raise RTAUnavailable(f"no service answers on {key} (empty reply set)")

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
        return self.filter_raw(agent, body, timeout=timeout, seq=seq)

    def filter_raw(self, agent: str, payload: bytes, timeout: float | None = None, encoding=None,
                   seq: int | None = None) -> FilterReply:
        """Send a pre-encoded request body (tests use it to send malformed requests). ``seq``: the seq
        the body carries, when known: a reply with another seq raises ProtocolError (``seq_regression``)."""
        out, enc, att = self._query(self.keys.filter(agent), payload, self.timeout if timeout is None else timeout, encoding)
        reply = FilterReply.from_message(self._decode(out, enc), att)
        if seq is not None:
            _check_seq(reply.seq, int(seq), f"agent {agent!r}")
        return reply

    def filter_team(self, u_des: dict, x, dt: float, t: float | None = None, seq: int | None = None,
                    seqs: dict | None = None, timeout: float | None = None) -> TeamReply:
        """One team request: ``u_des`` agent -> desired command, one full state ``x`` for all. ``seq``
        defaults to one past the highest of the agents' counters (each agent's seq rules are its own),
        ``seqs`` gives an agent its own; ``t`` defaults to wall time."""
        return self.filter_team_send(u_des, x, dt, t, seq, seqs, timeout).result()

    def filter_team_send(self, u_des: dict, x, dt: float, t: float | None = None, seq: int | None = None,
                         seqs: dict | None = None, timeout: float | None = None) -> "PendingTeamReply":
        """:meth:`filter_team` without waiting: the request is sent now and its reply read (and checked,
        as :meth:`filter_team` checks it) by ``.result()`` of what it returns. Several may be in flight,
        so encoding the next request and reading the last reply overlap the service's work on it. The
        service decides each agent's requests in the order it receives them (one session, one link:
        the order they were sent); one it receives after a later seq of the same agent is that agent's
        ``seq_regression`` error, never a silent drop."""
        if seq is None:
            seq = max(self._seq.get(a, -1) for a in u_des) + 1
        seqs = dict(seqs or {})
        for a in u_des:
            self._seq[a] = max(self._seq.get(a, -1), int(seqs.get(a, seq)))
        t = time.time() if t is None else float(t)
        msg = team_request(int(seq), t, x, u_des, dt, seqs)
        body = P.dumps(msg, self.encoding)
        sent = (int(seq), {a: int(seqs.get(a, seq)) for a in u_des})
        return self.filter_team_raw_send(body, list(u_des), timeout=timeout, seqs=sent)

    def filter_team_raw(self, payload: bytes, agents: list[str], timeout: float | None = None, encoding=None) -> TeamReply:
        """Send a pre-encoded team request body; ``agents``: those the reply must answer (fail closed)."""
        return self.filter_team_raw_send(payload, agents, timeout, encoding).result()

    def filter_team_raw_send(self, payload: bytes, agents: list[str], timeout: float | None = None,
                             encoding=None, seqs: tuple[int, dict] | None = None) -> "PendingTeamReply":
        """:meth:`filter_team_raw` without waiting (see :meth:`filter_team_send`). ``seqs``: ``(seq,
        {agent: its seq})`` the body carries, when known: the reply must echo them (ProtocolError)."""
        timeout = self.timeout if timeout is None else timeout
        key = self.keys.team_filter
        return PendingTeamReply(self, key, payload, list(agents), timeout, encoding,
                                self._send(key, payload, timeout, encoding), seqs)

    def _team_reply(self, out: bytes, enc: Any, att: bytes | None, agents: list[str],
                    seqs: tuple[int, dict] | None = None) -> TeamReply:
        obj = self._decode(out, enc)
        entries = parse_team_reply(obj, agents)  # every entry checked as parse_reply does (fail closed)
        if seqs is not None:
            _check_seq(int(obj["seq"]), seqs[0], "team request")
        replica, term = _decider(att)
        replies, errors = {}, {}
        for a, e in entries.items():
            if "error" in e:
                errors[a] = RTARequestError(e["error"], str(e.get("message", "")))
            else:
                if seqs is not None:
                    _check_seq(e["seq"], seqs[1][a], f"team entry {a!r}")
                replies[a] = FilterReply._checked(e, replica, term)
        return TeamReply(int(obj["seq"]), replies, errors, int(obj.get("vmapped", 0)), float(obj.get("latency_us", 0.0)),
                         obj, replica, term)

    def status(self, timeout: float | None = None) -> dict:
        out, enc, _ = self._query(self.keys.status, None, self.timeout if timeout is None else timeout)
        return self._decode(out, enc)

    def status_all(self, timeout: float | None = None) -> list[dict]:
        """The status of every replica that answers within the timeout (target ALL, consolidation
        NONE); at least one: no answer at all is RTAUnavailable (empty reply set) or RTATimeout."""
        out, timed_out = [], False
        for reply in self.session.get(self.keys.status, target=self._zenoh.QueryTarget.ALL, consolidation=self._zenoh.ConsolidationMode.NONE,
                                      timeout=self.timeout if timeout is None else timeout):
            if reply.ok is not None:
                out.append(self._decode(reply.ok.payload.to_bytes(), reply.ok.encoding))
            elif reply.err is not None and _service_error(reply.err.payload.to_bytes(), reply.err.encoding) is None:
                timed_out = True
        if not out:
            if timed_out and self.alive:
                raise RTATimeout(f"{self.keys.status}: no status reply within the timeout")
            raise RTAUnavailable(f"no service answers on {self.keys.status}")
        return out

    def reset(self, agent: str | None = None, timeout: float | None = None) -> list[str]:
        """Reset the filter state and seq/t bookkeeping (one agent, or all)."""
        key = self.keys.reset if agent is None else self.keys.agent_reset(agent)
        body = P.dumps({"v": P.PROTOCOL_VERSION}, P.JSON)  # the reset payload the protocol asks for
        out, enc, _ = self._query(key, body, self.timeout if timeout is None else timeout, encoding=self._zenoh.Encoding(P.JSON))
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
                callback(FilterReply.from_message(self._decode(sample.payload.to_bytes(), sample.encoding), _attachment(sample)))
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
