"""Zenoh as one transport around the :class:`~rta_service.service.host.ServiceHost`.

The transport declares the service's keys (:mod:`~rta_service.service.keyexpr`)
on one Zenoh session, hands every payload that arrives to the host, and sends
back what the host returns; it decides nothing itself. It is also the host's
:class:`~rta_service.service.host.Outlet` (the ``safe`` publishers and the
``error`` puts). Use it with ``with``::

    with ZenohTransport(host, ServiceKeys("rta"), cfg.zenoh):
        ...  # serving

Order: the session is opened first and closed last; the replica election
(:mod:`~rta_service.service.replica`) starts last, once every declaration is in
place, and stops first. The declarations are undone in reverse order by one
:class:`contextlib.ExitStack`, whose bottom entry is the session itself
(``zenoh.Session`` is a context manager). No exception leaves a Zenoh callback.

Replicas: every replica with the same service name declares the same keys, so every
one receives every query and stream message; only the elected leader hands them to
the host. A standby drops filter and reset queries unanswered, drops state and desired
samples, publishes nothing, and answers only status queries (with its role). Promotion
resets every agent (the host's ``reset``: filter state, seq/t bookkeeping, watchdog),
then opens the gate and declares the liveliness token ``rta/<svc>/alive``, which
therefore means "a replica decides here"; demotion closes the gate, withdraws the
token and resets again. Every filter reply and ``safe`` message carries the attachment
``{"zid": ..., "term": ...}`` of the replica that decided it (docs/protocol.md, "Replicas
and failover").

Wildcards: a query or sample on a key expression with a wildcard chunk (``get("rta/**")``)
reaches these declarations too. Only the status queryable answers it (with its own concrete
key); the filter and reset queryables and the state/desired subscribers drop it, so it never
steps a filter, resets anything, or reaches a handler with a ``*`` for an agent.

Threads: the filter and team queries are decided on zenoh-python's callback threads, which block
between queries; with ``[service] spin_us`` (the low-latency option, docs/configuration.md) on one
thread of ours, ``rta-decide``, that busy-polls for the next query for up to ``spin_us`` before it
blocks (:mod:`~rta_service.service.spin_wait`). The stream samples have their own worker either way.
That thread is supervised (:class:`~rta_service.service.spin_wait.HotDecider`): ended by anything
but our close, it is restarted on a newly declared queryable a bounded number of times; then the
replica leaves the election (its tokens go, a standby takes over) and its status' ``replica.healthy``
is false (docs/operations.md, "When the deciding thread fails").
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
from typing import Any, Callable

import zenoh

from rta_service.service import protocol as P
from rta_service.service.config import ZenohSettings, zenoh_config
from rta_service.service.host import ServiceHost
from rta_service.service.keyexpr import ANY_AGENT, ServiceKeys, agent_of, is_team, is_wildcard, reset_agents
from rta_service.service.replica import SETTLE_S, ReplicaElection
from rta_service.service.spin_wait import HotDecider

log = logging.getLogger("rta_service.service")

_JSON = zenoh.Encoding.APPLICATION_JSON
HOT_QUEUE = 1024  # queries the hot thread's channel holds (spin_us); when full, Zenoh's receiving thread waits


def _encoding_name(encoding: Any) -> str | None:
    """A Zenoh encoding as the host takes it: its string, or None when there is none (JSON)."""
    return None if encoding is None else str(encoding)


def _ordered(stream: "queue.SimpleQueue", handle: Callable[[Any], None]):
    """A subscriber callback that only enqueues, run on Zenoh's own receiving thread
    (``indirect=False``), so samples of every stream subscriber keep their arrival order in one
    queue: a desired sent right after a state is handled after that state. With zenoh-python's
    default (indirect) callbacks each subscriber has its own thread and that order is lost."""
    return zenoh.handlers.Callback(lambda sample: stream.put((handle, sample)), indirect=False)


def _run_in_order(stream: "queue.SimpleQueue") -> None:
    """The one stream worker: handles the queued samples in arrival order until ``None``."""
    while (item := stream.get()) is not None:
        handle, sample = item
        handle(sample)  # the handlers catch everything themselves (no exception leaves a callback)


def _quietly(undeclare: Callable[[], Any]) -> Callable[[], None]:
    def run():
        try:
            undeclare()
        except Exception:  # noqa: BLE001 - shutting down: nothing left to tell
            pass

    return run


class ZenohTransport:
    """The host's queryables, subscribers, publishers and liveliness token on one session."""

    def __init__(self, host: ServiceHost, keys: ServiceKeys, settings: ZenohSettings, settle_s: float = SETTLE_S):
        self.host = host
        self.keys = keys
        self.settings = settings
        self.settle_s = settle_s
        # [service] spin_us: how long the deciding thread busy-polls for the next query (0: it blocks)
        self.spin_s = host.cfg.spin_us * 1e-6
        self.session: zenoh.Session | None = None
        self._publishers: dict[str, Any] = {}
        self._encodings = {e: zenoh.Encoding(e) for e in P.ENCODINGS}  # built once, not per reply
        # each served agent's exact filter key -> the agent: one lookup tells a plain query (no wildcard,
        # not the team key) and names its agent; any other key takes the keyexpr checks
        self._filter_agents = {keys.filter(a): a for a in host.agent_names}
        self._stack = contextlib.ExitStack()
        self._election: ReplicaElection | None = None
        # the gate: only a leader hands messages to the host (a plain bool: read once per message)
        self._leading = False
        self._attachment: bytes | None = None  # {"zid", "term"} of this leader, on every reply it sends
        self._alive_token = None
        # spin_us: the supervised deciding thread, its current queryable, and the lock that orders its
        # redeclaring against our close and its giving up against the election's start
        self._hot: HotDecider | None = None
        self._hot_queryable = None
        self._hot_lock = threading.Lock()
        self._hot_closing = False
        self._election_started = False

    # ------------------------------------------------------------------ Outlet
    def publish_safe(self, agent: str, body: bytes, encoding: str) -> bool:
        pub = self._publishers.get(agent)
        if pub is None or not self._leading:  # a standby publishes nothing (the watchdog's included)
            return False
        pub.put(body, encoding=self._encodings[encoding], attachment=self._attachment)
        return True

    def publish_error(self, agent: str, body: bytes) -> None:
        if self.session is not None and self._leading:
            self.session.put(self.keys.error(agent), body, encoding=_JSON)

    def instance_id(self) -> str | None:
        return None if self.session is None else str(self.session.zid())

    def replica(self) -> dict | None:
        if self._election is None:
            return None
        out = self._election.describe()
        out.update(self._hot.describe() if self._hot is not None else
                   {"healthy": True, "decide_restarts": 0, "decide_error": None})
        return out

    # ------------------------------------------------------------------ election (its own thread)
    def _promote(self, term: int) -> None:
        """Start deciding: every agent from its filter's initial state, as after a reset (fail-closed:
        no latch, backup-controller state, seq/t floor or watchdog carried over), then the gate,
        then the token clients wait for."""
        self.host.reset()
        self.host.forget_state()  # no state part of an earlier term is decided from
        self._attachment = json.dumps({"zid": self.instance_id(), "term": int(term)}).encode()
        self._leading = True
        self._alive_token = self.session.liveliness().declare_token(self.keys.alive)

    def _demote(self) -> None:
        """Stop deciding: the gate first, then the token, then a reset (nothing of this term is
        left for a later one; the watchdog is disarmed)."""
        self._leading = False
        token, self._alive_token = self._alive_token, None
        if token is not None:
            _quietly(token.undeclare)()
        self.host.reset()

    # ------------------------------------------------------------------ callbacks
    def _on_filter(self, query):
        try:
            key = query.key_expr
            name = str(key)
            agent = self._filter_agents.get(name)
            if agent is None:  # not a served agent's exact key: a discovery sweep, the team key, another agent
                if not self._leading or is_wildcard(name) or is_team(name):
                    return
                agent = agent_of(name)  # an agent not served here: the host's unknown_agent
            elif not self._leading:  # a standby
                return
            payload = query.payload.to_bytes() if query.payload is not None else b""
            ok, body, enc = self.host.handle_filter(agent, payload, _encoding_name(query.encoding))
            if ok:
                query.reply(key, body, encoding=self._encodings[enc], attachment=self._attachment)
            else:
                query.reply_err(body, encoding=self._encodings[enc])
        except Exception:  # noqa: BLE001
            log.exception("filter callback failed")

    def _on_team_filter(self, query):
        """A team request (several agents, one query): gated like ``_on_filter``, only the leader answers."""
        try:
            key = query.key_expr
            if not self._leading or is_wildcard(key):
                return
            payload = query.payload.to_bytes() if query.payload is not None else b""
            ok, body, enc = self.host.handle_team_filter(payload, _encoding_name(query.encoding))
            if ok:
                query.reply(key, body, encoding=self._encodings[enc], attachment=self._attachment)
            else:
                query.reply_err(body, encoding=self._encodings[enc])
        except Exception:  # noqa: BLE001
            log.exception("team filter callback failed")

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
            if not self._leading or is_wildcard(key):  # only the leader, only on the exact reset key
                return
            payload = query.payload.to_bytes() if query.payload is not None else b""
            ok, body = self.host.handle_reset(reset_agents(key), payload, _encoding_name(query.encoding))
            self._answer(query, ok, body, str(key))
        except Exception:  # noqa: BLE001
            log.exception("reset callback failed")

    def _on_state(self, sample):
        try:
            if not self._leading or is_wildcard(sample.key_expr):  # a put on a wildcard key names no agent
                return
            self.host.handle_state(agent_of(sample.key_expr), sample.payload.to_bytes(), _encoding_name(sample.encoding))
        except Exception:  # noqa: BLE001
            log.exception("state callback failed")

    def _on_desired(self, sample):
        try:
            if not self._leading or is_wildcard(sample.key_expr):
                return
            self.host.handle_desired(agent_of(sample.key_expr), sample.payload.to_bytes(), _encoding_name(sample.encoding))
        except Exception:  # noqa: BLE001
            log.exception("desired callback failed")

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> "ZenohTransport":
        """Open the session, declare everything, start the host, then join the replica election (a
        lone replica leads, and declares the token, before this returns). A failure on the way undoes
        what was done (election, declarations, the host's watchdog, the session) and is raised."""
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
            # not express: express safe messages were dropped in bursts (18 of 150 back-to-back, test_service_faults)
            pub = self._publishers[a] = s.declare_publisher(keys.safe(a), encoding=_JSON)
            stack.callback(_quietly(pub.undeclare))
        streams: queue.SimpleQueue = queue.SimpleQueue()
        worker = threading.Thread(target=_run_in_order, args=(streams,), name="rta-streams", daemon=True)
        worker.start()
        stack.callback(worker.join, 5.0)  # after the subscribers are undeclared (the stack unwinds in reverse)
        stack.callback(streams.put, None)
        for entity in (
            *self._declare_filter_queries(s),
            s.declare_queryable(keys.status, self._on_status),
            s.declare_queryable(keys.reset, self._on_reset),
            s.declare_queryable(keys.agent_reset(ANY_AGENT), self._on_reset),
            s.declare_subscriber(keys.state(ANY_AGENT), _ordered(streams, self._on_state)),
            s.declare_subscriber(keys.desired(ANY_AGENT), _ordered(streams, self._on_desired)),
        ):
            stack.callback(_quietly(entity.undeclare))
        self.host.start()
        # the election last: a leader's token means every declaration above is in place
        self._election = ReplicaElection(s, keys, self._promote, self._demote, settle_s=self.settle_s)
        stack.callback(self._election.stop)
        self._election.start()
        with self._hot_lock:  # from now on a deciding thread that gives up stops the election itself
            self._election_started = True
        if self._hot is not None and not self._hot.healthy:  # it gave up before: stop it here
            self._election.stop()
        return self

    def _declare_filter_queries(self, s) -> tuple:
        """The filter and team queryables. Without ``spin_us`` each answers on its own zenoh-python
        callback thread, which blocks between queries. With it one queryable on ``*/filter`` (it
        receives the team key too) queues its queries in a Rust channel, and one thread of ours
        takes them, busy-polling for up to ``spin_us`` before it blocks (:mod:`spin_wait`)."""
        if self.spin_s <= 0:
            return (s.declare_queryable(self.keys.filter(ANY_AGENT), self._on_filter),
                    s.declare_queryable(self.keys.team_filter, self._on_team_filter))
        self._hot_queryable = queryable = self._declare_hot(s)
        self._hot = HotDecider(queryable, self._redeclare_hot, self._on_any_filter, self.spin_s,
                               closing=lambda: self._hot_closing, give_up=self._give_up_deciding)
        hot = threading.Thread(target=self._hot.run, name="rta-decide", daemon=True)
        hot.start()
        self._stack.callback(hot.join, 5.0)  # once the queryable is undeclared (its channel closes: the thread returns)
        self._stack.callback(self._undeclare_hot)  # whichever queryable the thread has now
        return ()

    def _declare_hot(self, s):
        """The hot thread's one queryable: on ``*/filter`` (the team key too), into a FIFO channel."""
        return s.declare_queryable(self.keys.filter(ANY_AGENT), zenoh.handlers.FifoChannel(HOT_QUEUE))

    def _redeclare_hot(self, old):
        """A restart's queryable (the old one undeclared first: two would split the queries); None once closing."""
        _quietly(old.undeclare)()
        with self._hot_lock:
            if self._hot_closing:
                return None
            self._hot_queryable = queryable = self._declare_hot(self.session)
        return queryable

    def _undeclare_hot(self):
        with self._hot_lock:
            self._hot_closing = True
            queryable, self._hot_queryable = self._hot_queryable, None
        if queryable is not None:
            _quietly(queryable.undeclare)()

    def _give_up_deciding(self, error: BaseException) -> None:
        """The deciding thread cannot be restarted: leave the election (demote: the gate closes, the
        alive token goes; the member and claim tokens go), so that a standby takes over and clients
        fail over; status still answers, with ``healthy: false``. Its queryable goes first: a channel
        nobody reads would fill and then hold up Zenoh's receiving thread (the status queries too)."""
        self._undeclare_hot()
        with self._hot_lock:  # not while it starts (a stop then would leave start waiting): _open stops it after
            election = self._election if self._election_started else None
        if election is not None:
            election.stop()

    def _on_any_filter(self, query):
        """The hot thread's dispatch: the team key to the team handler, every other to the agent's."""
        if is_team(query.key_expr):
            self._on_team_filter(query)
        else:
            self._on_filter(query)

    def close(self) -> None:
        """Leave the election first (the gate closes, the tokens go), then everything else, the
        session last; idempotent."""
        try:
            self._stack.close()
        except Exception:  # noqa: BLE001 - the session's own close failed: nothing left to do
            log.debug("closing the Zenoh session failed", exc_info=True)

    def __enter__(self) -> "ZenohTransport":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()
