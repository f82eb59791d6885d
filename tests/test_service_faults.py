"""Issue 15, "Reliability campaign: faults": real ``rta-service`` processes over Zenoh on 127.0.0.1,
each fault tried while a client keeps asking, each ending in the documented fail-safe within one
deadline (docs/protocol.md, docs/operations.md):

* the service killed (-9) and restarted: every call in between is ``RTAUnavailable`` (or
  ``RTATimeout``) within one deadline, then the client is served again without being rebuilt;
* the router restarted: the client-mode service and client reconnect by themselves;
* an infeasibility storm: every reply a reported fallback within the bounds, the rate kept;
* duplicated and reordered requests and stream messages: the seq rules, never a second command;
* clock jumps: the t bounds; a state clock that jumps ends in the watchdog's fail-safe;
* an FMU failing mid-rollout inside a served implicit filter: the decision is the JAX model's,
  within the bounds, and the reply says so (``trajectory: "model_fallback"``);
* a bounded soak (``bench/service_soak.py``, a few seconds): no unanswered request, bounded RSS.
"""

from __future__ import annotations

import importlib.util
import os
import pathlib
import signal
import threading
import time

import numpy as np
import pytest

from rta_service.service import protocol as P
from rta_service.service.client import RTAClient, RTARequestError, RTATimeout, RTAUnavailable
from rta_service.service.demo import make_scenario
from service_procs import DEMO, READY_TIMEOUT, Proc, ep, free_port, serve

SC = make_scenario()
X0 = SC.initial_state()
DEADLINE = 0.5  # s: the client's timeout, the time a control loop waits for one answer
STREAM_DEADLINE, WATCHDOG_PERIOD = 0.5, 0.02  # the streaming service's [agents] deadline and watchdog period
MARGIN = 0.4  # s: scheduling on 2 shared, loaded cores (a reply's trip, a thread's wake-up)
ROOT = pathlib.Path(__file__).resolve().parents[1]


def _within_bounds(u) -> bool:
    return bool(np.all(np.abs(np.asarray(u, dtype=np.float64)) <= SC.u_max + 1e-9))


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    return tmp_path_factory.mktemp("fault-logs")


@pytest.fixture(scope="module")
def services(logs):
    """Started together: "flt" (the demo filter, short stream deadline) and "storm" (the library's ExplicitASIF,
    agent2 only)."""
    ports = {"flt": free_port(), "storm": free_port()}
    procs = {
        "flt": serve(logs, ports["flt"], "--service-name", "flt", "--filter-kind", "demo",
                     "--deadline", str(STREAM_DEADLINE), "--watchdog-period", str(WATCHDOG_PERIOD)),
        "storm": serve(logs, ports["storm"], "--service-name", "storm", "--agents", "agent2"),  # one JAX filter to compile
    }
    clients = {}
    try:
        for name, proc in procs.items():
            clients[name] = RTAClient(connect=[ep(ports[name])], service=name, timeout=DEADLINE)
            clients[name].wait_ready(READY_TIMEOUT)
            proc.wait_line("READY")
        yield procs, clients
    finally:
        for c in clients.values():
            c.close()
        for p in procs.values():
            assert p.stop() == 0, p.stderr()


@pytest.fixture
def flt(services):
    c = services[1]["flt"]
    c.reset()
    return c


def _call_or_typed_failure(call) -> tuple[str, float]:
    """(outcome, seconds): "ok", or the typed failure's name; anything else fails the test."""
    t0 = time.monotonic()
    try:
        call()
        return "ok", time.monotonic() - t0
    except (RTAUnavailable, RTATimeout) as exc:
        return type(exc).__name__, time.monotonic() - t0


# ====================================================================== the service killed and restarted
def test_killed_service_is_unavailable_within_one_deadline_then_the_same_client_recovers(logs):
    port = free_port()
    proc = serve(logs, port, "--service-name", "kr", "--filter-kind", "demo")
    restarted = None
    with RTAClient(connect=[ep(port)], service="kr", timeout=DEADLINE) as c:
        try:
            c.wait_ready(READY_TIMEOUT)
            assert c.filter("agent1", X0, [0.1, 0.0], SC.dt, t=0.0).status == "ok"
            proc.p.send_signal(signal.SIGKILL)
            proc.p.wait(10)
            outage = [_call_or_typed_failure(lambda: c.filter("agent1", X0, [0.1, 0.0], SC.dt, t=1.0)) for _ in range(3)]
            # typed, in time for the loop's own fail-safe: a query that left before the client saw the
            # sockets close times out; once it has, "no service" comes at once
            assert {o for o, _ in outage} <= {"RTAUnavailable", "RTATimeout"} and outage[-1][0] == "RTAUnavailable", outage
            assert max(s for _, s in outage) <= DEADLINE + MARGIN and outage[-1][1] < DEADLINE, outage
            restarted = serve(logs, port, "--service-name", "kr", "--filter-kind", "demo")
            restarted.wait_line("READY")
            t_up, seen = time.monotonic(), []
            while True:  # the same client, not rebuilt: its session reconnects to the endpoint
                outcome, took = _call_or_typed_failure(lambda: c.filter("agent1", X0, [0.1, 0.0], SC.dt, t=2.0, seq=0))
                seen.append(outcome)
                assert took <= DEADLINE + MARGIN, (outcome, took)  # every failed call still typed, and in time
                if outcome == "ok":
                    break
                assert time.monotonic() - t_up < 20.0, f"never served again after the restart: {seen[-5:]}"
                time.sleep(0.05)
            assert c.alive and c.status()["counters"]["agent1"]["requests"] == 1  # a fresh service: fresh bookkeeping
        finally:
            proc.stop()
            if restarted is not None:
                assert restarted.stop() == 0, restarted.stderr()


# ====================================================================== the router restarted
def test_router_restart_the_client_mode_service_and_client_reconnect(logs):
    rport = free_port()
    router = Proc(["router", "--listen", ep(rport)], logs)
    procs = [router]
    try:
        router.wait_line("READY", READY_TIMEOUT)
        svc = Proc(["serve", "--scenario", DEMO, "--filter-kind", "demo", "--service-name", "rr", "--zenoh-mode", "client",
                    "--connect", ep(rport)], logs)
        procs.append(svc)
        svc.wait_line("READY", READY_TIMEOUT)
        with RTAClient(connect=[ep(rport)], service="rr", mode="client", timeout=DEADLINE) as c:
            c.wait_ready(READY_TIMEOUT)
            assert c.filter("agent2", X0, [0.1, 0.0], SC.dt, t=0.0, seq=0).status == "ok"
            router.p.send_signal(signal.SIGKILL)
            router.p.wait(10)
            outage = [_call_or_typed_failure(lambda: c.filter("agent2", X0, [0.1, 0.0], SC.dt, t=1.0, seq=1)) for _ in range(3)]
            assert {o for o, _ in outage} <= {"RTAUnavailable", "RTATimeout"}, outage
            assert max(s for _, s in outage) <= DEADLINE + MARGIN, outage
            router = Proc(["router", "--listen", ep(rport)], logs)
            procs.append(router)
            router.wait_line("READY", READY_TIMEOUT)
            t_up, seen, k = time.monotonic(), [], 1
            while True:
                outcome, took = _call_or_typed_failure(lambda: c.filter("agent2", X0, [0.1, 0.0], SC.dt, t=float(k), seq=k))
                seen.append(outcome)
                assert took <= DEADLINE + MARGIN, (outcome, took)
                if outcome == "ok":
                    break
                assert time.monotonic() - t_up < 30.0, f"never served again after the router restart: {seen[-5:]}"
                k += 1
                time.sleep(0.1)
            # the service kept its bookkeeping through the router's restart: the old seq is a regression
            with pytest.raises(RTARequestError) as ei:
                c.filter("agent2", X0, [0.1, 0.0], SC.dt, t=0.0, seq=0)
            assert ei.value.code == P.E_SEQ and c.alive
    finally:
        for p in reversed(procs):
            p.stop()


# ====================================================================== an infeasibility storm
def _timed_requests(c, agent: str, x, n: int, k0: int) -> tuple[list, float]:
    replies, t0 = [], time.monotonic()
    for k in range(k0, k0 + n):
        replies.append(c.filter(agent, x, [0.9, 0.4], SC.dt, t=0.01 * k, seq=k))
    return replies, n / (time.monotonic() - t0)


def test_an_infeasibility_storm_gets_reported_fallbacks_within_bounds_at_the_same_rate(services):
    c = services[1]["storm"]
    c.reset()
    infeasible = X0.copy()
    infeasible[2] = 200.0  # agent2 far past the wall: h = -190, ux <= 2 h is beyond the bounds
    _timed_requests(c, "agent2", X0, 50, 0)  # warm
    calm, storm, seconds, k = [], [], {"calm": 0.0, "storm": 0.0}, 50
    for _ in range(4):  # interleaved blocks, so a load spike on the shared cores lands on both kinds
        for kind, x, n, out in (("calm", X0, 50, calm), ("storm", infeasible, 150, storm)):
            replies, rate = _timed_requests(c, "agent2", x, n, k)
            out += replies
            seconds[kind] += n / rate
            k += n
    assert all(r.status == "ok" and r.fallback is None for r in calm)
    assert all(r.status == "infeasible" and r.fallback in ("relaxed", "backup", "fail_safe") and r.intervening
               and r.active == () and _within_bounds(r.u) for r in storm), {(r.status, r.fallback) for r in storm}
    # the service keeps its rate through the storm (same run, same client: an A/B)
    calm_rate, storm_rate = len(calm) / seconds["calm"], len(storm) / seconds["storm"]
    assert storm_rate >= 0.5 * calm_rate, (calm_rate, storm_rate)
    counters = c.status()["counters"]["agent2"]
    assert counters["fallbacks"] == 600 and counters["errors"] == 0


# ====================================================================== duplicated and reordered requests
def test_duplicated_and_reordered_requests_follow_the_seq_rules(flt):
    body = lambda seq, t: P.encode_filter_request(seq, t, X0, [0.1, 0.0], SC.dt)  # noqa: E731
    first = flt.filter_raw("agent1", body(10, 1.0))
    again = flt.filter_raw("agent1", body(10, 1.0))  # the same bytes: a retry, answered from the cache
    assert again.raw == first.raw  # the very same reply, latency included: the filter did not run again
    with pytest.raises(RTARequestError) as ei:  # the same seq, other bytes: not a retry
        flt.filter_raw("agent1", body(10, 1.5))
    assert ei.value.code == P.E_SEQ
    assert flt.filter_raw("agent1", body(12, 1.2)).seq == 12
    for late in (body(11, 1.1), body(11, 1.1), body(10, 1.0)):  # reordered (and duplicated) behind 12
        with pytest.raises(RTARequestError) as ei:
            flt.filter_raw("agent1", late)
        assert ei.value.code == P.E_SEQ
    assert flt.filter_raw("agent1", body(13, 1.3)).status == "ok"
    counters = flt.status()["counters"]["agent1"]
    assert counters["requests"] == 3 and counters["error_codes"] == {P.E_SEQ: 4}


class Collector:
    def __init__(self):
        self.items, self.cv = [], threading.Condition()

    def __call__(self, *item):
        with self.cv:
            self.items.append((time.monotonic(), item if len(item) > 1 else item[0]))
            self.cv.notify_all()

    def wait_for(self, pred, timeout: float) -> float:
        """The arrival time of the first item ``pred`` holds for."""
        end = time.monotonic() + timeout
        with self.cv:
            while True:
                hit = [t for t, r in self.items if pred(r)]
                if hit:
                    return hit[0]
                left = end - time.monotonic()
                assert left > 0, f"timed out; last: {self.items[-3:]}"
                self.cv.wait(min(left, 0.02))


class StatePump:
    """Every agent's state at 50 Hz on ``clock()`` (the client's clock, which a test may make jump)."""

    def __init__(self, client, clock):
        self.client, self.clock = client, clock
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            t = self.clock()
            for a in SC.agents:
                self.client.publish_state(a, t, X0[SC.agent_slices[a]], shared=X0[SC.shared_slice])
            self._stop.wait(0.02)

    def __enter__(self):
        self._t.start()
        time.sleep(0.1)
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join(5)


def test_duplicated_and_reordered_desired_messages_publish_one_command_each(flt):
    safe, errors = Collector(), Collector()
    flt.subscribe_safe("agent2", safe)
    flt.subscribe_errors("agent2", errors)
    flt.status()  # a round trip: the subscriptions are in place
    with StatePump(flt, lambda: 10.0 + time.monotonic()):
        for seq in (5, 5, 7, 6, 7, 8):  # 5 duplicated, 6 behind 7, 7 duplicated late
            flt.publish_desired("agent2", [0.1, 0.0], SC.dt, t=10.0 + time.monotonic(), seq=seq)
            time.sleep(0.03)
        safe.wait_for(lambda r: r.seq == 8, 2.0)
        errors.wait_for(lambda r: True, 2.0)
        time.sleep(0.1)
    published = [r.seq for _, r in safe.items if r.fallback != P.FALLBACK_WATCHDOG]
    assert published == [5, 7, 8], published
    assert [code for _, (code, _) in errors.items] == [P.E_SEQ] * 3  # the duplicate 5, the late 6, the late 7
    assert all(r.status == "ok" for _, r in safe.items if r.seq in (5, 7, 8) and r.fallback is None)


def test_a_desired_is_filtered_against_the_state_sent_before_it(flt):
    safe = Collector()
    flt.subscribe_safe("agent3", safe)
    before = flt.status()["counters"]["agent3"]
    x = X0.copy()
    n = 150
    for k in range(n):  # agent3's px steps every time: the reply's wall value says which state it saw
        x[4] = 5.0 + 0.01 * k
        for a in SC.agents:
            flt.publish_state(a, float(k), x[SC.agent_slices[a]], shared=x[SC.shared_slice])
        flt.publish_desired("agent3", [0.1, 0.0], SC.dt, t=float(k), seq=k)
    safe.wait_for(lambda r: r.seq == n - 1, 5.0)
    replies = {r.seq: r for _, r in safe.items}
    decided = {k: r.values.get("wall") for k, r in replies.items() if r.fallback is None}
    # the promise: a decision is made on the state sent just before its desired command, never an older one
    older = [k for k, wall in decided.items() if abs(wall - (SC.p_max - 5.0 - 0.01 * k)) > 1e-9]
    assert older == [], f"{len(older)} of {n} desired commands were filtered against an older state: {older[:10]}"
    # the service decided every one of them (a fail-safe nowhere): Zenoh may still drop a safe message of
    # a 150-message burst on the way (congestion control DROP, docs/protocol.md), so the client's count
    # is bounded, not exact
    after = flt.status()["counters"]["agent3"]
    assert after["requests"] - before["requests"] == n and after["fallbacks"] == before["fallbacks"], (before, after)
    assert all(replies[k].fallback is None for k in replies if 0 <= k < n)
    assert len(decided) >= 0.9 * n, {k: "no reply" for k in range(n) if k not in decided}


def test_a_refused_desired_does_not_become_the_watchdogs_seq():
    """docs/protocol.md: a refused message changes no bookkeeping, and the watchdog's fail-safe carries
    the last desired seq: a desired refused as a regression must not become it."""
    from rta_service.service.config import ServiceConfig
    from rta_service.service.host import ServiceHost

    host = ServiceHost(make_scenario(), ServiceConfig(scenario="demo", filter_kind="demo", warmup=False, deadline=60.0))
    published = []

    class Outlet:
        def publish_safe(self, agent, body, encoding):
            published.append(P.loads(body, encoding))
            return True

        def publish_error(self, agent, body):
            return None

        def instance_id(self):
            return None

        def replica(self):
            return None

    host.attach(Outlet())
    for a in SC.agents:
        assert host.handle_state(a, P.dumps({"v": 1, "t": 0.0, "x": X0.tolist()}), None) is None
    desired = lambda seq: P.dumps({"v": 1, "seq": seq, "t": 0.0, "u_des": [0.1, 0.0], "dt": SC.dt})  # noqa: E731
    assert host.handle_desired("agent1", desired(10), None)["seq"] == 10
    assert host.handle_desired("agent1", desired(3), None) is None  # refused: seq_regression
    host._on_stale("agent1", 61.0)  # what the watchdog calls once agent1's part is past its deadline
    assert published[-1]["fallback"] == P.FALLBACK_WATCHDOG and published[-1]["seq"] == 10, published[-1]


# ====================================================================== clock jumps
def test_request_clock_jumps_are_bounded_and_refused_without_a_command(flt):
    ok = lambda seq, t: flt.filter("agent1", X0, [0.1, 0.0], SC.dt, t=t, seq=seq)  # noqa: E731
    assert ok(0, 100.0).status == "ok"
    for seq, t, code in ((1, 100.0 + 2 * 3600.0, P.E_RANGE), (2, 50.0, P.E_TIME), (3, 1e10 + 1.0, P.E_RANGE),
                         (4, -1e12, P.E_RANGE)):
        with pytest.raises(RTARequestError) as ei:
            ok(seq, t)
        assert ei.value.code == code, (t, ei.value)
    assert ok(5, 100.5).status == "ok"  # nothing moved: the floor is still t = 100
    flt.reset("agent1")  # the client restarted its clock
    assert ok(0, 0.0).status == "ok"


@pytest.mark.parametrize("jump", [-100.0, 2 * 3600.0])
def test_a_state_clock_jump_ends_in_the_watchdog_fail_safe_within_one_deadline(flt, jump):
    safe, errors = Collector(), Collector()
    flt.subscribe_safe("agent3", safe)
    flt.subscribe_errors("agent3", errors)
    flt.status()
    offset = [1000.0]
    start = time.monotonic()
    with StatePump(flt, lambda: offset[0] + time.monotonic() - start):
        flt.publish_desired("agent3", [0.1, 0.0], SC.dt, t=offset[0] + time.monotonic() - start, seq=1)
        safe.wait_for(lambda r: r.seq == 1 and r.status == "ok", 2.0)
        offset[0] += jump  # the client's clock jumps: every state from now on is refused
        t_jump = time.monotonic()
        t_fail_safe = safe.wait_for(lambda r: r.fallback == P.FALLBACK_WATCHDOG, 3.0)
        assert t_fail_safe - t_jump <= STREAM_DEADLINE + WATCHDOG_PERIOD + 0.02 + MARGIN, t_fail_safe - t_jump
        fs = [r for t, r in safe.items if r.fallback == P.FALLBACK_WATCHDOG][0]
        assert fs.status == P.STATUS_FAIL_SAFE and fs.intervening and _within_bounds(fs.u) and "agent3" in fs.raw["stale"]
        want = P.E_TIME if jump < 0 else P.E_RANGE
        assert errors.items and {code for _, (code, _) in errors.items} == {want}
        flt.reset()  # the documented way out: the next state may start a new clock
        time.sleep(0.1)  # the pump's next states (on the jumped clock) are accepted now
        flt.publish_desired("agent3", [0.1, 0.0], SC.dt, t=offset[0] + time.monotonic() - start, seq=0)
        safe.wait_for(lambda r: r.seq == 0 and r.status == "ok" and r.fallback is None, 2.0)


# ====================================================================== an FMU failing mid-rollout, served
class Dying:
    """The FMU propagator, until :attr:`dead` is set: then every rollout raises, as when the simulator's
    process has died (one compiled filter serves both cases)."""

    is_jax = False

    def __init__(self, inner):
        self.inner, self.dead = inner, False

    def step(self, *a):
        return self.inner.step(*a)

    def rollout(self, *a):
        if self.dead:
            raise RuntimeError("the FMU's process died")
        return self.inner.rollout(*a)


@pytest.fixture(scope="module")
def fmu_service(tmp_path_factory):
    """docking-3d's implicit ASIF with the FMU as its propagator, served in-process over Zenoh (a propagator
    object cannot travel through the command line), and the same filter without the FMU for reference."""
    pytest.importorskip("fmpy")
    from rta_service.fmu import build_fmu, cwh_propagator
    from rta_service.service.config import ServiceConfig, ZenohSettings
    from rta_service.service.server import RTAServer
    from rta_service.zoo import get_scenario

    path = build_fmu(tmp_path_factory.mktemp("fault-fmu"))
    prop = cwh_propagator(path.parent)
    switch = Dying(prop)
    sc = get_scenario("docking-3d")
    port = free_port()
    cfg = ServiceConfig(name="fmu", scenario="docking-3d", filter_kind="implicit_asif", filter_options={"propagator": switch},
                        warmup=False, zenoh=ZenohSettings(listen=[ep(port)]))
    server = RTAServer(sc, cfg)
    server.start()
    client = RTAClient(connect=[ep(port)], service="fmu", timeout=60.0)  # the first request compiles the filter
    try:
        client.wait_ready(30)
        yield client, prop, switch, sc.make_filter("deputy", "implicit_asif")
    finally:
        client.close()
        server.stop()
        prop.close()


def test_an_fmu_failing_mid_rollout_gives_the_model_decision_and_the_reply_says_so(fmu_service):
    from test_fmu_filters import StepFault

    c, prop, switch, f_jax = fmu_service
    x, u_des = np.array([300.0, 200.0, 100.0, -0.6, -0.5, -0.4]), np.array([-1.0, -1.0, -1.0])
    ref = f_jax.filter(x, u_des, 1.0)  # the pure-JAX decision
    lower, upper = np.asarray(f_jax.system.control_lower), np.asarray(f_jax.system.control_upper)
    first = c.filter("deputy", x, u_des, 1.0, t=0.0, seq=0)
    assert first.status == ref.status and "trajectory" not in first.raw  # the FMU's own trajectory
    fault = StepFault(prop)
    fault.arm(30)  # the 30th doStep of the next rollout fails
    r = c.filter("deputy", x, u_des, 1.0, t=1.0, seq=1)
    assert fault.fired == 1 and r.raw["trajectory"] == P.TRAJECTORY_MODEL_FALLBACK == "model_fallback"
    assert r.status == ref.status and r.intervening == ref.intervening
    np.testing.assert_allclose(r.u, ref.u, atol=1e-9)
    assert np.all(r.u >= lower - 1e-9) and np.all(r.u <= upper + 1e-9)
    again = c.filter("deputy", x, u_des, 1.0, t=2.0, seq=2)
    assert "trajectory" not in again.raw and prop.last_ok  # the next decision uses the FMU again
    switch.dead = True  # the simulator crashes: every rollout from now on raises
    for seq in (3, 4):
        r = c.filter("deputy", x, u_des, 1.0, t=float(seq), seq=seq)
        assert r.raw["trajectory"] == "model_fallback" and r.status == ref.status
        np.testing.assert_allclose(r.u, ref.u, atol=1e-9)


# ====================================================================== a bounded soak (the CI profile of bench/service_soak.py)
def _soak_module():
    spec = importlib.util.spec_from_file_location("service_soak", ROOT / "bench" / "service_soak.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_short_soak_answers_every_request_with_bounded_memory(tmp_path):
    soak = _soak_module()
    report = soak.run(soak.parse_args(["--agents", "3", "--rate", "100", "--seconds", "4", "--rss-period", "0.5"]))
    assert report["sent"] >= 0.9 * 3 * 100 * 4 and report["unanswered"] == 0 and report["errors"] == 0, report
    assert report["answered"] == report["sent"] and report["round_trip_ms"]["p50"] > 0
    rss = report["rss"]
    assert len(rss["samples"]) >= 4 and rss["growth_mb"] < 20.0, rss


# ====================================================================== nothing lost from the audit log
def test_nothing_the_service_answered_is_missing_from_the_audit_log(logs, tmp_path):
    """The fuzz corpus' queries (every one refused), valid requests with retries, reordering and clock
    jumps, then SIGTERM: the log holds one record per answer, of the answer's kind, nothing dropped,
    and replay recomputes every decision identically."""
    from rta_service.service.audit_format import read_log
    from rta_service.service.replay import replay
    from test_service_fuzz import SVC as FUZZ_SVC
    from test_service_fuzz import FLOOR_SEQ, FLOOR_T, Sender, corpus

    port, path = free_port(), tmp_path / "audit.log"
    proc = serve(logs, port, "--service-name", FUZZ_SVC, "--filter-kind", "demo", "--audit-log", str(path),
                 "--audit-flush-ms", "20")
    try:
        with RTAClient(connect=[ep(port)], service=FUZZ_SVC, timeout=5.0) as c:
            c.wait_ready(READY_TIMEOUT)
            answered = {"decide": 0, "retry": 0, "refused": 0}
            for k in range(40):  # valid traffic, with a retry, a reordered request and a clock jump every 10
                body = P.encode_filter_request(2 * k + 1, float(k), X0, [0.1 * (k % 12), 0.0], SC.dt)
                assert c.filter_raw("agent1", body).status == "ok"
                answered["decide"] += 1
                if k % 10 == 0:
                    c.filter_raw("agent1", body)
                    answered["retry"] += 1
                for late in ((2 * k, float(k)), (2 * k + 3, float(k) + 9000.0)):  # behind; a clock far ahead
                    with pytest.raises(RTARequestError):
                        c.filter("agent1", X0, [0.1, 0.0], SC.dt, t=late[1], seq=late[0])
                    answered["refused"] += 1
            for agent in SC.agents:  # the floors the corpus' regressions are built against
                assert c.filter(agent, X0, [0.1, 0.0], SC.dt, t=FLOOR_T, seq=FLOOR_SEQ).status == "ok"
                answered["decide"] += 1
            queries = [case for case in corpus(7, 3000) if case.op == "query" and "*" not in case.key]
            sender = Sender(c.session)
            for i, case in enumerate(queries):
                sender.send(i, case)
            sender.drain()
            assert all(len(sender.replies[i]) == 1 and sender.replies[i][0][0] == "err" for i in range(len(queries)))
            answered["refused"] += len(queries)
        assert proc.stop() == 0, proc.stderr()  # SIGTERM: the writer drains, fsyncs and closes
    finally:
        proc.stop()
    records, dropped = [], {}
    for f in sorted(tmp_path.glob("audit.log*")):
        log = read_log(str(f))
        records += log.records
        dropped.update(log.dropped)
        assert log.truncated_at is None
    kinds = {k: sum(r["kind"] == k for r in records) for k in answered}
    assert kinds == answered and not dropped, (kinds, answered, dropped)
    assert [r["record"] for r in records] == list(range(records[0]["record"], records[0]["record"] + len(records)))
    status, report = replay([str(f) for f in tmp_path.glob("audit.log*")])
    assert status == 0 and report["compared"] >= answered["decide"] and not report["differences"], report


# ====================================================================== a replica stopped mid-stream
REPLICA_LEASE_MS = 300


def test_a_stopped_leader_mid_stream_the_standby_takes_the_stream_from_the_documented_fail_safe(logs):
    """Two replicas behind a router, an agent streaming at 20 Hz; the leader is SIGSTOPped. The stream
    goes quiet for no longer than the lease and the promotion (the client's own fail-safe covers it),
    then the new leader's `safe` messages arrive with a higher term, each a decision or the documented
    fail-safe of a leader that starts as after a reset (``no_state`` until every part is in), within
    the bounds; and nothing more comes from the stopped one."""
    rport = free_port()
    procs = [Proc(["router", "--listen", ep(rport), "--lease-ms", str(REPLICA_LEASE_MS)], logs)]
    stopped = None
    try:
        procs[0].wait_line("READY", READY_TIMEOUT)
        replicas = [Proc(["serve", "--scenario", DEMO, "--filter-kind", "demo", "--no-warmup", "--service-name", "rep",
                          "--lease-ms", str(REPLICA_LEASE_MS), "--deadline", "0.3", "--zenoh-mode", "client",
                          "--connect", ep(rport)], logs) for _ in range(2)]
        procs += replicas
        for p in replicas:
            p.wait_line("READY", READY_TIMEOUT)
        with RTAClient(connect=[ep(rport)], service="rep", mode="client", timeout=DEADLINE) as c:
            c.wait_ready(READY_TIMEOUT)
            end = time.monotonic() + 15.0
            while True:  # both replicas up, one leading
                sts = {st["instance"]["pid"]: st for st in _statuses(c)}
                roles = sorted(st["replica"]["role"] for st in sts.values())
                if roles == ["leader", "standby"]:
                    break
                assert time.monotonic() < end, sts
                time.sleep(0.05)
            leader_pid = next(pid for pid, st in sts.items() if st["replica"]["role"] == "leader")
            leader = next(p for p in replicas if p.p.pid == leader_pid)
            safe = Collector()
            c.subscribe_safe("agent1", safe)
            c.status()
            seq, t0 = [0], time.monotonic()

            def desired_pump(stop):
                while not stop.is_set():
                    seq[0] += 1
                    c.publish_desired("agent1", [0.1, 0.0], SC.dt, t=time.monotonic() - t0, seq=seq[0])
                    stop.wait(0.05)

            stop = threading.Event()
            with StatePump(c, lambda: time.monotonic() - t0):
                pump = threading.Thread(target=desired_pump, args=(stop,), daemon=True)
                pump.start()
                try:
                    safe.wait_for(lambda r: r.status == "ok", 5.0)
                    old_term = [r for _, r in safe.items if r.term is not None][-1].term
                    os.kill(leader.p.pid, signal.SIGSTOP)
                    stopped, t_stop = leader, time.monotonic()
                    t_new = safe.wait_for(lambda r: r.term is not None and r.term > old_term, 10.0)
                    safe.wait_for(lambda r: r.term is not None and r.term > old_term and r.status == "ok", 5.0)
                finally:
                    stop.set()
                    pump.join(5)
            with safe.cv:
                items = list(safe.items)
            before = [t for t, r in items if r.term == old_term and t < t_stop]
            gap = t_new - max(before)
            assert gap <= REPLICA_LEASE_MS / 1000 + 1.2 + MARGIN, gap  # the lease, the promotion, 2 loaded cores
            assert not [r for t, r in items if r.term == old_term and t > t_stop + 0.2]  # nothing from the stopped one
            new = [r for t, r in items if r.term is not None and r.term > old_term]
            assert len({r.replica for r in new}) == 1 and new[0].replica != items[0][1].replica
            first_ok = next(i for i, r in enumerate(new) if r.status == "ok")
            assert all(r.fallback in (P.FALLBACK_NO_STATE, P.FALLBACK_STALE, P.FALLBACK_WATCHDOG)
                       and r.status == P.STATUS_FAIL_SAFE for r in new[:first_ok]), [(r.status, r.fallback) for r in new]
            assert all(_within_bounds(r.u) for r in new)
    finally:
        if stopped is not None:
            os.kill(stopped.p.pid, signal.SIGCONT)
        for p in reversed(procs):
            p.stop()


def _statuses(c) -> list[dict]:
    try:
        return c.status_all(timeout=0.5)
    except (RTAUnavailable, RTATimeout):
        return []
