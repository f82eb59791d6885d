"""Team requests (issue 17; docs/protocol.md "Team requests"): one query, several agents' decisions.

Direct host tests on the 5-deputy inspection scenario (the vmapped team program against each
agent's own filter, bit for bit; per-agent errors; a non-finite command in one agent; bounds; the
audit log and replay), and one real ``serve`` process over Zenoh on a free loopback port.
"""

from __future__ import annotations

import dataclasses
import math
import struct

import numpy as np
import pytest

from rta_service.service import audit_format as F
from rta_service.service import protocol as P
from rta_service.service import replay as R
from rta_service.service.config import AuditSettings, ServiceConfig
from rta_service.service.host import ServiceHost
from rta_service.service.scenario import load_scenario
from rta_service.service.team_requests import TeamRequests, parse_team_reply

COMPARED = ("u", "values", "active", "status", "fallback", "intervening")
DT = 1.0


def bits(v):
    """A reply field with every float as its 8 bytes (bit-for-bit comparison)."""
    if isinstance(v, float):
        return struct.pack(">d", v)
    if isinstance(v, dict):
        return {k: bits(e) for k, e in v.items()}
    if isinstance(v, (list, tuple)):
        return [bits(e) for e in v]
    return v


def same_decision(a: dict, b: dict) -> bool:
    return all(bits(a[f]) == bits(b[f]) for f in COMPARED)


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("inspection")


def make_host(scenario, **cfg) -> ServiceHost:
    return ServiceHost(scenario, ServiceConfig(scenario="inspection", warmup=False, **cfg))


def warm_team(host) -> None:
    """Build the host's team requests and compile the team program now (the service does it on a thread)."""
    host.handle_team_filter(b"{}", None)
    host.team_requests.warmup(host.scenario.initial_state(), DT)


@pytest.fixture(scope="module")
def hosts(scenario):
    """(team host, single-request host): the same filters (one compiled program), separate state."""
    team, single = make_host(scenario), make_host(scenario)
    warm_team(team)
    return team, single


@pytest.fixture
def fresh(hosts):
    for h in hosts:
        h.reset()
        for rt in h.agents.values():
            rt.clear_counters()
        h.service_errors.clear()
    return hosts


def team_body(seq, t, x, u_des: dict, dt=DT, enc=P.JSON, raw=False, **extra) -> bytes:
    """A team request; ``raw``: ``u_des`` holds the agents' entries as they are sent."""
    agents = dict(u_des) if raw else {a: {"u_des": np.asarray(u).tolist()} for a, u in u_des.items()}
    msg = {"v": 1, "seq": seq, "t": t, "dt": dt, "x": np.asarray(x).tolist(), "agents": agents}
    msg.update(extra)
    return P.dumps(msg, enc)


def team(host, body, enc=P.JSON) -> dict:
    ok, out, got_enc = host.handle_team_filter(body, enc)
    assert ok, out
    assert got_enc == enc
    return P.loads(out, enc)


def single(host, agent, seq, t, x, u, enc=P.JSON) -> dict:
    ok, out, _ = host.handle_filter(agent, P.dumps(P.filter_request(seq, t, x, u, DT), enc), enc)
    return P.loads(out, enc)


def states(scenario, steps, seed=0):
    """(x, {agent: u_des}) per step: perturbed states, commands from gentle to far beyond the bounds."""
    rng = np.random.default_rng(seed)
    x0 = scenario.initial_state()
    for k in range(steps):
        x = x0.copy()
        x[:-1] += rng.normal(0.0, 30.0 * k, x0.size - 1)
        yield x, {a: rng.uniform(-3.0, 3.0, 3) * (k + 1) for a in scenario.agents}


# ---------------------------------------------------------------- the decisions
@pytest.mark.parametrize("enc", [P.JSON, P.MSGPACK])
def test_team_decisions_equal_single_requests_bit_for_bit(fresh, scenario, enc):
    th, sh = fresh
    interventions = 0
    for k, (x, u) in enumerate(states(scenario, 6)):
        got = team(th, team_body(k, float(k), x, u, enc=enc), enc)
        assert got["seq"] == k and got["vmapped"] == 5  # every agent by the one team program
        assert list(got["agents"]) == list(u)
        for a, ua in u.items():
            want = single(sh, a, k, float(k), x, ua, enc)
            entry = got["agents"][a]
            assert same_decision(entry, want), (a, k, entry, want)
            assert entry["seq"] == k and P.parse_reply(entry) is entry
            interventions += entry["intervening"]
    assert interventions > 10  # the commands were moved, not passed through
    # the filter state each agent's own filter holds afterwards is the one its single requests left
    for a in scenario.agents:
        assert np.array_equal(th.agents[a].rta._flat, sh.agents[a].rta._flat)
    for a in scenario.agents:  # the same counters as for single requests
        ct, cs = th.agents[a].counters(), sh.agents[a].counters()
        assert (ct["requests"], ct["interventions"], ct["fallbacks"], ct["errors"]) == \
               (cs["requests"], cs["interventions"], cs["fallbacks"], cs["errors"])
        assert ct["latency_us"]["n"] == 6


def test_part_of_the_team_and_mixed_with_single_requests(fresh, scenario):
    th, sh = fresh
    (x, u), (x2, u2) = list(states(scenario, 3))[1:]
    part = {a: u[a] for a in ("deputy4", "deputy2")}
    got = team(th, team_body(3, 1.0, x, part))
    assert got["vmapped"] == 2 and list(got["agents"]) == ["deputy4", "deputy2"]
    for a in part:
        assert same_decision(got["agents"][a], single(sh, a, 3, 1.0, x, u[a]))
    # deputy1 was not asked for: its filter state and bookkeeping are untouched
    assert th.agents["deputy1"].last_seq is None and th.agents["deputy1"].requests == 0
    # a single request after a team request continues the agent's own seq/t rules
    assert same_decision(single(th, "deputy2", 4, 2.0, x2, u2["deputy2"]), single(sh, "deputy2", 4, 2.0, x2, u2["deputy2"]))
    assert single(th, "deputy4", 3, 2.0, x2, u2["deputy4"])["error"] == P.E_SEQ


def test_exact_retry_answers_the_cached_replies(fresh, scenario):
    th, _ = fresh
    x, u = next(iter(states(scenario, 1)))
    body = team_body(7, 0.0, x, u)
    first, again = team(th, body), team(th, body)
    for a in u:
        assert same_decision(first["agents"][a], again["agents"][a])
        assert th.agents[a].requests == 1
    other = team(th, team_body(7, 0.0, x, {a: v * 0.5 for a, v in u.items()}))  # same seq, other bytes
    assert {e["error"] for e in other["agents"].values()} == {P.E_SEQ}


# ---------------------------------------------------------------- errors: per agent, or the whole request
def test_per_agent_errors_leave_the_others_decided(fresh, scenario):
    th, sh = fresh
    x, u = next(iter(states(scenario, 1)))
    assert "error" not in single(th, "deputy3", 5, 0.0, x, u["deputy3"])  # deputy3's floor: seq 5
    entries = {"deputy1": {"u_des": u["deputy1"].tolist()},
               "nobody": {"u_des": [0.0, 0.0, 0.0]},
               "deputy2": {"u_des": [0.0, 0.0]},
               "deputy3": {"u_des": u["deputy3"].tolist()},  # seq 2 after its 5
               "deputy4": {"u_des": ["a", 0.0, 0.0]},
               "deputy5": [1.0, 2.0, 3.0]}
    got = team(th, team_body(2, 0.0, x, entries, raw=True))
    e = got["agents"]
    assert (e["nobody"]["error"], e["deputy2"]["error"], e["deputy3"]["error"], e["deputy4"]["error"],
            e["deputy5"]["error"]) == (P.E_UNKNOWN_AGENT, P.E_LENGTH, P.E_SEQ, P.E_TYPE, P.E_TYPE)
    assert "deputy2" in e["deputy2"]["message"] and "u_des" in e["deputy2"]["message"]
    assert same_decision(e["deputy1"], single(sh, "deputy1", 2, 0.0, x, u["deputy1"]))
    assert th.service_errors[P.E_UNKNOWN_AGENT] == 1
    assert th.agents["deputy2"].error_codes[P.E_LENGTH] == 1 and th.agents["deputy2"].requests == 0
    assert th.agents["deputy3"].last_seq == 5  # a refused entry changes no bookkeeping
    own = team(th, team_body(2, 0.0, x, {"deputy3": {"u_des": u["deputy3"].tolist(), "seq": 6}}, raw=True))
    assert same_decision(own["agents"]["deputy3"], single(sh, "deputy3", 6, 0.0, x, u["deputy3"]))


def test_entries_the_batch_check_hands_to_the_one_by_one_check(fresh, scenario):
    """The entries are checked in one numpy pass; what that pass cannot judge alone (a bool, an
    integer beyond float64 that breaks the whole pass) gets the one-by-one check's error, and the
    others are still decided exactly as single requests (integers are numbers)."""
    th, sh = fresh
    x, u = next(iter(states(scenario, 1)))
    entries = {"deputy1": {"u_des": [True, 0.0, 0.0]},
               "deputy2": {"u_des": [10**320, 0.0, 0.0]},
               "deputy3": {"u_des": [0, 1, -1]},
               "deputy4": {"u_des": u["deputy4"].tolist(), "note": "extra keys are ignored"}}
    got = team(th, team_body(4, 0.0, x, entries, raw=True))["agents"]
    assert (got["deputy1"]["error"], got["deputy2"]["error"]) == (P.E_TYPE, P.E_TYPE)
    assert "u_des[0]" in got["deputy1"]["message"] and "beyond float64" in got["deputy2"]["message"]
    assert same_decision(got["deputy3"], single(sh, "deputy3", 4, 0.0, x, np.array([0.0, 1.0, -1.0])))
    assert same_decision(got["deputy4"], single(sh, "deputy4", 4, 0.0, x, u["deputy4"]))
    assert th.agents["deputy1"].error_codes[P.E_TYPE] == 1 and th.agents["deputy1"].requests == 0


def _spoil(msg: dict, what: str) -> None:
    if what == "no agents":
        del msg["agents"]
    elif what == "agents list":
        msg["agents"] = [[0.0, 0.0, 0.0]]
    elif what == "agents empty":
        msg["agents"] = {}
    elif what == "x nan":
        msg["x"][4] = float("nan")
    elif what == "x short":
        msg["x"] = msg["x"][:-1]
    elif what == "dt zero":
        msg["dt"] = 0.0
    elif what == "seq negative":
        msg["seq"] = -1
    else:
        raise AssertionError(what)


@pytest.mark.parametrize("body, code", [
    (b"", P.E_DECODE),
    (b"[1]", P.E_NOT_OBJECT),
    (b'{"v": 2}', P.E_VERSION),
    ("no agents", P.E_MISSING),
    ("agents list", P.E_TYPE),
    ("agents empty", P.E_LENGTH),
    ("x nan", P.E_NONFINITE),
    ("x short", P.E_LENGTH),
    ("dt zero", P.E_DT),
    ("seq negative", P.E_RANGE),
])
def test_a_bad_shared_part_refuses_the_whole_request(fresh, scenario, body, code):
    th, _ = fresh
    x = scenario.initial_state()
    ok_agents = {a: np.zeros(3) for a in scenario.agents}
    if isinstance(body, str):
        msg = P.loads(team_body(0, 0.0, x, ok_agents))
        _spoil(msg, body)
        body = P.dumps(msg)
    ok, out, _ = th.handle_team_filter(body, None)
    assert not ok and P.loads(out)["error"] == code
    assert th.service_errors[code] == 1
    assert all(rt.requests == 0 and rt.last_seq is None for rt in th.agents.values())
    ok, out, _ = th.handle_team_filter(team_body(0, 0.0, x, ok_agents), "text/json")
    assert not ok and P.loads(out)["error"] == P.E_ENCODING


def test_nonfinite_command_gives_only_that_agent_its_fail_safe(fresh, scenario):
    th, sh = fresh
    x, u = next(iter(states(scenario, 1)))
    for bad in (float("nan"), float("inf"), -float("inf")):
        th.reset()
        sh.reset()
        uu = dict(u, deputy2=np.array([0.1, bad, 0.0]))
        got = team(th, team_body(0, 0.0, x, uu, enc=P.MSGPACK), P.MSGPACK)
        fs = got["agents"]["deputy2"]
        assert (fs["status"], fs["fallback"], fs["intervening"], fs["active"]) == ("fail_safe", "nonfinite", True, [])
        assert np.array_equal(fs["u"], th.fail_safe_u("deputy2", x)) and all(-1.0 <= v <= 1.0 for v in fs["u"])
        assert got["vmapped"] == 4
        for a in ("deputy1", "deputy3", "deputy4", "deputy5"):
            assert same_decision(got["agents"][a], single(sh, a, 0, 0.0, x, u[a]))
        assert th.agents["deputy2"].last_seq is None  # not a decision: the seq may come again
    assert th.agents["deputy2"].error_codes[P.E_NONFINITE] == 3 and th.agents["deputy2"].fallbacks == 3
    # strict JSON: the reply is RFC 8259 JSON (no NaN literal anywhere)
    body = team_body(1, 0.0, x, dict(u, deputy2=np.array([np.nan, 0.0, 0.0])), strict_json=True)
    ok, out, _ = th.handle_team_filter(body, None)
    assert ok and b"NaN" not in out and P.loads(out)["nonfinite"] == []


def test_every_command_within_the_bounds(fresh, scenario):
    th, _ = fresh
    x = scenario.initial_state()
    got = team(th, team_body(0, 0.0, x, {a: np.array([1e6, -1e6, 3.0]) for a in scenario.agents}))
    for a, e in got["agents"].items():
        lo, hi = th.agents[a].rta.system.control_lower, th.agents[a].rta.system.control_upper
        assert np.all(np.asarray(e["u"]) >= lo) and np.all(np.asarray(e["u"]) <= hi) and e["intervening"]


def test_a_command_outside_the_bounds_becomes_the_fail_safe(scenario):
    """A filter whose answer leaves its bounds (fault injected into one agent's own filter, decided alone)."""
    host = make_host(scenario)  # its own filter objects (the compiled program is the module's)
    rt = host.agents["deputy1"]
    real = rt.rta.filter

    def too_far(x, u, dt):  # the filter's own result, its command moved to 5 N (bounds: 1 N)
        return dataclasses.replace(real(x, u, dt), u=np.full(3, 5.0))

    rt.rta.filter = too_far
    host.team_requests = TeamRequests(host)
    host.team_requests._groups.clear()  # each agent alone: the injected filter is the one called
    x = host.scenario.initial_state()
    got = team(host, team_body(0, 0.0, x, {"deputy1": np.zeros(3), "deputy2": np.zeros(3)}))
    e = got["agents"]["deputy1"]
    assert (e["status"], e["fallback"]) == ("fail_safe", P.FALLBACK_INTERNAL)
    assert all(-1.0 <= v <= 1.0 for v in e["u"]) and rt.error_codes[P.E_INTERNAL] == 1
    assert got["agents"]["deputy2"]["status"] != "fail_safe"


@pytest.mark.parametrize("bad", [5.0, np.nan, np.inf], ids=["outside", "nan", "inf"])
def test_a_bad_row_of_the_team_program_becomes_that_agents_fail_safe(fresh, scenario, bad):
    """The batch check of the vmapped program's output (fault injected into its rows): a command
    outside the bounds or not finite is that agent's internal-error fail-safe, its filter state stays
    as it was; the other rows of the same call are decided and their states advance."""
    th, sh = fresh
    tf = next(iter(th.team_requests._teams.values()))
    real, u_cols = tf.decide, tf.filt._packing.u

    def faulty(x, U, dt):
        out = real(x, U, dt).copy()
        out[tf.names.index("deputy3"), u_cols.start + 1] = bad
        return out

    x, u = list(states(scenario, 2))[1]
    before = th.agents["deputy3"].rta._flat.copy()
    tf.decide = faulty
    try:
        got = team(th, team_body(1, 0.0, x, u))
    finally:
        del tf.decide
    assert got["vmapped"] == 5  # decided by the program: the check is the batch one
    e = got["agents"]["deputy3"]
    assert (e["status"], e["fallback"], e["intervening"]) == ("fail_safe", P.FALLBACK_INTERNAL, True)
    assert all(-1.0 <= v <= 1.0 for v in e["u"]) and th.agents["deputy3"].error_codes[P.E_INTERNAL] == 1
    assert np.array_equal(th.agents["deputy3"].rta._flat, before)
    for a in ("deputy1", "deputy2", "deputy4", "deputy5"):
        assert same_decision(got["agents"][a], single(sh, a, 1, 0.0, x, u[a]))
        assert np.array_equal(th.agents[a].rta._flat, sh.agents[a].rta._flat)


def test_a_nonfinite_constraint_value_reaches_the_json_reply_as_nan(fresh, scenario):
    """A decision may carry a non-finite constraint value (h); the JSON reply writes it as NaN
    (the fast encoder, which would write null, is used only when the batch found none)."""
    th, _ = fresh
    tf = next(iter(th.team_requests._teams.values()))
    real, layout = tf.decide, tf.filt._packing
    first_value = layout.u.stop + 5 + 2 * len(layout.row_labels)  # the packed h starts here

    def with_nan(x, U, dt):
        out = real(x, U, dt).copy()
        out[tf.names.index("deputy2"), first_value] = np.nan
        return out

    x, u = next(iter(states(scenario, 1)))
    tf.decide = with_nan
    try:
        got = team(th, team_body(0, 0.0, x, u))
    finally:
        del tf.decide
    first = layout.constraint_names[0]
    assert math.isnan(got["agents"]["deputy2"]["values"][first])
    assert all(math.isfinite(got["agents"][a]["values"][first]) for a in ("deputy1", "deputy3"))


# ---------------------------------------------------------------- the audit log and replay
def test_team_decisions_are_audited_as_team_records_and_replay_recomputes_them(scenario, tmp_path):
    path = str(tmp_path / "audit.log")
    host = make_host(scenario, audit=AuditSettings(path=path, flush_records=1))
    host.start()
    try:
        warm_team(host)
        for k, (x, u) in enumerate(states(scenario, 4, seed=3)):
            if k == 2:
                u = dict(u, deputy5=np.array([np.nan, 0.0, 0.0]), nobody=np.zeros(3))
            got = team(host, team_body(2 * k, float(k), x, u))
            assert got["vmapped"] == (4 if k == 2 else 5)
            assert "error" not in single(host, "deputy1", 2 * k + 1, float(k), x, u["deputy1"])  # interleaved
    finally:
        host.stop()
    status, report = R.replay([path])
    assert status == R.EXIT_IDENTICAL, R.format_report(status, report)
    recs = F.read_log(path).records
    teams = [r for r in recs if r["kind"] == F.TEAM]  # one a team program call, its members in the request's order
    assert [len(r["team"]["agents"]) for r in teams] == [5, 5, 4, 5] and report["differences"] == []
    assert [m["agent"] for m in teams[2]["team"]["agents"]] == [a for a in scenario.agents if a != "deputy5"]
    assert not [r for r in recs if r["op"] == F.OP_TEAM and r["kind"] == F.DECIDE]  # none decided alone here
    assert [r["kind"] for r in recs if r["op"] == F.OP_TEAM and r["agent"] == "deputy5"].count(F.FAIL_SAFE) == 1
    assert report["compared"] >= 19 + 4 + 1


# ---------------------------------------------------------------- over Zenoh: one real serve process
@pytest.fixture(scope="module")
def served(tmp_path_factory):
    from rta_service.service.client import RTAClient
    from service_procs import READY_TIMEOUT, ep, free_port, serve

    port = free_port()
    proc = serve(tmp_path_factory.mktemp("team-svc"), port)  # the demo scenario, the library's ExplicitASIF
    client = RTAClient(connect=[ep(port)], timeout=5.0)
    try:
        client.wait_ready(READY_TIMEOUT)
        yield proc, client
    finally:
        client.close()
        rc = proc.stop()
        assert rc == 0, proc.stderr()


def test_team_request_over_zenoh(served):
    from rta_service.service.client import RTAClient
    from rta_service.service.demo import make_scenario

    proc, c = served
    sc = make_scenario()
    x = sc.initial_state()
    agents = list(sc.agents)
    u = {a: np.array([0.9, -0.4]) * (i + 1) for i, a in enumerate(agents)}
    reply = c.filter_team(u, x, 0.05, t=0.0, seq=0)
    # the demo builds each agent's filter on its own (no shared compiled program): decided one by one
    assert reply.vmapped == 0 and reply.seq == 0
    assert reply.errors == {} and set(reply.replies) == set(agents) and reply.replica is not None
    c.reset()
    for a in agents:  # the same inputs as single requests: the same bits
        one = c.filter(a, x, u[a], 0.05, t=0.0, seq=0)
        assert same_decision(reply.replies[a].raw, one.raw)
        assert np.all(np.abs(reply.replies[a].u) <= 1.0)
    # per-agent errors in one OK reply; msgpack; the per-agent filter queryable did not answer the team key
    with RTAClient(session=c.session, timeout=5.0, encoding="msgpack") as m:
        r = m.filter_team({agents[0]: u[agents[0]], "nobody": [0.0, 0.0], agents[1]: [np.nan, 0.0]}, x, 0.05, t=1.0, seq=5)
    assert r.errors["nobody"].code == P.E_UNKNOWN_AGENT
    assert r.replies[agents[1]].fallback == "nonfinite" and r.replies[agents[0]].status == "ok"
    st = c.status()
    assert st["service_errors"] == {P.E_UNKNOWN_AGENT: 1}  # not one per team request for an agent 'team'
    bad = P.dumps({"v": 1, "seq": 9, "t": 2.0, "dt": 0.05, "x": [0.0], "agents": {agents[0]: {"u_des": [0.0, 0.0]}}})
    from rta_service.service.client import RTARequestError

    with pytest.raises(RTARequestError) as exc:
        c.filter_team_raw(bad, [agents[0]])
    assert exc.value.code == P.E_LENGTH


def test_team_requests_in_flight_over_zenoh(served):
    """``filter_team_send``: several team requests in flight, read in order, are the closed loop's
    decisions bit for bit; one the service receives after a later seq of its agents is each agent's
    ``seq_regression`` (typed, never decided or dropped); a result is read once."""
    from rta_service.service.demo import make_scenario

    _, c = served
    sc = make_scenario()
    x, agents = sc.initial_state(), list(sc.agents)
    steps = [{a: np.array([0.9, -0.4]) * (i + 1) * (k + 1) for i, a in enumerate(agents)} for k in range(3)]
    c.reset()
    closed = [c.filter_team(u, x, 0.05, t=0.05 * k, seq=k) for k, u in enumerate(steps)]
    c.reset()
    pending = [c.filter_team_send(u, x, 0.05, t=0.05 * k, seq=k) for k, u in enumerate(steps)]
    piped = [p.result() for p in pending]
    for k, (want, got) in enumerate(zip(closed, piped)):
        assert got.seq == k and got.errors == {} and set(got.replies) == set(agents)
        assert all(same_decision(got.replies[a].raw, want.replies[a].raw) for a in agents)
    assert sum(r.replies[a].intervening for r in piped for a in agents) > 0
    with pytest.raises(RuntimeError, match="already read"):
        pending[0].result()
    late = c.filter_team_send(steps[0], x, 0.05, t=1.0, seq=20)
    early = c.filter_team_send(steps[1], x, 0.05, t=0.9, seq=19)
    assert late.result().errors == {}
    r = early.result()
    assert r.replies == {} and set(r.errors) == set(agents)
    assert {e.code for e in r.errors.values()} == {P.E_SEQ}
    # no service on the key: result() raises the typed error after its retry (sent again), never returns nothing
    from rta_service.service.client import RTAClient, RTAUnavailable

    with RTAClient(session=c.session, service="nobody", timeout=1.0, retries=1) as none:
        gone = none.filter_team_send(steps[0], x, 0.05, t=2.0, seq=30)
        with pytest.raises(RTAUnavailable, match="empty reply set"):
            gone.result()


def test_the_team_program_is_traced_once(fresh, scenario):
    """Whole-team and part-of-team requests, other states and periods: the one compiled step
    program, no retracing per call (a trace costs seconds), no second program."""
    th, _ = fresh
    tf = next(iter(th.team_requests._teams.values()))
    step = tf._programs.compiled["step"]
    assert step._cache_size() == 1
    for k, (x, u) in enumerate(states(scenario, 4)):
        part = u if k % 2 == 0 else {a: u[a] for a in ("deputy4", "deputy2", "deputy3")}
        got = team(th, team_body(k, float(k), x, part, dt=DT * (1.0 - 0.2 * k)))
        assert got["vmapped"] == len(part) and list(got["agents"]) == list(part)
    assert step._cache_size() == 1 and set(tf._programs.compiled) <= {"step", "fallback"}


def _sent_reply(th, scenario) -> tuple[dict, list]:
    """A team reply as the service sent it (msgpack, decoded) and the agents asked for."""
    x, u = next(iter(states(scenario, 1)))
    ok, out, _ = th.handle_team_filter(team_body(0, 0.0, x, u, enc=P.MSGPACK), P.MSGPACK)
    assert ok
    return P.loads(out, P.MSGPACK), list(u)


@pytest.mark.parametrize("field, value, code", [
    ("u", [float("nan"), 0.0, 0.0], P.E_NONFINITE),
    ("u", [0.0, float("-inf"), 0.0], P.E_NONFINITE),
    ("u", [True, 0.0, 0.0], P.E_TYPE),
    ("u", [10**400, 0.0, 0.0], P.E_TYPE),
    ("u", [0.0, "1", 0.0], P.E_TYPE),
    ("u", [0.0, None, 0.0], P.E_TYPE),
    ("u", [], P.E_TYPE),
    ("values", {"a": True}, P.E_TYPE),
    ("values", {"a": 0.5, "b": "0.5"}, P.E_TYPE),
    ("values", {"a": [0.5]}, P.E_TYPE),
    ("values", [0.5], P.E_TYPE),
    ("active", ["x", 1], P.E_TYPE),
    ("active", "x", P.E_TYPE),
    ("intervening", 1, P.E_TYPE),
    ("latency_us", None, P.E_TYPE),
    ("fallback", 3, P.E_TYPE),
    ("seq", 1.0, P.E_TYPE),
])
def test_the_client_refuses_a_bad_entry_of_a_team_reply(fresh, scenario, field, value, code):
    """The client's check of each entry (``parse_team_reply``: its one-pass type checks for the usual
    entry) refuses what the full check refuses: a command that is not finite plain numbers, a
    constraint value that is not a number, a name that is not a string, a wrong type."""
    obj, agents = _sent_reply(fresh[0], scenario)
    assert parse_team_reply(obj, agents) is not None  # as sent: accepted
    obj["agents"]["deputy3"][field] = value
    with pytest.raises(P.ProtocolError) as exc:
        parse_team_reply(obj, agents)
    assert exc.value.code == code


def test_the_client_accepts_the_unusual_valid_entries_and_names_a_missing_field(fresh, scenario):
    obj, agents = _sent_reply(fresh[0], scenario)
    e = obj["agents"]["deputy2"]
    e["u"] = [1e308, 1e308, -1e308]  # finite entries whose sum overflows: the full check accepts them
    obj["agents"]["deputy4"]["u"] = [1, 0, -1]  # integers are numbers
    obj["agents"]["deputy4"]["values"] = {"a": None, "b": np.float64(0.5), "c": 3, "d": float("nan")}
    got = parse_team_reply(obj, agents)
    assert got["deputy2"]["u"] == [1e308, 1e308, -1e308] and got["deputy4"]["u"] == [1, 0, -1]
    del obj["agents"]["deputy5"]["status"]
    with pytest.raises(P.ProtocolError, match="'status'") as exc:
        parse_team_reply(obj, agents)
    assert exc.value.code == P.E_MISSING


def test_the_team_key_is_built_in_keyexpr_and_left_alone_by_the_per_agent_filter():
    from rta_service.service.keyexpr import ANY_AGENT, ServiceKeys, is_team

    k = ServiceKeys("svc")
    assert k.team_filter == "rta/svc/team/filter" and is_team(k.team_filter)
    assert not any(is_team(key) for key in (k.filter("deputy1"), k.filter(ANY_AGENT), k.agent_reset("team"),
                                            k.state("team"), "rta/svc/team/filter/x"))
