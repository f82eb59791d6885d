"""The supervised deciding thread of ``[service] spin_us`` (rta_service/service/spin_wait.py
``HotDecider``; docs/operations.md "When the deciding thread fails").

Defect: every filter and team query of a service with ``spin_us`` is decided on one thread
(``rta-decide``). A receive error that was not the channel's close ended it with a log line, and
from then on the service answered no filter query while its liveliness token, its status
(all well) and everything else stayed up: fail-silent. Now the thread is restarted on a new
queryable (bounded: ``RESTARTS`` within ``RESTART_WINDOW_S``), and past that the replica leaves
the election (its tokens go, a standby takes over) and its status says ``healthy: false``.

Real in-process services (``RTAServer``, the numpy demo filters: fast to start) on real Zenoh
sessions over loopback TCP, and a real client session. The break is injected between the real
FIFO channel and the thread: the transport's queryable is wrapped so that its receive raises
(as ``tests/test_low_latency.py``'s broken-receive test does for ``serve_hot`` alone).
"""

from __future__ import annotations

import threading
import time

import pytest
import zenoh

from rta_service.service import config as C
from rta_service.service import zenoh_transport as ZT
from rta_service.service.client import RTAClient, RTAError, RTAUnavailable
from rta_service.service.demo import make_scenario
from rta_service.service.health import HealthOptions, Unhealthy, check
from rta_service.service.server import RTAServer
from rta_service.service.spin_wait import RESTARTS
from service_procs import ep, free_port

SC = make_scenario()
# The clients' timeout is longer than both: a query left hanging at the break (not finished when its
# channel goes) would cost a timeout, and the test
TIMEOUT_S = 2.0
RECOVER_S = 1.0  # from the break to the first answered query (the restart itself takes milliseconds)
FAIL_OVER_S = 1.5  # from the break to the standby's first answer (restarts spent, tokens withdrawn, promotion)


class _BreakingReceive:
    """A real FIFO queryable whose receive raises while its transport has breaks left (one per raise)."""

    def __init__(self, queryable, breaks: dict, transport):
        # the queryable kept: dropping it would undeclare it (its channel closes)
        self.queryable, self._channel = queryable, queryable.handler
        self._breaks, self._transport = breaks, transport

    @property
    def handler(self):  # not an attribute: a cycle would keep the channel (and its queries) until the GC runs
        return self

    def _check(self):
        if self._breaks.get(self._transport, 0) > 0:
            self._breaks[self._transport] -= 1
            raise RuntimeError("the receive broke")

    def try_recv(self):
        self._check()
        return self._channel.try_recv()

    def recv(self):
        self._check()
        return self._channel.recv()

    def undeclare(self):
        self.queryable.undeclare()


@pytest.fixture
def breaks(monkeypatch) -> dict:
    """transport -> how many of its next receives raise (every hot queryable, a restart's too, is wrapped)."""
    out: dict = {}
    real = ZT.ZenohTransport._declare_hot
    monkeypatch.setattr(ZT.ZenohTransport, "_declare_hot", lambda self, s: _BreakingReceive(real(self, s), out, self))
    return out


def _server(name: str, connect=()) -> tuple[RTAServer, int]:
    port = free_port()
    cfg = C.from_dict({"service": {"name": name, "spin_us": 1000, "warmup": False}, "filter": {"kind": "demo"},
                       "zenoh": {"listen": [ep(port)], "connect": [ep(p) for p in connect]}})
    return RTAServer(SC, cfg).start(), port


class _Requests:
    """agent1's requests with a rising seq and t (a lost one does not move the service's floor)."""

    def __init__(self, client: RTAClient):
        self.client, self.seq = client, 0

    def send(self):
        self.seq += 1
        return self.client.filter("agent1", SC.initial_state(), [0.5, 0.0], SC.dt, t=0.01 * self.seq, seq=self.seq)

    def first_answer(self, within_s: float, by: str | None = None):
        """The first reply (by the replica ``by``, if named) within ``within_s``; AssertionError otherwise."""
        end, failures = time.monotonic() + within_s, []
        while time.monotonic() < end:
            try:
                r = self.send()
            except RTAError as exc:  # the gap: no queryable, or the query lost with the broken channel
                failures.append(type(exc).__name__)
                continue
            if by is None or r.replica == by:
                return r
        raise AssertionError(f"no answer within {within_s} s (failures: {failures[-5:]})")


def _status_of(client: RTAClient, zid: str) -> dict:
    (status,) = [s for s in client.status_all(2.0) if s["instance"]["zid"] == zid]
    return status


def _break(requests: _Requests, breaks: dict, transport, n: int):
    """Arm ``n`` receive failures, then wake the thread with one query: blocked in the channel's recv,
    it answers it and its next receive raises; still in its spin after the last query, it raises at
    once (and that query may find no queryable)."""
    breaks[transport] = n
    try:
        requests.send()
    except RTAError:
        pass


def test_a_broken_receive_is_restarted_and_filter_queries_are_answered_again(breaks):
    server, port = _server("hotrestart")
    client = RTAClient(connect=[ep(port)], service="hotrestart", timeout=TIMEOUT_S)
    try:
        client.wait_ready(10.0)
        requests = _Requests(client)
        _break(requests, breaks, server.transport, 1)
        t0 = time.monotonic()
        r = requests.first_answer(RECOVER_S)
        assert r.status == "ok" and time.monotonic() - t0 < RECOVER_S
        assert breaks[server.transport] == 0  # the break did happen (the thread received after it)
        replica = client.status()["replica"]
        assert replica["healthy"] is True and replica["role"] == "leader"
        assert replica["decide_restarts"] == 1 and "the receive broke" in replica["decide_error"]
        # the restarted thread keeps deciding, team requests too (the one queryable takes both keys)
        team = client.filter_team({"agent2": [0.3, 0.1], "agent3": [1.0, 0.0]}, SC.initial_state(), SC.dt,
                                  t=0.01 * (requests.seq + 1), seq=requests.seq + 1)
        assert sorted(team.replies) == ["agent2", "agent3"] and not team.errors
    finally:
        client.close()
        server.stop()


def test_past_its_restarts_a_replica_hands_over_to_the_standby(breaks):
    """The leader's receive breaks for good: after RESTARTS restarts it leaves the election, the
    standby (running beside it) leads and answers, and the broken one says so in its status and to
    ``rta-service health --zid``."""
    leader, port_a = _server("hotfail")
    standby, port_b = _server("hotfail", connect=[port_a])
    client = RTAClient(connect=[ep(port_a), ep(port_b)], service="hotfail", timeout=TIMEOUT_S)
    try:
        client.wait_ready(10.0)
        requests = _Requests(client)
        zid_a, zid_b = leader.transport.instance_id(), standby.transport.instance_id()
        first = requests.first_answer(5.0, by=zid_a)
        assert _status_of(client, zid_b)["replica"]["role"] == "standby"
        _break(requests, breaks, leader.transport, 10**6)
        t0 = time.monotonic()
        r = requests.first_answer(FAIL_OVER_S, by=zid_b)
        assert r.status == "ok" and r.term > first.term and time.monotonic() - t0 < FAIL_OVER_S
        broken, survivor = _status_of(client, zid_a)["replica"], _status_of(client, zid_b)["replica"]
        assert broken["healthy"] is False and broken["role"] == "standby"
        assert broken["decide_restarts"] == RESTARTS and "the receive broke" in broken["decide_error"]
        assert survivor["healthy"] is True and survivor["role"] == "leader" and survivor["leader"] == zid_b
        assert [m["zid"] for m in survivor["replicas"]] == [zid_b]  # the broken one's member token is gone
        settings = C.ZenohSettings(listen=[], connect=[ep(port_a), ep(port_b)], extra={"listen/endpoints": []})
        with pytest.raises(Unhealthy, match="healthy: false"):
            check(HealthOptions(settings, "hotfail", zid=zid_a, timeout=2.0))
        assert check(HealthOptions(settings, "hotfail", zid=zid_b, timeout=2.0))["instance"]["zid"] == zid_b
    finally:
        client.close()
        standby.stop()
        leader.stop()


def test_a_lone_replica_that_gives_up_withdraws_its_token(breaks):
    """No standby: the token goes (clients see the service unavailable, not a silent one), the status
    still answers and says why, and the service still stops cleanly."""
    server, port = _server("hotlone")
    client = RTAClient(connect=[ep(port)], service="hotlone", timeout=TIMEOUT_S)
    try:
        client.wait_ready(10.0)
        requests = _Requests(client)
        _break(requests, breaks, server.transport, 10**6)
        end = time.monotonic() + FAIL_OVER_S
        while client.alive and time.monotonic() < end:
            time.sleep(0.01)
        assert not client.alive
        with pytest.raises(RTAUnavailable):
            requests.send()
        replica = client.status()["replica"]
        assert replica["healthy"] is False and replica["role"] == "standby" and replica["decide_restarts"] == RESTARTS
    finally:
        client.close()
        t0 = time.monotonic()
        server.stop()
        assert time.monotonic() - t0 < 5.0


def test_a_channel_closed_while_the_service_runs_is_a_failure_and_restarted():
    """Only the transport's own close ends the thread quietly: a filter queryable undeclared under a
    running service (its channel closed) is restarted like a receive error."""
    server, port = _server("hotclosed")
    client = RTAClient(connect=[ep(port)], service="hotclosed", timeout=TIMEOUT_S)
    try:
        client.wait_ready(10.0)
        requests = _Requests(client)
        assert requests.send().status == "ok"
        server.transport._hot_queryable.undeclare()  # not by the transport's close
        assert requests.first_answer(RECOVER_S).status == "ok"
        replica = client.status()["replica"]
        assert replica["healthy"] is True and replica["decide_restarts"] == 1
        assert "closed while the service was running" in replica["decide_error"]
    finally:
        client.close()
        server.stop()


def test_a_replica_whose_thread_fails_while_it_starts_never_leads(monkeypatch):
    """Every receive breaks from the first: the thread gives up within milliseconds, before the
    election has started; the replica still starts (its status answers), but never leads."""
    real = ZT.ZenohTransport._declare_hot
    always = {"any": 10**6}
    monkeypatch.setattr(ZT.ZenohTransport, "_declare_hot", lambda self, s: _BreakingReceive(real(self, s), always, "any"))
    server, port = _server("hotstart")
    client = RTAClient(connect=[ep(port)], service="hotstart", timeout=TIMEOUT_S)
    try:
        with pytest.raises(RTAUnavailable):
            client.wait_ready(1.0)  # a lone peer leads 0.2 s after its first link: this one never does
        replica = client.status()["replica"]
        assert replica["healthy"] is False and replica["role"] == "standby" and replica["promotions"] == 0
        assert replica["decide_restarts"] == RESTARTS and "the receive broke" in replica["decide_error"]
    finally:
        client.close()
        server.stop()


HOT_KEY = "rta/hotdecider/agent1/filter"


class _Panic(BaseException):
    """What pyo3 raises for a Rust panic (``PanicException`` derives from BaseException, not Exception)."""


class _Clock:
    def __init__(self, step_s: float):
        self.now, self.step_s = 0.0, step_s

    def __call__(self) -> float:
        self.now += self.step_s
        return self.now


@pytest.mark.parametrize("clock_step_s,healthy", [(0.0, False), (61.0, True)], ids=["within-the-window", "spread-out"])
def test_the_restart_budget_is_counted_within_its_window(clock_step_s, healthy):
    """``HotDecider`` on a real Zenoh FIFO queryable: a handler that lets a panic through (a
    BaseException) and receives that break, five failures in all. Within one window the fourth
    gives up (``give_up`` once, with the error); spread over more than the window each is restarted
    and the thread still answers."""
    from rta_service.service.spin_wait import RESTART_WINDOW_S, HotDecider

    assert RESTART_WINDOW_S < 61.0
    session = zenoh.open(C.zenoh_config(C.ZenohSettings(listen=[ep(free_port())])))
    failures, gave_up = {"n": 5}, []
    breaks: dict = {}

    def declare(broken: int = 0):
        key = object()  # each queryable its own breaks (dropping an old one's queue must not take the new one's)
        breaks[key] = broken
        return _BreakingReceive(session.declare_queryable(HOT_KEY, zenoh.handlers.FifoChannel(8)), breaks, key)

    def redeclare(old):
        old.undeclare()
        broken = 1 if failures["n"] > 0 else 0  # the new queryable's first receive breaks too, while any are left
        failures["n"] -= broken
        return declare(broken)

    def handle(query):
        query.reply(query.key_expr, b"decided")
        if failures["n"] > 0:
            failures["n"] -= 1
            raise _Panic("a panic out of reply")

    hot = HotDecider(declare(), redeclare, handle, 0.0, closing=lambda: False, give_up=gave_up.append,
                     clock=_Clock(clock_step_s))
    t = threading.Thread(target=hot.run, daemon=True)
    t.start()
    try:
        t0 = time.monotonic()
        answers = [r.ok.payload.to_bytes() for r in session.get(HOT_KEY, timeout=2.0) if r.ok is not None]
        assert answers == [b"decided"]  # answered, then the panic ends that loop
        # and the query's final reply came at once: the panic's traceback (kept by the log record) holds
        # no reference to the query, which would keep the get open until its timeout
        assert time.monotonic() - t0 < 1.0
        deadline = time.monotonic() + 2.0
        while failures["n"] > 0 and not gave_up and time.monotonic() < deadline:
            time.sleep(0.01)
        if healthy:
            deadline = time.monotonic() + 2.0
            while hot.restarts < 5 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert [r.ok.payload.to_bytes() for r in session.get(HOT_KEY, timeout=2.0) if r.ok is not None] == [b"decided"]
            assert t.is_alive() and gave_up == [] and hot.describe()["healthy"] is True and hot.restarts == 5
        else:
            t.join(2.0)
            assert not t.is_alive()
            assert len(gave_up) == 1 and isinstance(gave_up[0], (_Panic, RuntimeError))
            assert hot.describe() == {"healthy": False, "decide_restarts": 3, "decide_error": hot.last_error}
    finally:
        session.close()
        t.join(5.0)

