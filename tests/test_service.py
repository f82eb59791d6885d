"""End-to-end tests of ``rta-service serve`` / ``router``: real processes, real Zenoh, loopback only.

Every process started here is stopped (SIGTERM, then SIGKILL if it hangs);
ports are free ports chosen by the test.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from rta_service.service.client import RTAClient, RTARequestError, RTATimeout, RTAUnavailable
from rta_service.service import protocol as P
from rta_service.service.demo import FAULT_TRIGGER, make_scenario
from service_procs import DEMO, READY_TIMEOUT, Proc, ep, free_port, serve


@pytest.fixture(scope="module")
def logdir(tmp_path_factory):
    return tmp_path_factory.mktemp("svc-logs")


@pytest.fixture(scope="module")
def asif_service(logdir):
    """The demo scenario with the core library's ExplicitASIF (3 agents)."""
    port = free_port()
    proc = serve(logdir, port)
    client = RTAClient(connect=[ep(port)], timeout=2.0)
    try:
        client.wait_ready(READY_TIMEOUT)
        proc.wait_line("READY")
        yield proc, client
    finally:
        client.close()
        rc = proc.stop()
        assert rc == 0, proc.stderr()
        assert "STOPPED" in proc.lines


@pytest.fixture(scope="module")
def demo_service(logdir):
    """The numpy demo filter (latching, fault injection), service name 'demo', short deadline."""
    port = free_port()
    proc = serve(logdir, port, "--service-name", "demo", "--filter-kind", "demo", "--deadline", "0.3",
                 "--watchdog-period", "0.05")
    client = RTAClient(connect=[ep(port)], service="demo", timeout=2.0)
    try:
        client.wait_ready(READY_TIMEOUT)
        yield proc, client
    finally:
        client.close()
        rc = proc.stop()
        assert rc == 0, proc.stderr()


@pytest.fixture
def demo(demo_service):
    proc, client = demo_service
    client.reset()
    return client


@pytest.fixture
def asif(asif_service):
    proc, client = asif_service
    client.reset()
    return client


SC = make_scenario()


# ---------------------------------------------------------------- request / reply
def test_request_reply_fields_and_intervention(asif):
    x = SC.initial_state()
    r = asif.filter("agent1", x, [0.5, 0.0], SC.dt, t=0.0)
    assert set(r.raw) == set(P.REPLY_FIELDS) and r.raw["v"] == 1 and r.seq == 0
    np.testing.assert_allclose(r.u, [0.5, 0.0])
    assert not r.intervening and r.status == "ok" and r.fallback is None and r.latency_us > 0
    assert r.values["wall"] == pytest.approx(10.0)
    x2 = x.copy()
    x2[0] = 9.9  # 0.1 from the wall: ux <= alpha*h = 0.2
    r = asif.filter("agent1", x2, [1.0, 0.0], SC.dt, t=0.1)
    assert r.intervening and r.u[0] == pytest.approx(0.2, abs=1e-6) and "wall" in r.active


def test_msgpack_encoding(asif_service):
    proc, c0 = asif_service
    c0.reset()
    port = int(proc.args[proc.args.index("--listen") + 1].rsplit(":", 1)[1])
    with RTAClient(connect=[ep(port)], encoding="msgpack", timeout=2.0) as c:
        c.wait_ready(10)
        r = c.filter("agent2", SC.initial_state(), [0.3, 0.1], SC.dt, t=0.0)
        assert set(r.raw) == set(P.REPLY_FIELDS)
        np.testing.assert_allclose(r.u, [0.3, 0.1])
        with pytest.raises(RTARequestError) as ei:
            c.filter("agent2", SC.initial_state()[:3], [0.3, 0.1], SC.dt, t=1.0)
        assert ei.value.code == P.E_LENGTH


def test_status(asif):
    asif.filter("agent3", SC.initial_state(), [0.1, 0.1], SC.dt, t=0.0)
    st = asif.status()
    assert st["protocol_version"] == P.PROTOCOL_VERSION and st["scenario"] == "demo_plane"
    assert st["agents"] == ["agent1", "agent2", "agent3"] and st["uptime_s"] > 0
    c = st["counters"]["agent3"]
    for k in ("requests", "interventions", "fallbacks", "errors"):
        assert k in c
    assert c["requests"] >= 1 and c["latency_us"]["p50"] > 0 and c["latency_us"]["p99"] >= c["latency_us"]["p50"]


def test_first_request_is_warm(rta_sidecar):
    """Filters are compiled at start-up: the first request is as fast as the rest. (Through the
    project's own pytest plugin: the fixture users get, rta_service/testing/pytest_plugin.py.)"""
    c = rta_sidecar(scenario=DEMO, args=["--agents", "agent1"])
    x = SC.initial_state()
    lats = [c.filter("agent1", x, [0.2, 0.0], SC.dt, t=float(k)).latency_us for k in range(30)]
    assert lats[0] < max(5000.0, 20 * float(np.median(lats[1:]))), lats[:5]
    assert rta_sidecar.sidecar.stop() == 0  # a clean exit (the fixture would stop it anyway)


# ---------------------------------------------------------------- errors
def raw(c, agent, payload, encoding=None):
    with pytest.raises(RTARequestError) as ei:
        c.filter_raw(agent, payload, encoding=encoding)
    return ei.value.code


def test_each_error_code_and_keeps_serving(demo):
    x = SC.initial_state()
    good = P.filter_request(5, 1.0, x, [0.1, 0.0], SC.dt)

    def body(**over):
        m = dict(good)
        m.update(over)
        return P.dumps(m)

    codes = {
        P.E_DECODE: raw(demo, "agent1", b"this is not json"),
        P.E_ENCODING: raw(demo, "agent1", body(), encoding="application/xml"),
        P.E_NOT_OBJECT: raw(demo, "agent1", b"[1, 2, 3]"),
        P.E_VERSION: raw(demo, "agent1", body(v=99)),
        P.E_MISSING: raw(demo, "agent1", P.dumps({k: v for k, v in good.items() if k != "u_des"})),
        P.E_TYPE: raw(demo, "agent1", body(seq="five")),
        P.E_LENGTH: raw(demo, "agent1", body(x=good["x"][:-1])),
        P.E_NONFINITE: raw(demo, "agent1", body(x=[math.nan] + good["x"][1:])),
        P.E_DT: raw(demo, "agent1", body(dt=0.0)),
        P.E_UNKNOWN_AGENT: raw(demo, "deputy9", body()),
    }
    assert all(k == v for k, v in codes.items()), codes
    # sequencing: accept seq 5 @ t=1, then reject going backwards in seq and in t
    assert demo.filter_raw("agent1", body()).seq == 5
    assert raw(demo, "agent1", body(seq=4, t=2.0)) == P.E_SEQ
    assert raw(demo, "agent1", body(seq=6, t=0.5)) == P.E_TIME
    # an identical retry of the last request is answered (replayed), not rejected
    assert demo.filter_raw("agent1", body()).seq == 5
    # a different payload with the same seq is rejected
    assert raw(demo, "agent1", body(t=1.5)) == P.E_SEQ
    # still serving, for this agent and the others
    assert demo.filter_raw("agent1", body(seq=7, t=2.0)).status == "ok"
    assert demo.filter("agent2", x, [0.1, 0.0], SC.dt, t=0.0).status == "ok"
    c = demo.status()["counters"]["agent1"]
    assert c["errors"] >= 11 and c["error_codes"][P.E_SEQ] == 2
    assert demo.status()["service_errors"][P.E_UNKNOWN_AGENT] >= 1


def test_internal_error_gives_flagged_fail_safe(demo):
    r = demo.filter("agent1", SC.initial_state(), [FAULT_TRIGGER, 0.0], SC.dt, t=0.0)
    assert r.fallback == P.FALLBACK_INTERNAL and r.status == P.STATUS_FAIL_SAFE and r.intervening
    np.testing.assert_array_equal(r.u, [0.0, 0.0])
    assert demo.filter("agent1", SC.initial_state(), [0.1, 0.0], SC.dt, t=1.0).status == "ok"


def test_filter_state_survives_between_requests_and_reset(demo):
    x = SC.initial_state()
    x[0] = 9.95
    r = demo.filter("agent1", x, [1.0, 0.0], SC.dt, t=0.0)
    assert r.intervening and "latched" in r.active
    r = demo.filter("agent1", SC.initial_state(), [0.1, 0.0], SC.dt, t=1.0)
    assert not r.intervening and r.active == ("latched",)  # latch kept in the service
    assert demo.filter("agent2", SC.initial_state(), [0.1, 0.0], SC.dt, t=1.0).active == ()  # per agent
    demo.reset("agent1")
    assert demo.filter("agent1", SC.initial_state(), [0.1, 0.0], SC.dt, t=0.0).active == ()


def test_no_service_and_timeouts(logdir):
    with RTAClient(connect=[ep(free_port())], timeout=0.3) as c:
        with pytest.raises(RTAUnavailable):
            c.wait_ready(0.5)
        with pytest.raises((RTAUnavailable, RTATimeout)):
            c.filter("agent1", SC.initial_state(), [0.0, 0.0], SC.dt, t=0.0)


# ---------------------------------------------------------------- streaming and watchdog
class Collector:
    def __init__(self):
        self.items = []
        self.cv = threading.Condition()

    def __call__(self, r):
        with self.cv:
            self.items.append((time.monotonic(), r))
            self.cv.notify_all()

    def wait_for(self, pred, timeout=5.0):
        end = time.monotonic() + timeout
        with self.cv:
            while True:
                hits = [r for _, r in self.items if pred(r)]
                if hits:
                    return hits
                if time.monotonic() > end:
                    raise AssertionError(f"timed out; got {[r.raw for _, r in self.items[-5:]]}")
                self.cv.wait(0.05)


def desired_until_filtered(demo, got, u_des, *, t, seq, waiting, tries=40):
    """Publish ``u_des`` (seq, seq+1, ...) until the service filters it; return that reply.

    State parts and desired commands travel on different keys, which Zenoh does not order: a
    command may arrive before the state it needs. Meanwhile every reply must be the fail-safe
    flagged with ``waiting``, never an unflagged or filtered answer on the wrong state.
    """
    for k in range(tries):
        demo.publish_desired("agent1", u_des, SC.dt, t=t, seq=seq + k)
        hit = got.wait_for(lambda r, s=seq + k: r.seq == s)[0]
        if hit.status == "ok":
            return hit
        waits = waiting if isinstance(waiting, tuple) else (waiting,)
        assert hit.status == P.STATUS_FAIL_SAFE and hit.fallback in waits, hit.raw
        time.sleep(0.03)
    raise AssertionError(f"the service never filtered the command after {tries} tries")


def test_streaming_assembles_parts_and_watchdog(demo):
    sc = SC
    got = Collector()
    demo.subscribe_safe("agent1", got)
    errors = []
    demo.subscribe_errors("agent1", lambda code, msg: errors.append(code))
    demo.status()  # a round trip: our subscriptions are declared at the service
    x = sc.initial_state()
    x[0] = 9.9
    # only agent1's part so far: no full state, the fail-safe is published (flagged)
    demo.publish_state("agent1", 0.0, x[sc.agent_slices["agent1"]], shared=x[sc.shared_slice])
    demo.publish_desired("agent1", [1.0, 0.5], sc.dt, t=0.0, seq=1)
    hit = got.wait_for(lambda r: r.seq == 1)[0]
    assert hit.status == P.STATUS_FAIL_SAFE and hit.fallback == P.FALLBACK_NO_STATE
    # the other agents publish their own parts; now desired commands are filtered
    for a in ("agent2", "agent3"):
        demo.publish_state(a, 0.0, x[sc.agent_slices[a]])
    demo.publish_state("agent1", 0.05, x[sc.agent_slices["agent1"]])
    # until every part has arrived, the only acceptable answer is the flagged no-state fail-safe
    hit = desired_until_filtered(demo, got, [1.0, 0.5], t=0.05, seq=2, waiting=P.FALLBACK_NO_STATE)
    seq = hit.seq
    assert hit.status == "ok" and hit.intervening and hit.u[0] == pytest.approx(0.2) and hit.u[1] == 0.5
    # malformed stream messages are reported on rta/<svc>/<agent>/error, not fatal
    demo.publish_desired("agent1", [1.0, 0.5, 3.0], sc.dt, t=0.1, seq=seq + 1)
    # state stops: after the 0.3 s deadline the watchdog publishes the fail-safe repeatedly
    t_stop = time.monotonic()
    wd = got.wait_for(lambda r: r.fallback == P.FALLBACK_WATCHDOG and r.seq >= 2, timeout=5.0)
    time.sleep(0.3)
    with got.cv:
        wd = [(t, r) for t, r in got.items if r.fallback == P.FALLBACK_WATCHDOG]
    assert len(wd) >= 3 and wd[0][0] - t_stop >= 0.25
    assert all(r.status == P.STATUS_FAIL_SAFE and np.all(r.u == 0) for _, r in wd)
    assert P.E_LENGTH in errors
    # fresh state: normal filtering again, and the watchdog stops. Every part must be fresh:
    # agent1's alone is not enough (the other parts are past their deadline too)
    demo.publish_state("agent1", 1.0, x[sc.agent_slices["agent1"]], shared=x[sc.shared_slice])
    for a in ("agent2", "agent3"):
        demo.publish_state(a, 1.0, x[sc.agent_slices[a]])
    # until the fresh parts land, the only acceptable answer is the flagged fail-safe
    assert desired_until_filtered(demo, got, [0.1, 0.0], t=1.0, seq=100,
                                  waiting=(P.FALLBACK_WATCHDOG, P.FALLBACK_STALE)).status == "ok"
    with got.cv:
        n0 = len(got.items)
    time.sleep(0.15)
    with got.cv:
        assert not [r for _, r in got.items[n0:] if r.fallback == P.FALLBACK_WATCHDOG]
    st = demo.status()["counters"]["agent1"]
    assert st["watchdog"] >= 3 and st["safe_published"] >= 5
    demo.reset()  # disarms the watchdog


def _until(got, publish, pred, *, seq, allowed, tries=40):
    """Publish desired commands (seq, seq+1, ...) until a reply satisfies ``pred``; every
    other reply must be a fail-safe flagged with one of ``allowed``. Returns (reply, next seq)."""
    for k in range(tries):
        publish(seq + k)
        hit = got.wait_for(lambda r, s=seq + k: r.seq == s)[0]
        if pred(hit):
            return hit, seq + k + 1
        assert hit.status == P.STATUS_FAIL_SAFE and hit.fallback in allowed, hit.raw
        time.sleep(0.03)
    raise AssertionError(f"no matching reply after {tries} tries")


def test_streaming_checks_every_part_against_its_deadline(logdir, tmp_path):
    """Other agents' parts and the shared entries must be fresh too (per-part deadlines):
    a stale part gives the fail-safe with fallback "stale_state" and names the part."""
    cfg = tmp_path / "parts.toml"
    cfg.write_text("[agents]\ndeadline = 0.3\npart_deadlines = { agent3 = 30.0 }\n")
    port = free_port()
    proc = serve(logdir, port, "--service-name", "parts", "--filter-kind", "demo", "--config", str(cfg),
                 "--watchdog-period", "0.05")
    try:
        with RTAClient(connect=[ep(port)], service="parts", timeout=2.0) as c:
            c.wait_ready(READY_TIMEOUT)
            st = c.status()
            assert st["part_deadlines"] == {"agent1": 0.3, "agent2": 0.3, "agent3": 30.0, "shared": 0.3}
            got = Collector()
            c.subscribe_safe("agent1", got)
            c.status()
            sc = SC
            x = sc.initial_state()
            x[0] = 9.9

            def pub(seq, u=(1.0, 0.5)):
                c.publish_desired("agent1", list(u), sc.dt, t=0.0, seq=seq)

            def parts(agents, shared=True):
                for a in agents:
                    c.publish_state(a, 0.0, x[sc.agent_slices[a]], shared=x[sc.shared_slice] if shared else None)

            parts(["agent1", "agent2", "agent3"])
            ok = lambda r: r.status == "ok"  # noqa: E731
            hit, seq = _until(got, pub, ok, seq=1, allowed=(P.FALLBACK_NO_STATE,))
            assert hit.u[0] == pytest.approx(0.2)
            # agent2's part and the shared entries age past their 0.3 s; agent1 keeps its own part
            # fresh (without the shared entries); agent3's part has a 30 s deadline
            time.sleep(0.5)
            parts(["agent1"], shared=False)
            stale = lambda r: r.fallback == P.FALLBACK_STALE  # noqa: E731
            hit, seq = _until(got, pub, stale, seq=seq, allowed=(P.FALLBACK_WATCHDOG,))
            assert hit.status == P.STATUS_FAIL_SAFE and hit.intervening and np.all(hit.u == 0), hit.raw
            assert hit.raw["stale"] == ["agent2", "shared"], hit.raw
            # never the desired command on stale parts: keep asking while agent1 stays fresh
            for _ in range(3):
                parts(["agent1"], shared=False)
                hit, seq = _until(got, pub, stale, seq=seq, allowed=(P.FALLBACK_WATCHDOG,))
            # agent2 fresh again, the shared entries still stale
            parts(["agent1", "agent2"], shared=False)
            hit, seq = _until(got, pub, lambda r: stale(r) and r.raw["stale"] == ["shared"], seq=seq,
                              allowed=(P.FALLBACK_WATCHDOG, P.FALLBACK_STALE))
            parts(["agent1", "agent2"], shared=True)
            hit, seq = _until(got, pub, ok, seq=seq, allowed=(P.FALLBACK_WATCHDOG, P.FALLBACK_STALE))
            assert hit.u[0] == pytest.approx(0.2)
            counters = c.status()["counters"]["agent1"]
            assert counters["stale_state"] >= 5
            c.reset()
    finally:
        err = proc.stderr()
        assert proc.stop() == 0, err


# ---------------------------------------------------------------- closed loop
def run_closed_loop(sc, client, steps, agents=None):
    """Plant and primary here, one filter request per agent per step; compares to the in-process filters."""
    agents = list(agents or sc.agents)
    local = {a: sc.make_filter(a) for a in agents}
    x = np.asarray(sc.initial_state(), dtype=np.float64)
    violations = interventions = 0
    for k in range(steps):
        t = k * sc.dt
        u_all = {}
        for a in agents:
            u_des = np.asarray(sc.primary(a, x, t), dtype=np.float64)
            rr = client.filter(a, x, u_des, sc.dt, t=t, seq=k)
            rl = local[a].filter(x, u_des, sc.dt)
            assert np.array_equal(rr.u, rl.u), (k, a, rr.u, rl.u)
            assert rr.intervening == rl.intervening and rr.status == rl.status and rr.fallback == rl.fallback
            assert rr.values == {k: float(v) for k, v in rl.values.items()}
            violations += sum(1 for v in rl.phi.values() if v < -1e-9)  # phi at the current state
            u_all[a] = rr.u
            interventions += rr.intervening
        x = sc.plant_step(x, u_all, sc.dt)
        violations += sc.violations(x) if hasattr(sc, "violations") else 0
    for a in agents:  # phi at the final state
        violations += sum(1 for v in local[a].filter(x, np.zeros(sc.control_dim), sc.dt).phi.values() if v < -1e-9)
    return violations, interventions


def test_closed_loop_through_service_matches_in_process(asif):
    violations, interventions = run_closed_loop(SC, asif, 200)
    assert violations == 0 and interventions > 0


def _inspection():
    try:
        from rta_service.zoo import get_scenario

        return get_scenario("inspection")
    except Exception as exc:  # noqa: BLE001
        pytest.skip(f"zoo inspection scenario not available yet: {exc}")


def test_inspection_closed_loop_through_service(logdir):
    sc = _inspection()
    port = free_port()
    proc = serve(logdir, port, scenario="inspection")
    try:
        with RTAClient(connect=[ep(port)], timeout=5.0) as c:
            c.wait_ready(READY_TIMEOUT)
            # 60 steps (the inspection intervenes from the first) in CI; the 200 of before with RTA_LONG=1
            violations, interventions = run_closed_loop(sc, c, 200 if os.environ.get("RTA_LONG") == "1" else 60)
        assert violations == 0 and interventions > 0
    finally:
        assert proc.stop() == 0


# ---------------------------------------------------------------- router and failover
def replicas_answering(c, timeout: float = 1.0) -> list[dict]:
    """The status of every replica that answers; none yet is an empty list here (status_all raises)."""
    try:
        return c.status_all(timeout=timeout)
    except (RTAUnavailable, RTATimeout):
        return []


def test_failover_between_replicas_through_router(logdir):
    rport = free_port()
    router = Proc(["router", "--listen", ep(rport)], logdir)
    replicas = []
    try:
        router.wait_line("READY", 30)
        for _ in range(2):
            replicas.append(Proc(["serve", "--scenario", DEMO, "--filter-kind", "demo", "--zenoh-mode", "client",
                                  "--connect", ep(rport)], logdir))
        for p in replicas:
            p.wait_line("READY")
        timeout = 0.5
        with RTAClient(connect=[ep(rport)], mode="client", timeout=timeout, retries=1) as c:
            c.wait_ready(30)
            end = time.monotonic() + 10
            while len(replicas_answering(c)) < 2:  # both replicas reachable
                assert time.monotonic() < end, "second replica never became reachable"
            x = SC.initial_state()
            worst = 0.0
            for k in range(200):
                if k == 80:  # kill the replica that has been answering, abruptly (no clean shutdown)
                    sts = c.status_all(timeout=1.0)
                    busiest = max(sts, key=lambda st: st["counters"]["agent1"]["requests"])
                    assert busiest["counters"]["agent1"]["requests"] > 0
                    victim = next(p for p in replicas if p.p.pid == busiest["instance"]["pid"])
                    victim.p.kill()
                    victim.p.wait(10)
                t0 = time.monotonic()
                r = c.filter("agent1", x, [0.1, 0.0], SC.dt, t=k * SC.dt, seq=k)
                worst = max(worst, time.monotonic() - t0)
                assert r.seq == k and r.status == "ok"
            assert worst < 2 * timeout + 0.5, worst
            left = c.status_all(timeout=1.0)
            assert len(left) == 1 and left[0]["instance"]["pid"] != victim.p.pid
            assert left[0]["counters"]["agent1"]["requests"] >= 200 - 80
    finally:
        for p in replicas:
            p.stop()
        assert router.stop() == 0


# ---------------------------------------------------------------- CLI lifecycle
def test_sigterm_withdraws_token_and_exits_cleanly(logdir):
    port = free_port()
    proc = serve(logdir, port, "--filter-kind", "demo", "--service-name", "bye")
    with RTAClient(connect=[ep(port)], service="bye", timeout=1.0) as c:
        c.wait_ready(READY_TIMEOUT)
        assert c.alive
        proc.p.send_signal(signal.SIGINT)
        end = time.monotonic() + 10
        while c.alive and time.monotonic() < end:
            time.sleep(0.02)
        assert not c.alive
        t0 = time.monotonic()
        assert proc.p.wait(20) == 0
        shutdown_s = time.monotonic() - t0
    assert proc.stop() == 0 and shutdown_s < 10 and "STOPPED" in proc.lines


@pytest.mark.parametrize(
    "toml,key",
    [("[filter]\nkind = 'explicit_asif'\nbogus = 1\n", "filter.bogus"),
     ("[agents]\nnames = ['agent1', 'deputy7']\n", "agents.names[1]"),
     ("[zenoh]\nconnect = ['localhost']\n", "zenoh.connect[0]")],
)
def test_config_errors_fail_at_startup_naming_the_key(logdir, tmp_path, toml, key):
    f = tmp_path / "bad.toml"
    f.write_text(toml)
    r = subprocess.run([sys.executable, "-m", "rta_service.cli", "serve", "--scenario", DEMO, "--config", str(f),
                        "--listen", ep(free_port())], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and repr(key) in r.stderr, r.stderr
