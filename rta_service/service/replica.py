"""Exactly one deciding replica per service name: a leader election through Zenoh liveliness tokens.

Why: behind a router (or among peers) every ``rta-service serve`` with the same service name
receives every query and every stream message. Without an election each one steps its own
filter state and publishes every safe command (twice with two replicas).

The rule (docs/operations.md, "Replicas"):

* Each replica declares a **member** token ``rta/<svc>/replica/<rank>/<zid>`` while it runs.
  ``rank`` is chosen when it joins: its start time in ns, raised above every rank it saw then
  (:func:`join_rank`), so a replica that (re)starts ranks after every running one whatever the
  clocks say, and so never preempts a running leader.
* The leading replica also declares a **claim** ``rta/<svc>/leader/<term>/<rank>/<zid>``.
  ``term`` counts the elections: one more than the highest term this replica ever saw.
* A standby **promotes** when it is connected (an open Zenoh transport: a router, peer or client)
  and has settled (:data:`SETTLE_S` since it joined, since its last new transport, and since
  its own process last ran late by :data:`FROZEN_S`, for the others' tokens to reach it), it sees
  no other replica's claim, and it is the lowest-rank member it sees. A killed leader's tokens vanish at once (its sockets close); a stopped, hung or
  cut-off one's when its link lease expires (``[zenoh] lease_ms``). The connection rule is what
  keeps a replica that was itself stopped or cut off from taking over: on resuming, it has lost
  every link (and so every other token) and may not lead before it has reconnected and heard
  the running leader's claim again. (A lone peer-mode service therefore leads from its first
  client's connection on, :data:`SETTLE_S` later.)
* A leader **demotes** when it sees a claim that beats its own (:meth:`Claim.precedence`): a
  higher term, or the same term and a lower (rank, zid). After a split brain heals the newer
  election wins, so a resumed (SIGCONT) old leader steps down instead of taking over again; two
  replicas that promoted at once (the same term) keep the older one.

:class:`Election` is the decision logic, pure (no Zenoh, no clock: its tests drive it directly);
:class:`ReplicaElection` is the Zenoh glue: the tokens, the liveliness subscribers, and one thread
that applies each decision through the transport's ``on_promote(term)`` / ``on_demote()``.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable

from rta_service.service.keyexpr import ServiceKeys

log = logging.getLogger("rta_service.service")

LEADER, STANDBY = "leader", "standby"
PROMOTE, DEMOTE, STAY = "promote", "demote", "stay"
# How long a joining replica waits before it may lead: the running replicas' tokens reach it by
# then (on loopback and through a router they arrive within milliseconds of the session's open,
# which connects first). A replica that missed them anyway (not yet connected) is a short split
# brain, ended by the claim rule as soon as the two see each other.
SETTLE_S = 0.2
GET_TIMEOUT_S = 2.0  # the start-up liveliness query (what the running replicas hold)
TICK_S = 0.05  # the election thread wakes at least this often, so that it notices when it did not
# A wake this much later than due means this process was stopped (SIGSTOP), hung or starved: the
# links it had may be gone on the other side, and the tokens it is about to lose are no news of a
# dead leader. It settles again (SETTLE_S) before it may lead. (Only ever a delay, never a promotion.)
FROZEN_S = 0.25


@dataclass(frozen=True, order=True)
class Member:
    """A running replica: its ``rank`` (the lowest standby leads next) and its Zenoh id."""

    rank: int
    zid: str


@dataclass(frozen=True)
class Claim:
    """A leader's claim: the election ``term`` it won, its rank and its Zenoh id."""

    term: int
    rank: int
    zid: str

    def precedence(self) -> tuple:
        """Where claims meet (a split brain), the smallest leads: the highest term, then the lowest
        (rank, zid)."""
        return (-self.term, self.rank, self.zid)


@dataclass(frozen=True)
class Decision:
    action: str  # PROMOTE, DEMOTE or STAY
    term: int | None = None  # PROMOTE: the term to claim


def join_rank(now_ns: int, seen: Iterable[Member]) -> int:
    """The rank of a joining replica: its start time in ns, but above every member it sees."""
    return max([int(now_ns)] + [m.rank + 1 for m in seen])


class Election:
    """One replica's view of the tokens and its role; every method is pure bookkeeping.

    Feed it the member and claim tokens as they appear and go (``add_*`` / ``remove_*``), call
    :meth:`join` once with this replica's member, set ``settled`` once the settle time is over,
    and apply what :meth:`decide` says, then record it (:meth:`promoted` / :meth:`demoted`).
    """

    def __init__(self) -> None:
        self.me: Member | None = None
        self.members: set[Member] = set()
        self.claims: set[Claim] = set()
        self.max_term = 0  # the highest term ever seen: a new election's term is one more
        self.claim: Claim | None = None  # ours, while leading
        self.settled = False
        self.connected = False  # an open transport to a router or peer: without one we know nobody

    # ---------------------------------------------------------------- the tokens
    def join(self, me: Member) -> None:
        self.me = me
        self.members.add(me)

    def add_member(self, m: Member) -> None:
        self.members.add(m)

    def remove_member(self, m: Member) -> None:
        self.members.discard(m)

    def add_claim(self, c: Claim) -> None:
        self.max_term = max(self.max_term, c.term)
        if self.me is not None and c.zid == self.me.zid and c != self.claim:
            return  # a late echo of a claim of ours we have withdrawn
        self.claims.add(c)

    def remove_claim(self, c: Claim) -> None:
        self.claims.discard(c)

    # ---------------------------------------------------------------- the decision
    @property
    def leading(self) -> bool:
        return self.claim is not None

    def leader(self) -> Claim | None:
        """The claim that leads among those seen (ours included), None when there is none."""
        seen = self.claims | ({self.claim} if self.claim else set())
        return min(seen, key=Claim.precedence, default=None)

    def decide(self) -> Decision:
        me = self.me
        if me is None:
            return Decision(STAY)
        if self.claim is not None:
            return Decision(DEMOTE) if self.leader() != self.claim else Decision(STAY)
        if not (self.settled and self.connected) or any(c.zid != me.zid for c in self.claims):
            return Decision(STAY)  # someone leads (or may: we may not have heard of them yet)
        if min(self.members | {me}) != me:
            return Decision(STAY)  # a lower-rank standby goes first (or its lease runs out)
        return Decision(PROMOTE, self.max_term + 1)

    def promoted(self, term: int) -> Claim:
        assert self.me is not None
        self.claim = Claim(int(term), self.me.rank, self.me.zid)
        self.max_term = max(self.max_term, self.claim.term)
        self.claims.add(self.claim)
        return self.claim

    def demoted(self) -> None:
        if self.claim is not None:
            self.claims.discard(self.claim)
        self.claim = None

    def view(self) -> dict:
        """The status' ``replica`` fields this logic knows (role, rank, term, leader, replicas)."""
        lead = self.leader()
        return {"role": LEADER if self.leading else STANDBY,
                "rank": None if self.me is None else self.me.rank,
                "term": None if lead is None else lead.term,
                "leader": None if lead is None else lead.zid,
                "replicas": [{"rank": m.rank, "zid": m.zid} for m in sorted(self.members)]}


def _kind_is_put(sample: Any) -> bool:
    return str(sample.kind).rsplit(".", 1)[-1] == "PUT"  # zenoh.SampleKind.PUT, without importing zenoh


class ReplicaElection:
    """The election on one Zenoh session: this replica's tokens and its view of the others'.

    ``on_promote(term)`` runs when this replica starts leading (its claim is declared already),
    ``on_demote()`` when it stops (before its claim is withdrawn); both on the election's own
    thread, one at a time, never on a Zenoh callback thread. :meth:`start` returns once the first
    decision after the settle time is applied (a lone replica with a link, e.g. to a router, leads
    by then; a lone peer with no link yet stands by until something connects).
    """

    def __init__(self, session: Any, keys: ServiceKeys, on_promote: Callable[[int], None],
                 on_demote: Callable[[], None], settle_s: float = SETTLE_S, clock_ns: Callable[[], int] = time.time_ns):
        self.session = session
        self.keys = keys
        self.on_promote = on_promote
        self.on_demote = on_demote
        self.settle_s = float(settle_s)
        self.clock_ns = clock_ns
        self.election = Election()
        self.zid = str(session.zid())
        self._cv = threading.Condition()
        self._stopping = False
        self._ready = threading.Event()
        self._settle_at = 0.0
        self._last_wake = time.monotonic()
        self._since = time.monotonic()
        self.promotions = 0
        self._subs: list[Any] = []
        self._transports: set[str] = set()  # the zids of the open transports (routers, peers, clients)
        self._member_token = None
        self._claim_token = None
        self._thread: threading.Thread | None = None

    # ---------------------------------------------------------------- liveliness callbacks
    def _on_member(self, sample) -> None:
        try:
            m = Member(*self.keys.parse_member(sample.key_expr))
        except ValueError:
            log.debug("ignoring a foreign member token %s", sample.key_expr)
            return
        with self._cv:
            (self.election.add_member if _kind_is_put(sample) else self.election.remove_member)(m)
            self._cv.notify_all()

    def _on_claim(self, sample) -> None:
        try:
            c = Claim(*self.keys.parse_claim(sample.key_expr))
        except ValueError:
            log.debug("ignoring a foreign claim token %s", sample.key_expr)
            return
        with self._cv:
            (self.election.add_claim if _kind_is_put(sample) else self.election.remove_claim)(c)
            self._cv.notify_all()

    def _on_transport(self, event) -> None:
        zid = str(event.transport.zid)
        with self._cv:
            if _kind_is_put(event):
                self._transports.add(zid)
                self._unsettle(time.monotonic())  # a new link brings tokens we have not heard yet
            else:
                self._transports.discard(zid)
            self.election.connected = bool(self._transports)
            self._cv.notify_all()

    # ---------------------------------------------------------------- lifecycle
    def start(self, timeout: float = 10.0) -> "ReplicaElection":
        live = self.session.liveliness()
        self._subs = [self.session.info.declare_transport_events_listener(self._on_transport, history=True),
                      live.declare_subscriber(self.keys.members, self._on_member, history=True),
                      live.declare_subscriber(self.keys.claims, self._on_claim, history=True)]
        # what the running replicas hold, for certain, before we pick a rank
        for key, on in ((self.keys.members, self._on_member), (self.keys.claims, self._on_claim)):
            for reply in live.get(key, timeout=GET_TIMEOUT_S):
                if reply.ok is not None:
                    on(reply.ok)
        with self._cv:
            me = Member(join_rank(self.clock_ns(), self.election.members), self.zid)
            self.election.join(me)
            self._settle_at = max(self._settle_at, time.monotonic() + self.settle_s)
        self._member_token = live.declare_token(self.keys.member(me.rank, me.zid))
        self._last_wake = time.monotonic()  # the start-up query's time is no freeze
        self._thread = threading.Thread(target=self._run, name="rta-replica-election", daemon=True)
        self._thread.start()
        if not self._ready.wait(self.settle_s + timeout):
            raise RuntimeError(f"the replica election did not settle within {self.settle_s + timeout} s")
        return self

    def _unsettle(self, now: float) -> None:
        self.election.settled = False
        self._settle_at = max(self._settle_at, now + self.settle_s)

    def _next_decision(self) -> Decision | None:
        """Wait for a decision that changes the role (None: stopping)."""
        with self._cv:
            while not self._stopping:
                now = time.monotonic()
                if now - self._last_wake > FROZEN_S:  # we were stopped or starved: settle again
                    self._unsettle(now)
                self._last_wake = now
                left = self._settle_at - now
                if not self.election.settled and left <= 0:
                    self.election.settled = True
                d = self.election.decide()
                if d.action != STAY:
                    return d
                if self.election.settled:
                    self._ready.set()
                self._cv.wait(TICK_S if self.election.settled else min(left, TICK_S))
            return None

    def _connected_now(self) -> bool:
        """Whether the session has an open transport (a router, peer or client) right now: asked of
        Zenoh, not taken from the transport events, which may come after the token withdrawals of the
        same lost link. (``peers_zid`` would miss a client-mode session connected to this peer.)
        eclipse-zenoh 1.10.2's ``transports()`` panics on a lowlatency link ("there is no reactor
        running"); then the transport events' own count answers (a panic would end this thread,
        and with it every promotion: the service would never answer)."""
        try:
            return bool(list(self.session.info.transports()))
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException:  # noqa: BLE001 - pyo3's PanicException derives from BaseException
            log.debug("session.info.transports() failed; using the transport events", exc_info=True)
            with self._cv:
                return bool(self._transports)

    def _run(self) -> None:
        while (d := self._next_decision()) is not None:
            if d.action == PROMOTE and not self._connected_now():
                time.sleep(TICK_S)  # lost every link: not news of a dead leader
                continue
            try:
                self._apply(d)
            except Exception:  # noqa: BLE001 - a failed transition is retried on the next event
                log.exception("replica transition %s failed", d.action)
                time.sleep(0.05)
            if d.action == PROMOTE:
                self._ready.set()

    def _apply(self, d: Decision) -> None:
        live = self.session.liveliness()
        if d.action == PROMOTE:
            me = self.election.me
            token = live.declare_token(self.keys.claim(d.term, me.rank, me.zid))
            with self._cv:
                self.election.promoted(d.term)
                self._claim_token, self._since = token, time.monotonic()
                self.promotions += 1
            log.info("replica %s leads (term %d)", self.zid, d.term)
            try:
                self.on_promote(d.term)
            except BaseException:  # a claim nobody decides under would keep every standby waiting
                try:
                    self.on_demote()
                finally:
                    self._withdraw_claim()
                raise
        else:
            self.on_demote()
            self._withdraw_claim()
            log.warning("replica %s stands by (a newer leader: %s)", self.zid, self.election.leader())

    def _withdraw_claim(self) -> None:
        with self._cv:
            token, self._claim_token = self._claim_token, None
            self.election.demoted()
            self._since = time.monotonic()
        if token is not None:
            token.undeclare()

    def stop(self) -> None:
        """Stop leading (``on_demote``) and withdraw every token; idempotent."""
        with self._cv:
            self._stopping = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(10)
        if self.election.leading:
            try:
                self.on_demote()
            finally:
                self._withdraw_claim()
        for entity in [self._member_token, *self._subs]:
            try:
                if entity is not None:
                    entity.undeclare()
            except Exception:  # noqa: BLE001 - shutting down: nothing left to tell
                pass
        self._member_token, self._subs = None, []

    # ---------------------------------------------------------------- status
    def describe(self) -> dict:
        """The status' ``replica``: role, rank, term, leader, replicas, since_s, promotions, zid."""
        with self._cv:
            out = self.election.view()
            out.update(zid=self.zid, since_s=time.monotonic() - self._since, promotions=self.promotions,
                       connected=self.election.connected)
        return out
