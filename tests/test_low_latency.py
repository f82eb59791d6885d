"""The low-latency option ``[service] spin_us`` (docs/configuration.md, rta_service/service/spin_wait.py).

Real ``rta-service serve`` processes read it from their TOML file: one with the option, one
without, the same numpy demo filters (fast to start). The promises tried here: the file's key
reaches the transport (the service's deciding thread busy-polls after a query, so its process
uses CPU during the window and the one without does not), the service is idle again once the
window has run out (process CPU over 1 s near zero), the decisions (commands, errors, filter
state, team requests) are the same with and without, and a service with the option stops
cleanly. The key's range is checked at start-up like every other key.
"""

from __future__ import annotations

import glob
import logging
import threading
import time

import numpy as np
import pytest
import zenoh

from rta_service import flags
from rta_service.service import config as C
from rta_service.service import protocol as P
from rta_service.service.client import RTAClient, RTARequestError
from rta_service.service.demo import make_scenario
from rta_service.service.server import RTAServer
from rta_service.service.spin_wait import serve_hot
from service_procs import DEMO, READY_TIMEOUT, Proc, ep, free_port

SPIN_US = 100_000  # the longest window allowed: long enough to see the busy-poll on a loaded machine
SC = make_scenario()


def process_cpu_s(pid: int) -> float:
    """A process's CPU time so far, every thread's (``/proc/<pid>/task/*/schedstat``: ns on a CPU)."""
    total = 0
    for path in glob.glob(f"/proc/{pid}/task/*/schedstat"):
        try:
            with open(path) as fh:
                total += int(fh.read().split()[0])
        except (OSError, ValueError, IndexError):  # a thread that ended meanwhile
            pass
    return total * 1e-9


def cpu_over(pid: int, seconds: float) -> float:
    c0 = process_cpu_s(pid)
    time.sleep(seconds)
    return process_cpu_s(pid) - c0


@pytest.fixture(scope="module")
def services(tmp_path_factory):
    """{"on": (proc, client), "off": (proc, client)}: the demo filters, with and without spin_us."""
    tmp = tmp_path_factory.mktemp("low-latency")
    procs, ports = {}, {}
    for mode, spin in (("on", SPIN_US), ("off", 0)):
        cfg = tmp / f"{mode}.toml"
        cfg.write_text(f"[service]\nname = 'spin{mode}'\nspin_us = {spin}\n[filter]\nkind = 'demo'\n")
        ports[mode] = free_port()
        procs[mode] = Proc(["serve", "--scenario", DEMO, "--config", str(cfg), "--listen", ep(ports[mode])], tmp)
    session = RTAClient(connect=[ep(p) for p in ports.values()], timeout=2.0)
    try:
        clients = {m: RTAClient(session=session.session, service=f"spin{m}", timeout=2.0) for m in procs}
        for m in procs:
            procs[m].wait_line("READY", READY_TIMEOUT)
            clients[m].wait_ready(READY_TIMEOUT)
        yield {m: (procs[m], clients[m]) for m in procs}
    finally:
        session.close()
        for m, p in procs.items():
            t0 = time.monotonic()
            rc = p.stop()
            assert rc == 0 and "STOPPED" in p.lines, (m, p.stderr())
            assert time.monotonic() - t0 < 5.0, f"{m}: the hot thread held up the stop"


def exchange(c: RTAClient) -> list:
    """One fixed sequence of requests; what came back, field by field (everything but the timing)."""
    x = SC.initial_state()
    near = x.copy()
    near[0] = 9.9  # 0.1 from the wall: the filter intervenes, and the demo filter latches
    out = []

    def keep(r):
        out.append((r.seq, r.u.tolist(), r.intervening, r.active, r.values, r.status, r.fallback))

    def refused(call):
        with pytest.raises(RTARequestError) as ei:
            call()
        out.append(("error", ei.value.code))

    c.reset()
    keep(c.filter("agent1", x, [0.5, 0.0], SC.dt, t=0.0, seq=1))
    keep(c.filter("agent1", near, [1.0, 0.0], SC.dt, t=0.1, seq=2))  # intervenes
    keep(c.filter("agent1", x, [0.5, 0.0], SC.dt, t=0.2, seq=3))  # latched: still "latched"
    refused(lambda: c.filter("agent1", x[:-1], [0.5, 0.0], SC.dt, t=0.3, seq=4))  # wrong length
    refused(lambda: c.filter("agent1", x, [np.nan, 0.0], SC.dt, t=0.3, seq=4))  # non-finite
    refused(lambda: c.filter("agent1", x, [0.5, 0.0], SC.dt, t=0.3, seq=2))  # seq going back
    team = c.filter_team({"agent2": [0.3, 0.1], "agent3": [1.0, 0.0]}, near, SC.dt, t=0.4, seq=5)
    out.append(("team", team.seq, sorted(team.errors)))
    for a in sorted(team.replies):
        keep(team.replies[a])
    c.reset("agent1")
    keep(c.filter("agent1", x, [0.5, 0.0], SC.dt, t=0.5, seq=6))  # the latch is gone
    return out


def test_decisions_are_the_same_with_and_without(services):
    on, off = (exchange(services[m][1]) for m in ("on", "off"))
    assert on == off
    assert any(e[0] == "error" for e in on) and any(e[2] is True for e in on if e[0] not in ("error", "team"))


def test_a_wildcard_query_is_answered_by_the_status_only(services):
    """The hot thread's one queryable on ``*/filter`` drops a wildcard query as the default path does
    (it steps no filter: the next request with seq 1 is still accepted)."""
    _, c = services["on"]
    c.reset()
    body = P.dumps(P.filter_request(1, 0.0, SC.initial_state(), [0.1, 0.0], SC.dt))
    for key in ("rta/spinon/**", "rta/spinon/*/filter", "rta/spinon/team/*"):
        replies = list(c.session.get(key, payload=body, timeout=2.0))
        assert [str(r.ok.key_expr) for r in replies if r.ok is not None] == (
            ["rta/spinon/status"] if key.endswith("**") else []), key
        assert all(r.ok is not None for r in replies), key
    assert c.filter("agent1", SC.initial_state(), [0.1, 0.0], SC.dt, t=0.0, seq=1).seq == 1


def test_the_key_reaches_the_transport_and_idle_cpu_falls_back(services):
    """After a query the service with spin_us busy-polls (its process uses CPU for the window); the
    one without sleeps. Once the window has run out both are idle: near zero CPU over 1 s."""
    window = {}
    for mode, (proc, client) in services.items():
        client.reset()  # the seq/t rules start afresh (this test does not depend on the other's requests)
        client.filter("agent1", SC.initial_state(), [0.1, 0.0], SC.dt, t=0.0, seq=1)
        window[mode] = cpu_over(proc.p.pid, 0.08)  # inside the 100 ms window
    # the spinning thread gets the CPU it asks for only in part on a loaded machine: 8 of 80 ms is
    # a fraction no idle service reaches (the one without: under 1 ms here)
    assert window["on"] > 0.008 and window["on"] > 3 * window["off"], window
    time.sleep(SPIN_US * 1e-6)  # past the window: the thread blocks in recv
    idle = {mode: cpu_over(proc.p.pid, 1.0) for mode, (proc, _) in services.items()}
    assert idle["on"] < 0.05 and idle["off"] < 0.05, idle  # under 5 % of a core (the watchdog, keep-alives)
    # and a query after the idle second is still answered (the blocked thread wakes)
    assert services["on"][1].filter("agent1", SC.initial_state(), [0.1, 0.0], SC.dt, t=1.0, seq=2).status == "ok"


def test_the_hot_thread_exists_only_with_the_option_and_ends_with_the_service():
    """In one process, as ``serve`` builds it: the config's spin_us makes the transport start one
    deciding thread; without the key there is none; stopping the server ends it."""
    for spin, hot_threads in ((0, 0), (1000, 1)):
        cfg = C.from_dict({"service": {"name": f"hot{spin}", "spin_us": spin, "warmup": False},
                           "filter": {"kind": "demo"}, "zenoh": {"listen": [ep(free_port())]}})
        server = RTAServer(SC, cfg).start()
        try:
            hot = [t for t in threading.enumerate() if t.name == "rta-decide"]
            assert len(hot) == hot_threads
        finally:
            server.stop()
        for t in hot:
            t.join(5.0)
            assert not t.is_alive()


@pytest.mark.parametrize("value", [-1, 100_001, 1.5, True, "1500"])
def test_the_key_is_checked(value):
    with pytest.raises(C.ConfigError) as ei:
        C.from_dict({"service": {"spin_us": value}})
    assert ei.value.key == "service.spin_us" and "0 to 100000" in str(ei.value)
    assert C.from_dict({"service": {"spin_us": 1500}}).spin_us == 1500 and C.ServiceConfig().spin_us == 0


@pytest.mark.parametrize("text", ["-1", "100001", "1.5", "fast", ""])
def test_the_flag_helper_is_checked(text):
    """``flags.spin_us`` (``--spin-us``, for ``serve``'s parser): a bad value names the flag."""
    with pytest.raises(C.ConfigError) as ei:
        flags.spin_us("--spin-us", text)
    assert ei.value.key == "--spin-us"
    assert flags.spin_us("--spin-us", " 1500 ") == 1500 and flags.spin_us("--spin-us", None) is None


def test_a_service_with_zenoh_lowlatency_links_leads_and_answers(tmp_path):
    """Defect: with the lowlatency ``[zenoh] extra`` this document suggests, eclipse-zenoh 1.10.2's
    ``session.info.transports()`` panicked in the replica election's thread on the first lowlatency link:
    the service never became leader, so it never answered."""
    port = free_port()
    cfg = tmp_path / "ll.toml"
    cfg.write_text("[service]\nname = 'lowlat'\n[filter]\nkind = 'demo'\n[zenoh]\nextra = { "
                   "\"transport/unicast/lowlatency\" = true, \"transport/unicast/qos/enabled\" = false }\n")
    client_cfg = tmp_path / "client.json5"
    client_cfg.write_text('{ transport: { unicast: { lowlatency: true, qos: { enabled: false } } } }')
    proc = Proc(["serve", "--scenario", DEMO, "--config", str(cfg), "--listen", ep(port)], tmp_path)
    try:
        proc.wait_line("READY", READY_TIMEOUT)
        with RTAClient(connect=[ep(port)], service="lowlat", timeout=2.0, zenoh_config_file=str(client_cfg)) as c:
            c.wait_ready(READY_TIMEOUT)
            r = c.filter("agent1", SC.initial_state(), [0.5, 0.0], SC.dt, t=0.0, seq=1)
            assert r.status == "ok" and np.all(np.isfinite(r.u))
            assert c.status()["replica"]["role"] == "leader"
    finally:
        assert proc.stop() == 0, proc.stderr()


def test_the_spin_us_flag_overrides_the_file(tmp_path):
    from rta_service import cli as top_cli
    from rta_service.service.cli import build_config

    f = tmp_path / "spin.toml"
    f.write_text("[service]\nspin_us = 200\n")
    parse = top_cli.build_parser().parse_args
    assert build_config(parse(["serve", "--scenario", DEMO, "--config", str(f)])).spin_us == 200
    assert build_config(parse(["serve", "--scenario", DEMO, "--config", str(f), "--spin-us", "1500"])).spin_us == 1500
    assert build_config(parse(["serve", "--scenario", DEMO])).spin_us == 0
    with pytest.raises(C.ConfigError, match="--spin-us"):
        build_config(parse(["serve", "--scenario", DEMO, "--spin-us", "1e3"]))


HOT_KEY = "rta/spintest/agent1/filter"


def _answer(query):
    query.reply(query.key_expr, b"decided")


def _hot_thread(queryable, handle, spin_s: float) -> threading.Thread:
    """``serve_hot`` on a thread, after one query answered through it (it is serving, then spins or blocks)."""
    t = threading.Thread(target=serve_hot, args=(queryable, handle, spin_s), daemon=True)
    t.start()
    return t


def _ask(session) -> list:
    return [bytes(r.ok.payload.to_bytes()) for r in session.get(HOT_KEY, timeout=2.0) if r.ok is not None]


class _BreaksAfterOneQuery:
    """A real FIFO queryable whose receiving fails (not by a close) once ``broken`` is set: the error
    a closed channel is not, injected between the real channel and the thread."""

    def __init__(self, queryable):
        # the queryable kept: dropping it would undeclare it (its channel closes)
        self.queryable, self.handler, self._channel, self.broken = queryable, self, queryable.handler, False

    def try_recv(self):
        if self.broken:
            raise RuntimeError("the receive broke")
        return self._channel.try_recv()

    def recv(self):
        if self.broken:
            raise RuntimeError("the receive broke")
        return self._channel.recv()


@pytest.mark.parametrize("close,spin_s", [("undeclare", 30.0), ("session", 30.0), ("undeclare", 0.0)],
                         ids=["undeclared-while-spinning", "session-closed-while-spinning", "undeclared-while-blocked"])
def test_the_hot_thread_ends_quietly_when_its_channel_closes(close, spin_s, monkeypatch, caplog):
    """Defect: a ``try_recv`` on a channel closed during the spin (the service stopping) raised out of
    the thread, a traceback at every shutdown of a service with spin_us; only the blocking ``recv``
    returned quietly. Now a closed channel ends the thread quietly wherever it is."""
    ended_badly = []
    monkeypatch.setattr(threading, "excepthook", ended_badly.append)
    caplog.set_level(logging.ERROR, logger="rta_service.service")
    session = zenoh.open(C.zenoh_config(C.ZenohSettings(listen=[ep(free_port())])))
    try:
        queryable = session.declare_queryable(HOT_KEY, zenoh.handlers.FifoChannel(8))
        t = _hot_thread(queryable, _answer, spin_s)
        assert _ask(session) == [b"decided"]
        time.sleep(0.05)  # now in the 30 s spin after the query (or blocked in recv with spin_s = 0)
        assert t.is_alive()
        if close == "undeclare":
            queryable.undeclare()
        else:
            session.close()
        t.join(5.0)
        assert not t.is_alive()
    finally:
        session.close()
    assert ended_badly == [] and [r for r in caplog.records if r.name == "rta_service.service"] == []


def test_a_receive_error_that_is_not_the_close_is_logged(monkeypatch, caplog):
    ended_badly = []
    monkeypatch.setattr(threading, "excepthook", ended_badly.append)
    caplog.set_level(logging.ERROR, logger="rta_service.service")
    session = zenoh.open(C.zenoh_config(C.ZenohSettings(listen=[ep(free_port())])))
    try:
        queryable = _BreaksAfterOneQuery(session.declare_queryable(HOT_KEY, zenoh.handlers.FifoChannel(8)))

        def answer_then_break(query):
            _answer(query)
            queryable.broken = True

        t = _hot_thread(queryable, answer_then_break, 30.0)
        assert _ask(session) == [b"decided"]
        t.join(5.0)
        assert not t.is_alive()
    finally:
        session.close()
    assert ended_badly == []
    (record,) = [r for r in caplog.records if r.name == "rta_service.service"]
    assert record.levelno == logging.ERROR and "receiving a query failed" in record.getMessage()
    # the traceback as text: a record that kept it would keep the channel's frames (spin_wait.HotDecider)
    assert record.exc_info is None and "RuntimeError: the receive broke" in record.getMessage()
    assert "Traceback (most recent call last)" in record.getMessage()
