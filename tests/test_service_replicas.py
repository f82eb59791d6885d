"""Issue 15, "Replicas both step every query": exactly one deciding replica per service name.

The election's logic (``rta_service/service/replica.py``, ``Election``) is tried on its own; the
rest on real ``rta-service serve`` processes over Zenoh on 127.0.0.1 (free ports, the demo scenario
and filter, ``--lease-ms 300``), behind an ``rta-service router`` and among peers
(docs/operations.md "Replicas", docs/protocol.md "Replicas and failover"):

1. two replicas: each query gets exactly one OK reply (from the leader, named by the reply's
   attachment); the standby's counters stay at zero; a streamed desired command is published once;
2. a SIGSTOPped standby does not slow the leader's client, and comes back as a standby;
3. a SIGSTOPped leader: the standby answers within a gap bounded by the lease, with a new term and
   the filter state of a reset (the demo filter's latch is gone); the resumed old leader stands by;
4. a killed (-9) leader: the same, faster; the new leader's stream gives the fail-safe until every
   state part is sent again; a restarted replica joins as a standby;
5. the same exactly-once and kill failover among two peers (a lone peer leads for a client-mode session).
"""

from __future__ import annotations

import itertools
import os
import signal
import threading
import time

import pytest
import zenoh

from rta_service.service import protocol as P
from rta_service.service.client import RTAClient, RTAError
from rta_service.service.demo import make_scenario
from rta_service.service.keyexpr import ServiceKeys
from rta_service.service.replica import (DEMOTE, PROMOTE, STAY, Claim, Election, Member, join_rank)
from service_procs import DEMO, READY_TIMEOUT, Proc, ep, free_port

SC = make_scenario()
X0 = SC.initial_state()
LEASE_MS = 300
LEASE_S = LEASE_MS / 1000
# a killed leader's sockets close at once: the lease bounds the worst case (no FIN), plus the
# promotion and scheduling on two loaded cores
KILL_GAP_S = LEASE_S + 0.7
# a stopped leader is dropped once its lease passes (up to one keep-alive interval late)
STOP_GAP_S = LEASE_S + 1.2
SAFE_U = [0.1, 0.0]  # far from the wall: the demo filter passes it through
PUSH_U = [5.0, 0.0]  # beyond u_max = 1: clipped, so the demo filter intervenes and latches


# ====================================================================== 1. the election's logic
def _settled(me: Member, *others: Member) -> Election:
    e = Election()
    for m in others:
        e.add_member(m)
    e.join(me)
    e.settled = e.connected = True
    return e


def test_lone_replica_leads_only_once_settled_and_connected():
    e = Election()
    e.join(Member(5, "a"))
    assert e.decide().action == STAY  # not settled, not connected
    e.settled = True
    assert e.decide().action == STAY  # knows nobody: a replica that lost every link never takes over
    e.connected = True
    d = e.decide()
    assert (d.action, d.term) == (PROMOTE, 1)
    e.promoted(d.term)
    assert e.leading and e.decide().action == STAY and e.view()["role"] == "leader"


def test_the_lowest_rank_standby_promotes_and_only_when_no_claim_is_seen():
    old, new = Member(1, "old"), Member(2, "new")
    e_new = _settled(new, old)
    assert e_new.decide().action == STAY  # the older standby goes first
    e_old = _settled(old, new)
    assert e_old.decide().action == PROMOTE
    e_new.add_claim(Claim(1, old.rank, old.zid))
    e_new.remove_member(old)  # its member token is not what counts while its claim is there
    assert e_new.decide().action == STAY
    e_new.remove_claim(Claim(1, old.rank, old.zid))  # the leader is gone (killed, or its lease passed)
    d = e_new.decide()
    assert (d.action, d.term) == (PROMOTE, 2)  # one more than any term it ever saw


def test_a_joining_replica_ranks_after_every_running_one_whatever_its_clock():
    seen = [Member(1_000, "a"), Member(5_000, "b")]
    assert join_rank(10, seen) == 5_001  # a clock behind the others still ranks last
    assert join_rank(9_000, seen) == 9_000
    e = _settled(Member(join_rank(10, seen), "late"), *seen)
    assert e.decide().action == STAY


def test_when_claims_meet_the_newer_term_wins_then_the_older_rank():
    e = _settled(Member(1, "a"))
    e.promoted(1)
    e.add_claim(Claim(1, 7, "b"))  # same term, higher rank: we stay
    assert e.decide().action == STAY
    e.add_claim(Claim(2, 9, "c"))  # a newer election (we were stopped or cut off): we step down
    assert e.decide().action == DEMOTE
    e.demoted()
    assert not e.leading and e.view()["leader"] == "c" and e.view()["role"] == "standby"
    assert e.decide().action == STAY  # claims are seen: no promotion
    e2 = _settled(Member(8, "z"))
    e2.promoted(3)
    e2.add_claim(Claim(3, 2, "y"))  # same term, older rank
    assert e2.decide().action == DEMOTE


def test_an_echo_of_our_own_withdrawn_claim_does_not_block_promotion():
    e = _settled(Member(1, "a"))
    e.promoted(1)
    e.add_claim(Claim(2, 2, "b"))
    e.demoted()
    e.remove_claim(Claim(2, 2, "b"))
    e.add_claim(Claim(1, 1, "a"))  # our old claim, arriving late
    d = e.decide()
    assert (d.action, d.term) == (PROMOTE, 3)


def test_token_keys_round_trip_and_foreign_keys_are_refused():
    k = ServiceKeys("svc")
    assert k.parse_member(k.member(12, "ab")) == (12, "ab")
    assert k.parse_claim(k.claim(3, 12, "ab")) == (3, 12, "ab")
    for bad in ["rta/svc/replica/x/ab", "rta/svc/replica/-1/ab", "rta/svc/replica/12", "rta/other/replica/1/a",
                "rta/svc/replica/1/a/b", "rta/svc/replica/*/a", "rta/svc/replica/\u00b2/a"]:
        with pytest.raises(ValueError):
            k.parse_member(bad)
    for bad in ["rta/svc/leader/1/2", "rta/svc/leader/a/2/z", "rta/svc/replica/1/2/z"]:
        with pytest.raises(ValueError):
            k.parse_claim(bad)


# ====================================================================== processes
SEQ = itertools.count()  # one seq counter for the module: every request is after the last


def _serve(logs, *where) -> Proc:
    return Proc(["serve", "--scenario", DEMO, "--filter-kind", "demo", "--no-warmup", "--lease-ms", str(LEASE_MS),
                 *where], logs)


class Fleet:
    """Replicas (and a router) of one service; a replica may be replaced (``restart``)."""

    def __init__(self, logs, where: list[str]):
        self.logs, self.where, self.procs, self.replicas = logs, where, [], []

    def add(self) -> Proc:
        p = _serve(self.logs, *self.where)
        self.procs.append(p)
        self.replicas.append(p)
        return p

    def statuses(self, c, timeout: float = 0.5) -> dict[int, dict]:
        try:
            return {st["instance"]["pid"]: st for st in c.status_all(timeout=timeout)}
        except RTAError:
            return {}

    def pair(self, c, timeout: float = 15.0):
        """(leader proc, standby proc, statuses) once both answer, exactly one leads, both agree."""
        end = time.monotonic() + timeout
        live = {p.p.pid: p for p in self.replicas if p.p.poll() is None}
        while True:
            sts = self.statuses(c)
            roles = {pid: st["replica"]["role"] for pid, st in sts.items()}
            leaders = {st["replica"]["leader"] for st in sts.values()}
            if set(sts) == set(live) and sorted(roles.values()) == ["leader", "standby"] and len(leaders) == 1:
                lead = next(pid for pid, r in roles.items() if r == "leader")
                stand = next(pid for pid, r in roles.items() if r == "standby")
                return live[lead], live[stand], sts
            assert time.monotonic() < end, f"no leader/standby pair within {timeout} s: {sts}; {self.logs_tail()}"
            time.sleep(0.05)

    def logs_tail(self) -> str:
        return " | ".join(f"pid {p.p.pid}: {p.stderr()[-600:]}" for p in self.replicas)

    def stop_all(self):
        for p in reversed(self.procs):
            p.stop()


@pytest.fixture(scope="module")
def routed(tmp_path_factory):
    logs = tmp_path_factory.mktemp("replica-logs")
    rport = free_port()
    router = Proc(["router", "--listen", ep(rport), "--lease-ms", str(LEASE_MS)], logs)
    fleet = Fleet(logs, ["--zenoh-mode", "client", "--connect", ep(rport)])
    fleet.procs.append(router)
    try:
        router.wait_line("READY", READY_TIMEOUT)
        for _ in range(2):
            fleet.add()
        for p in fleet.replicas:
            p.wait_line("READY", READY_TIMEOUT)
        with RTAClient(connect=[ep(rport)], mode="client", timeout=0.5) as c:
            c.wait_ready(READY_TIMEOUT)
            fleet.client = c
            yield fleet
    finally:
        fleet.stop_all()


def _body(u=SAFE_U) -> bytes:
    k = next(SEQ)
    return P.encode_filter_request(k, float(k), X0, u, SC.dt, P.JSON)


def _ok_replies(c, key: str, body: bytes) -> list:
    """Every OK reply to one query, from every replica that answers (target ALL, consolidation NONE)."""
    replies = c.session.get(key, payload=body, encoding=zenoh.Encoding(P.JSON), target=zenoh.QueryTarget.ALL,
                            consolidation=zenoh.ConsolidationMode.NONE, timeout=1.0)
    return [r.ok for r in replies if r.ok is not None]


def _counters(st: dict) -> dict:
    return st["counters"]["agent1"]


def _assert_exactly_one_decides(fleet, c, n: int = 20):
    leader, standby, before = fleet.pair(c)
    zid = before[leader.p.pid]["replica"]["zid"]
    for _ in range(n):
        oks = _ok_replies(c, c.keys.filter("agent1"), _body())
        assert len(oks) == 1, f"{len(oks)} OK replies to one query"
        assert P.loads(oks[0].attachment.to_bytes(), P.JSON)["zid"] == zid
    resets = _ok_replies(c, c.keys.agent_reset("agent1"), P.dumps({"v": 1}, P.JSON))
    assert len(resets) == 1
    after = fleet.statuses(c)
    assert _counters(after[leader.p.pid])["requests"] - _counters(before[leader.p.pid])["requests"] == n
    assert _counters(after[standby.p.pid]) == _counters(before[standby.p.pid])  # it decided nothing
    return leader, standby, after


# ====================================================================== 2. exactly one decides
def test_two_replicas_exactly_one_answers_counts_and_publishes(routed):
    c = routed.client
    leader, standby, sts = _assert_exactly_one_decides(routed, c)
    idle = _counters(sts[standby.p.pid])
    assert idle["requests"] == idle["errors"] == idle["safe_published"] == idle["fallbacks"] == 0, idle
    assert idle["latency_us"]["n"] == 0
    assert sts[standby.p.pid]["replica"]["leader"] == sts[leader.p.pid]["replica"]["zid"]
    # streaming: each desired command is published once, by the leader
    got, lock = [], threading.Lock()

    def on_safe(r):
        with lock:
            got.append(r)

    c.subscribe_safe("agent1", on_safe)
    time.sleep(0.3)  # the subscription reaches the router
    t = float(next(SEQ))
    n, seqs = 10, []
    for i in range(n):
        for a in SC.agents:  # every part fresh: each desired command is decided, not a watchdog fail-safe
            c.publish_state(a, t + 0.01 * i, X0[SC.agent_slices[a]], shared=X0[SC.shared_slice])
        time.sleep(0.02)
        seqs.append(next(SEQ))
        c.publish_desired("agent1", SAFE_U, SC.dt, t=t + 0.01 * i, seq=seqs[-1])
        time.sleep(0.02)
    time.sleep(0.3)  # a second copy would have arrived by now
    c.reset()  # disarms the streaming watchdog (it would publish fail-safes once the state is old)
    with lock:
        safe = list(got)
    decided = [r for r in safe if r.fallback != "watchdog"]
    assert sorted(r.seq for r in decided) == seqs, [(r.seq, r.status, r.replica) for r in safe]
    assert {r.replica for r in safe} == {sts[leader.p.pid]["replica"]["zid"]} and all(r.status == "ok" for r in decided)
    after = routed.statuses(c)
    assert _counters(after[leader.p.pid])["safe_published"] - _counters(sts[leader.p.pid])["safe_published"] == len(safe)
    assert _counters(after[standby.p.pid])["safe_published"] == 0


# ====================================================================== 3. a stopped standby costs nothing
def _loop(c, seconds: float, at: float | None = None, action=None, timeout: float = 0.1, u=SAFE_U) -> list[dict]:
    """Requests at 100 Hz for ``seconds``; ``action()`` once at ``at`` s. Records: done (s), ok, reply."""
    out, t0, fired = [], time.monotonic(), action is None
    while (now := time.monotonic()) - t0 < seconds:
        if not fired and now - t0 >= at:
            action()
            fired = True
            out.append({"done": time.monotonic() - t0, "signal": True})
        a = time.monotonic()
        k = next(SEQ)
        try:
            r = c.filter("agent1", X0, u, SC.dt, t=float(k), seq=k, timeout=timeout)
            rec = {"ok": r.status == "ok", "reply": r}
        except RTAError as exc:
            rec = {"ok": False, "error": type(exc).__name__}
        rec["done"], rec["took"] = time.monotonic() - t0, time.monotonic() - a
        out.append(rec)
        time.sleep(max(0.0, 0.01 - rec["took"]))
    return out


def _kill(pid: int) -> None:
    os.kill(pid, signal.SIGKILL)


def _longest_gap(recs: list[dict]) -> float:
    done = [r["done"] for r in recs if r.get("ok")]
    return max(b - a for a, b in zip(done, done[1:]))


def test_stopped_standby_does_not_slow_the_leader_and_returns_as_standby(routed):
    c = routed.client
    leader, standby, sts = routed.pair(c)
    timeout = 0.5
    before = _loop(c, 1.0, timeout=timeout)
    os.kill(standby.p.pid, signal.SIGSTOP)
    try:
        after = _loop(c, 1.5, timeout=timeout)
    finally:
        os.kill(standby.p.pid, signal.SIGCONT)
    assert all(r["ok"] for r in before) and all(r["ok"] for r in after), [r for r in after if not r["ok"]][:3]
    # a client that waited for the stopped standby would take the whole timeout on each request
    assert max(r["took"] for r in after) < 0.5 * timeout, max(r["took"] for r in after)
    assert len(after) >= 0.7 * 1.5 * len(before), (len(before), len(after))
    # resumed, it has lost its links: it reconnects and stands by again, the leader is not preempted
    leader2, standby2, sts2 = routed.pair(c)
    assert (leader2, standby2) == (leader, standby), routed.logs_tail()
    assert sts2[leader.p.pid]["replica"]["term"] == sts[leader.p.pid]["replica"]["term"]
    assert sts2[leader.p.pid]["replica"]["promotions"] == sts[leader.p.pid]["replica"]["promotions"]


# ====================================================================== 4./5. failover
def _failover(fleet, c, hit, bound_s: float):
    """Latch the leader's agent1 filter, run the 100 Hz loop, ``hit(pid)`` the leader: the standby must
    answer within ``bound_s`` with a new term and the filter state of a reset."""
    leader, standby, sts = fleet.pair(c)
    old, new = sts[leader.p.pid]["replica"], sts[standby.p.pid]["replica"]
    k = next(SEQ)
    pushed = c.filter("agent1", X0, PUSH_U, SC.dt, t=float(k), seq=k)
    assert pushed.intervening and pushed.replica == old["zid"] and pushed.term == old["term"]
    assert "latched" in _loop(c, 0.05)[0]["reply"].active  # the leader's filter state: latched
    decided_before = _counters(fleet.statuses(c)[standby.p.pid])["requests"]
    recs = _loop(c, 0.5 + bound_s + 1.0, at=0.5, action=lambda: hit(leader.p.pid))
    i = next(i for i, r in enumerate(recs) if r.get("signal"))
    t_sig = recs[i]["done"]
    new_oks = [r for r in recs[i + 1:] if r.get("ok") and r["reply"].replica == new["zid"]]
    assert new_oks, "the standby never answered"
    first = new_oks[0]
    assert first["done"] - t_sig <= bound_s, first["done"] - t_sig
    assert _longest_gap(recs) <= bound_s, _longest_gap(recs)
    # the new leader: one term more, every agent from its filter's initial state (no latch)
    assert first["reply"].term == old["term"] + 1
    assert all("latched" not in r["reply"].active for r in new_oks)
    # after its first answer every answer is its own
    j = recs.index(first)
    assert all(r["reply"].replica == new["zid"] for r in recs[j:] if r.get("ok"))
    st = fleet.statuses(c)[standby.p.pid]
    assert st["replica"]["role"] == "leader" and st["replica"]["term"] == old["term"] + 1
    # its counters count what it decided: nothing while it stood by, then each request it answered, and
    # no more than were sent after the signal (a reply may come after the client's timeout)
    sent_after = sum(1 for r in recs[i + 1:] if "reply" in r or "error" in r)
    decided = _counters(st)["requests"] - decided_before
    assert len(new_oks) <= decided <= sent_after, (len(new_oks), decided, sent_after)
    return leader, standby


def test_sigstopped_leader_the_standby_takes_over_and_the_resumed_one_stands_by(routed):
    c = routed.client
    stopped = []

    def stop(pid):
        stopped.append(pid)
        os.kill(pid, signal.SIGSTOP)

    try:
        leader, standby = _failover(routed, c, stop, STOP_GAP_S)
    finally:
        for pid in stopped:
            os.kill(pid, signal.SIGCONT)
    # the resumed old leader sees the newer term and steps down (reset): it never preempts
    lead2, stand2, sts = routed.pair(c)
    assert (lead2, stand2) == (standby, leader), routed.logs_tail()
    assert sts[leader.p.pid]["replica"]["term"] == sts[standby.p.pid]["replica"]["term"]
    _assert_exactly_one_decides(routed, c, n=5)


def _publish_parts(c, t: float) -> None:
    for a in SC.agents:
        c.publish_state(a, t, X0[SC.agent_slices[a]], shared=X0[SC.shared_slice])


def _safe_for(got: list, lock, seq: int, ok: bool, timeout: float = 3.0):
    """The ``safe`` messages with desired ``seq`` (the watchdog's carry the last desired seq too): the
    decided ones (``ok``), else every one."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with lock:
            hit = [r for r in got if r.seq == seq and (r.status == "ok" or not ok)]
        if hit:
            return hit
        time.sleep(0.02)
    raise AssertionError(f"no safe message for desired seq {seq}: {[(r.seq, r.fallback) for r in got]}")


def test_killed_leader_the_standby_takes_over_and_a_restarted_replica_stands_by(routed):
    c = routed.client
    _publish_parts(c, float(next(SEQ)))  # the old leader holds every state part
    time.sleep(0.1)
    leader, standby = _failover(routed, c, _kill, KILL_GAP_S)
    # streaming after the failover: the new leader holds no fresh state part (none it heard as a standby;
    # those of an earlier term of its own are past their deadline): a fail-safe until every part is sent
    # again, then it decides
    got, lock = [], threading.Lock()

    def on_safe(r):
        with lock:
            got.append(r)

    new_zid = routed.statuses(c)[standby.p.pid]["replica"]["zid"]
    c.subscribe_safe("agent1", on_safe)
    time.sleep(0.3)
    t, k = float(next(SEQ)), next(SEQ)
    c.publish_desired("agent1", SAFE_U, SC.dt, t=t, seq=k)
    first = _safe_for(got, lock, k, ok=False)
    assert first[0].status == "fail_safe" and first[0].replica == new_zid, first[0]
    assert first[0].fallback in ("no_state", "watchdog", "stale_state"), first[0]
    assert all(r.status == "fail_safe" for r in first), first  # never decided from the old leader's parts
    _publish_parts(c, t + 0.01)
    time.sleep(0.2)
    k = next(SEQ)
    c.publish_desired("agent1", SAFE_U, SC.dt, t=t + 0.02, seq=k)
    decided = _safe_for(got, lock, k, ok=True)
    assert [(r.fallback, r.replica) for r in decided] == [(None, new_zid)]
    c.reset()  # disarm the new leader's watchdog
    leader.p.wait(10)
    routed.replicas.remove(leader)
    fresh = routed.add()
    fresh.wait_line("READY", READY_TIMEOUT)
    lead2, stand2, sts = routed.pair(c)
    assert (lead2, stand2) == (standby, fresh)
    assert sts[fresh.p.pid]["replica"]["rank"] > sts[standby.p.pid]["replica"]["rank"]
    _assert_exactly_one_decides(routed, c, n=5)


def test_peers_exactly_one_decides_and_a_killed_leader_fails_over(tmp_path):
    p1, p2 = free_port(), free_port()
    fleet = Fleet(tmp_path, [])
    try:
        fleet.where = ["--listen", ep(p1)]
        first = fleet.add()
        first.wait_line("READY", READY_TIMEOUT)
        # alone, it leads once something connects: here a client-mode session (no peer, no router)
        with RTAClient(connect=[ep(p1)], mode="client", timeout=0.5) as lone:
            lone.wait_ready(10.0)
            assert lone.status()["replica"]["role"] == "leader"
        fleet.where = ["--listen", ep(p2), "--connect", ep(p1)]
        fleet.add().wait_line("READY", READY_TIMEOUT)
        with RTAClient(connect=[ep(p1), ep(p2)], timeout=0.5) as c:
            c.wait_ready(READY_TIMEOUT)
            leader, _, _ = _assert_exactly_one_decides(fleet, c, n=10)
            assert leader is first  # the older replica leads: the newer one joined as a standby
            _failover(fleet, c, _kill, KILL_GAP_S)
    finally:
        fleet.stop_all()


def test_a_replica_that_starts_leading_decides_from_no_part_of_an_earlier_term():
    """_promote forgets the state parts (host.forget_state): fresh parts of an earlier term of the
    same replica would otherwise be decided from, as if the stream had never stopped."""
    from rta_service.service.config import ServiceConfig
    from rta_service.service.host import NullOutlet, ServiceHost
    from rta_service.service.zenoh_transport import ZenohTransport

    sc = make_scenario()
    host = ServiceHost(sc, ServiceConfig(scenario="demo", filter_kind="demo", warmup=False, deadline=60.0))
    host.attach(NullOutlet())
    x = sc.initial_state()
    for a in sc.agents:
        msg = {"v": 1, "t": 0.0, "x": x[sc.agent_slices[a]].tolist()}
        if a == sc.agents[0]:
            msg["shared"] = x[sc.shared_slice].tolist()
        assert host.handle_state(a, P.dumps(msg), None) is None

    def desired(seq):
        return host.handle_desired(sc.agents[0], P.dumps({"v": 1, "seq": seq, "t": 0.0, "u_des": [1.0, 0.5],
                                                           "dt": sc.dt}), None)

    assert desired(1)["status"] == "ok"  # every part fresh (deadline 60 s)
    transport = ZenohTransport.__new__(ZenohTransport)  # only _promote's host calls, no session
    transport.host, transport.keys = host, ServiceKeys("rta")

    class _Session:
        def zid(self):
            return "z"

        def liveliness(self):
            return self

        def declare_token(self, key):
            return object()

    transport.session = _Session()
    transport._promote(2)
    r = desired(1)
    assert r["status"] == P.STATUS_FAIL_SAFE and r["fallback"] == P.FALLBACK_NO_STATE, r
