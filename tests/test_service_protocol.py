"""Pure tests of the service's protocol, config, keys, stream assembly and host (no Zenoh session)."""

import math

import numpy as np
import pytest

from rta_service.service import config as C
from rta_service.service import protocol as P
from rta_service.service.streams import StateAssembler, Watchdog


def req(**over):
    m = {"v": 1, "seq": 3, "t": 0.5, "x": [0.0, 1.0, 2.0], "u_des": [0.1], "dt": 0.1}
    m.update(over)
    return m


@pytest.mark.parametrize("enc", P.ENCODINGS)
def test_roundtrip(enc):
    r = P.decode_filter_request(P.dumps(req(), enc), enc, 3, 1)
    assert r.seq == 3 and r.t == 0.5 and r.dt == 0.1
    np.testing.assert_array_equal(r.x, [0, 1, 2])


@pytest.mark.parametrize(
    "payload,code",
    [
        (b"", P.E_DECODE),
        (b"{nope", P.E_DECODE),
        (b"[1, 2]", P.E_NOT_OBJECT),
        (b'{"seq": 1}', P.E_MISSING),
        (P.dumps(req(v=2)), P.E_VERSION),
        (P.dumps(req(v="1")), P.E_VERSION),
        (P.dumps({k: v for k, v in req().items() if k != "dt"}), P.E_MISSING),
        (P.dumps(req(seq="a")), P.E_TYPE),
        (P.dumps(req(seq=1.5)), P.E_TYPE),
        (P.dumps(req(x="abc")), P.E_TYPE),
        (P.dumps(req(x=[0, True, 1])), P.E_TYPE),
        (P.dumps(req(x=[0, 1])), P.E_LENGTH),
        (P.dumps(req(u_des=[0, 1])), P.E_LENGTH),
        (b'{"v":1,"seq":1,"t":0,"x":[0,NaN,1],"u_des":[0],"dt":0.1}', P.E_NONFINITE),
        (b'{"v":1,"seq":1,"t":0,"x":[0,1,1],"u_des":[Infinity],"dt":0.1}', P.E_NONFINITE),
        (b'{"v":1,"seq":1,"t":NaN,"x":[0,1,1],"u_des":[0],"dt":0.1}', P.E_NONFINITE),
        (b'{"v":1,"seq":1,"t":0,"x":[0,1,1' + b"0" * 400 + b'],"u_des":[0],"dt":0.1}', P.E_TYPE),  # an integer literal beyond float64
        (P.dumps(req(dt=0.0)), P.E_DT),
        (P.dumps(req(dt=-1.0)), P.E_DT),
    ],
)
def test_request_errors(payload, code):
    with pytest.raises(P.ProtocolError) as ei:
        P.decode_filter_request(payload, P.JSON, 3, 1)
    assert ei.value.code == code
    assert code in P.ERROR_CODES


def test_fast_codec_keeps_the_nonfinite_semantics():
    # Finite messages take orjson; a message with NaN/inf takes the json path, which writes the
    # NaN/Infinity literals this protocol uses, and the service still answers "nonfinite".
    fin = P.encode_filter_request(1, 0.5, [0.0, 1.0, 2.0], [0.1], 0.1)
    assert P.decode_filter_request(fin, P.JSON, 3, 1).x.tolist() == [0.0, 1.0, 2.0]
    bad = P.encode_filter_request(1, 0.5, [0.0, float("nan"), 2.0], [0.1], 0.1)
    assert b"NaN" in bad
    with pytest.raises(P.ProtocolError) as e:
        P.decode_filter_request(bad, P.JSON, 3, 1)
    assert e.value.code == P.E_NONFINITE and "x[1]" in e.value.message
    with pytest.raises(P.ProtocolError) as e:
        P.decode_filter_request(b'{"v":1,"seq":1,"t":0,"x":[0,1,Infinity],"u_des":[0],"dt":0.1}', P.JSON, 3, 1)
    assert e.value.code == P.E_NONFINITE
    reply = P.fail_safe_reply(4, [0.5], "watchdog")
    reply["values"] = {"wall": float("nan"), "speed": 1.0}
    back = P.loads(P.encode_reply(reply))
    assert math.isnan(back["values"]["wall"]) and back["values"]["speed"] == 1.0
    reply["values"] = {"wall": 2.0}
    assert P.loads(P.encode_reply(reply)) == reply
    # finite values whose sum overflows are still accepted (the sum is only a fast pre-check)
    big = P.decode_filter_request(P.dumps(req(x=[1e308, 1e308, -1e308])), P.JSON, 3, 1)
    assert big.x.tolist() == [1e308, 1e308, -1e308]
    # integers stay integers, bools are not numbers
    assert P.decode_filter_request(P.dumps(req(x=[0, 1, 2])), P.JSON, 3, 1).x.dtype == np.float64
    with pytest.raises(P.ProtocolError) as e:
        P.decode_filter_request(P.dumps(req(u_des=[False])), P.JSON, 3, 1)
    assert e.value.code == P.E_TYPE


def test_encodings():
    assert P.normalize_encoding(None) == P.JSON
    assert P.normalize_encoding("application/json") == P.JSON
    assert P.normalize_encoding("zenoh/bytes") == P.JSON
    assert P.normalize_encoding("application/msgpack") == P.MSGPACK
    with pytest.raises(P.ProtocolError) as ei:
        P.normalize_encoding("application/xml")
    assert ei.value.code == P.E_ENCODING


def test_error_payload_roundtrip():
    for enc in P.ENCODINGS:
        assert P.parse_error(P.error_payload(P.E_SEQ, "old", enc), enc) == (P.E_SEQ, "old")


def test_fail_safe_reply_has_reply_fields():
    r = P.fail_safe_reply(4, np.zeros(3), P.FALLBACK_WATCHDOG)
    assert set(r) == set(P.REPLY_FIELDS) and r["fallback"] == "watchdog" and r["intervening"]
    assert all(math.isfinite(e) for e in r["u"])


def test_config_errors_name_the_key(tmp_path):
    cases = {
        "[filtr]\nkind='x'\n": "filtr",
        "[filter]\nkindd='x'\n": "filter.kindd",
        "[agents]\ndeadline=-1\n": "agents.deadline",
        "[agents]\ndeadlines={deputy1='fast'}\n": "agents.deadlines.deputy1",
        "[zenoh]\nmode='router'\n": "zenoh.mode",
        "[zenoh]\nlisten=['127.0.0.1:7447']\n": "zenoh.listen[0]",
        "[service]\nname='a/b'\n": "service.name",
        "[scenario]\nfactory='nocolon'\n": "scenario.factory",
        "[fail_safe]\nkind='brake'\n": "fail_safe.kind",
    }
    for text, key in cases.items():
        f = tmp_path / "c.toml"
        f.write_text(text)
        with pytest.raises(C.ConfigError) as ei:
            C.load(str(f))
        assert ei.value.key == key, text


def test_config_full(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text(
        """
[service]
name = "svc2"
[scenario]
factory = "rta_service.service.demo:make_scenario"
options = { n_agents = 2 }
[filter]
kind = "demo"
[agents]
names = ["agent1"]
deadline = 0.2
deadlines = { agent1 = 0.1 }
[zenoh]
listen = ["tcp/127.0.0.1:9999"]
"""
    )
    cfg = C.load(str(f))
    assert cfg.name == "svc2" and cfg.scenario.endswith(":make_scenario") and cfg.scenario_options == {"n_agents": 2}
    assert cfg.deadline_for("agent1") == 0.1 and cfg.zenoh.listen == ["tcp/127.0.0.1:9999"]
    from rta_service.service.scenario import load_scenario

    sc = load_scenario(cfg.scenario, cfg.scenario_options)
    assert C.check_against_scenario(cfg, sc) == ["agent1"]
    cfg.agents = ["agent7"]
    with pytest.raises(C.ConfigError) as ei:
        C.check_against_scenario(cfg, sc)
    assert ei.value.key == "agents.names[0]"


def test_assembler_and_watchdog():
    slices = {"a": slice(0, 2), "b": slice(2, 4)}
    asm = StateAssembler(5, slices, slice(4, 5), ["a", "b"])
    asm.update("a", 0.0, np.array([1.0, 2.0]), np.array([9.0]), now=100.0)
    assert asm.full_state() is None and asm.missing() == ["b"]
    asm.update("b", 0.0, np.arange(5.0) * 10, None, now=100.0)  # full-length: own slice (and shared) taken
    np.testing.assert_array_equal(asm.full_state(), [1, 2, 20, 30, 40])
    assert asm.is_fresh("a", 0.5, now=100.4) and not asm.is_fresh("a", 0.5, now=100.6)
    seen = []
    wd = Watchdog(asm, {"a": 0.5, "b": 0.5}, 0.01, lambda ag, age: seen.append(ag))
    assert wd.check(now=101.0) == []  # nothing armed
    wd.arm("a")
    assert wd.check(now=100.2) == [] and wd.check(now=101.0) == ["a"] and seen == ["a"]


def test_assembler_tracks_every_part_and_per_part_deadlines():
    from rta_service.service import config as C

    slices = {"a": slice(0, 2), "b": slice(2, 4)}
    asm = StateAssembler(5, slices, slice(4, 5), ["a"])  # b is not served here, but a uses its part
    assert asm.parts() == ["a", "b", "shared"]
    asm.update("a", 0.0, np.array([1.0, 2.0]), np.array([9.0]), now=100.0)
    asm.update("b", 0.0, np.array([3.0, 4.0]), None, now=100.0)
    dl = {"a": 0.5, "b": 0.5, "shared": 2.0}
    assert asm.stale_parts(dl, now=100.4) == []
    asm.update("a", 1.0, np.array([1.0, 2.0]), None, now=101.0)  # own part fresh, no shared entries
    assert asm.stale_parts(dl, now=101.2) == ["b"]
    assert asm.stale_parts(dl, now=102.1) == ["a", "b", "shared"]
    asm.update("b", 1.0, np.arange(5.0), None, now=102.2)  # a full state refreshes b's part and shared
    assert asm.stale_parts(dl, now=102.3) == ["a"]  # only the parts that arrived
    cfg = C.from_dict({"agents": {"deadline": 0.3, "deadlines": {"agent1": 0.1}, "part_deadlines": {"agent2": 1.0, "shared": 2.0}}})
    assert [cfg.part_deadline(p) for p in ("agent1", "agent2", "agent3", "shared")] == [0.1, 1.0, 0.3, 2.0]
    with pytest.raises(C.ConfigError) as ei:
        C.from_dict({"agents": {"part_deadlines": {"agent2": 0}}})
    assert ei.value.key == "agents.part_deadlines.agent2"


def test_fail_safe_commands_are_clipped_to_the_filter_bounds():
    # a user scenario whose fail-safe asks for more thrust than the actuators have
    import numpy as np

    from rta_service.service.config import ServiceConfig
    from rta_service.service.host import ServiceHost
    from rta_service.zoo import get_scenario

    sc = get_scenario("docking-2d")
    sc.fail_safe = lambda agent, x: np.full(sc.control_dim, 5.0)
    host = ServiceHost(sc, ServiceConfig(scenario="docking-2d", warmup=False))  # no transport
    agent = sc.agents[0]
    u = host.fail_safe_u(agent, sc.initial_state())
    np.testing.assert_array_equal(u, np.ones(sc.control_dim))  # |u| ≤ 1 N
    sc.fail_safe = lambda agent, x: np.full(sc.control_dim, np.nan)  # broken: zero, still in bounds
    np.testing.assert_array_equal(host.fail_safe_u(agent, sc.initial_state()), np.zeros(sc.control_dim))


def test_internal_error_reply_uses_the_agents_backup_action():
    # the filter raises unexpectedly: the reply is the agent's backup action at x (docking's
    # stop controller), not the scenario's zero fail-safe, and within the bounds
    from rta_service.service.config import ServiceConfig
    from rta_service.service.host import ServiceHost
    from rta_service.zoo import cwh, get_scenario

    sc = get_scenario("docking-2d")
    host = ServiceHost(sc, ServiceConfig(scenario="docking-2d", warmup=False))
    agent = sc.agents[0]
    rt = host.agents[agent]

    def broken(*a, **k):
        raise RuntimeError("injected")

    rt.rta.filter = broken
    x = np.array([300.0, -200.0, 0.8, -0.5])
    ok, body, enc = host.handle_filter(agent, P.dumps(P.filter_request(0, 0.0, x, [0.3, 0.3], 1.0)), P.JSON)
    reply = P.loads(body, enc)
    assert ok and reply["fallback"] == P.FALLBACK_INTERNAL and reply["status"] == P.STATUS_FAIL_SAFE
    A, _ = cwh.cwh_matrices(2)
    k_stop = float(cwh.lqr_gain(np.zeros((1, 1)), np.ones((1, 1)), np.eye(1), 100 * np.eye(1))[0, 0])
    expect = np.clip(cwh.MASS * (-A[2:, :2] @ x[:2] - A[2:, 2:] @ x[2:] - k_stop * x[2:]), -1.0, 1.0)
    assert np.max(np.abs(expect)) > 0.1  # distinguishable from the zero fail-safe
    np.testing.assert_allclose(reply["u"], expect, rtol=1e-12, atol=1e-12)
    # a backup that cannot be computed (non-finite, or raising): the scenario fail-safe, in bounds
    from rta_service.filters.records import MODE_BACKUP

    rt.rta.fallback_action = lambda *a, **k: (np.full(2, np.nan), None, MODE_BACKUP)
    ok, body, enc = host.handle_filter(agent, P.dumps(P.filter_request(1, 1.0, x, [0.3, 0.3], 1.0)), P.JSON)
    reply = P.loads(body, enc)
    assert ok and reply["fallback"] == P.FALLBACK_INTERNAL
    np.testing.assert_array_equal(reply["u"], np.zeros(2))
    rt.rta.fallback_action = broken
    ok, body, enc = host.handle_filter(agent, P.dumps(P.filter_request(2, 2.0, x, [0.3, 0.3], 1.0)), P.JSON)
    reply = P.loads(body, enc)
    assert ok and reply["fallback"] == P.FALLBACK_INTERNAL
    np.testing.assert_array_equal(reply["u"], np.zeros(2))


def test_cosim_client_side_fail_safe_is_clipped_to_the_bounds():
    # every request fails: the loop applies the scenario's fail-safe, clipped to |u| <= 1
    from rta_service.service.client import RTATimeout
    from rta_service.cosim.runner import run_service
    from rta_service.zoo import get_scenario

    sc = get_scenario("docking-2d")
    sc.fail_safe = lambda agent, x: np.array([5.0, np.nan]) if x[0] > 0 else np.array([-7.0, 0.2])

    class Client:
        def reset(self, agent):
            pass

        def filter(self, *a, **k):
            raise RTATimeout("no answer")

    class Plant:
        def reset(self):
            self.x = sc.initial_state()
            return self.x.copy()

        def step(self, u_all, dt):
            self.x = sc.plant_step(self.x, u_all, dt)
            return self.x.copy()

    res = run_service(sc, Client(), Plant(), steps=3, max_consecutive_errors=100)
    us = np.asarray(res.us)
    assert us.shape[-1] == 2 and np.all(np.isfinite(us)) and np.all(np.abs(us) <= 1.0), us
    np.testing.assert_array_equal(us.reshape(-1, 2)[0], [1.0, 0.0])  # 5 clipped to 1; NaN: zero


def test_scenario_filter_cache_is_not_reused_for_a_freed_options_object():
    # make_filter shares a construction per options; the key must not outlive the object it names
    import gc

    from rta_service.zoo import get_scenario

    sc = get_scenario("integrator-1d")
    for i in range(12):  # a freed list's id is reused within a few rounds
        fs = [0.01 * (i + 1)]  # a fresh list each time, freed after the call (its id may be reused)
        f = sc.make_filter("agent", "explicit_asif", fail_safe=fs)
        assert float(np.asarray(f.fail_safe)[0]) == pytest.approx(0.01 * (i + 1)), i
        del fs, f
        gc.collect()


# ---------------------------------------------------------------- keys
def test_every_key_is_built_and_parsed_in_keyexpr():
    from rta_service.service.keyexpr import ANY_AGENT, ServiceKeys, agent_of, reset_agents

    k = ServiceKeys("svc")
    assert k.prefix == "rta/svc" and k.status == "rta/svc/status" and k.alive == "rta/svc/alive"
    assert k.reset == "rta/svc/reset" and k.agent_reset("a1") == "rta/svc/a1/reset"
    assert [f("a1") for f in (k.filter, k.state, k.desired, k.safe, k.error)] == [
        "rta/svc/a1/filter", "rta/svc/a1/state", "rta/svc/a1/desired", "rta/svc/a1/safe", "rta/svc/a1/error"]
    assert k.filter(ANY_AGENT) == "rta/svc/*/filter"
    assert agent_of(k.desired("a1")) == "a1" and agent_of(k.filter(ANY_AGENT)) == "*"
    assert reset_agents(k.agent_reset("a1")) == ["a1"] and reset_agents(k.reset) is None


# ---------------------------------------------------------------- the host, driven without any transport
class RecordingOutlet:
    """A transport's outlet that keeps what the host publishes on its own."""

    def __init__(self):
        self.safe, self.errors = [], []

    def publish_safe(self, agent, body, encoding):
        self.safe.append((agent, P.loads(body, encoding)))
        return True

    def publish_error(self, agent, body):
        self.errors.append((agent, P.parse_error(body)))

    def instance_id(self):
        return "test-instance"

    def replica(self):
        return None


def demo_host(**cfg):
    from rta_service.service.config import ServiceConfig
    from rta_service.service.demo import make_scenario
    from rta_service.service.host import ServiceHost

    sc = make_scenario()
    return sc, ServiceHost(sc, ServiceConfig(scenario="demo", filter_kind="demo", warmup=False, **cfg))


def test_host_module_imports_no_transport():
    import subprocess
    import sys

    code = ("import sys, rta_service.service.host, rta_service.service.keyexpr; "
            "assert not [m for m in sys.modules if 'zenoh' in m], 'zenoh imported'")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={**__import__("os").environ, "JAX_PLATFORMS": "cpu"})
    assert r.returncode == 0, r.stderr


def test_host_decides_a_filter_request():
    sc, host = demo_host()
    x = sc.initial_state()
    x[0] = 9.9  # 0.1 from the wall: ux <= alpha*h = 0.2
    for enc in P.ENCODINGS:
        host.reset()
        body = P.encode_filter_request(0, 0.0, x, [1.0, 0.0], sc.dt, enc)
        ok, out, got_enc = host.handle_filter("agent1", body, enc)
        reply = P.loads(out, got_enc)
        assert ok and got_enc == enc and set(reply) == set(P.REPLY_FIELDS)
        assert reply["intervening"] and reply["u"][0] == pytest.approx(0.2) and reply["status"] == "ok"
        # an identical retry is answered again (the same reply), not filtered twice
        again = P.loads(host.handle_filter("agent1", body, enc)[1], enc)
        assert again == reply
    assert host.agents["agent1"].requests == len(P.ENCODINGS)
    ok, out, _ = host.handle_filter("agent1", P.encode_filter_request(0, 1.0, x, [0.0, 0.0], sc.dt), None)
    assert not ok and P.parse_error(out)[0] == P.E_SEQ
    ok, out, _ = host.handle_filter("agent1", P.encode_filter_request(1, -1.0, x, [0.0, 0.0], sc.dt), None)
    assert not ok and P.parse_error(out)[0] == P.E_TIME


def test_host_answers_malformed_requests_and_unknown_agents_with_error_codes():
    sc, host = demo_host()
    cases = [("agent1", b"{nope", None, P.E_DECODE), ("agent1", b"[1]", None, P.E_NOT_OBJECT),
             ("agent1", P.dumps(P.filter_request(0, 0.0, sc.initial_state()[:3], [0.0, 0.0], sc.dt)), None, P.E_LENGTH),
             ("agent1", b"{}", "application/xml", P.E_ENCODING),
             ("deputy9", P.dumps(P.filter_request(0, 0.0, sc.initial_state(), [0.0, 0.0], sc.dt)), None, P.E_UNKNOWN_AGENT)]
    for agent, body, enc, code in cases:
        ok, out, out_enc = host.handle_filter(agent, body, enc)
        assert not ok and P.parse_error(out, out_enc)[0] == code, (agent, body, code)
    st = host.status()  # an unreadable encoding is refused before the agent is looked up: a service error
    assert st["counters"]["agent1"]["errors"] == 3 and st["counters"]["agent1"]["error_codes"] == {
        P.E_DECODE: 1, P.E_NOT_OBJECT: 1, P.E_LENGTH: 1}
    assert st["service_errors"] == {P.E_ENCODING: 1, P.E_UNKNOWN_AGENT: 1}
    assert st["instance"]["zid"] is None  # no transport attached
    # the reset and status replies a transport sends back
    ok, out = host.handle_reset(["deputy9"], b'{"v": 1}')
    assert not ok and P.parse_error(out)[0] == P.E_UNKNOWN_AGENT
    ok, out = host.handle_reset(None, b'{"v": 1}')
    assert ok and P.loads(out)["reset"] == ["agent1", "agent2", "agent3"]
    ok, out = host.handle_status()
    assert ok and P.loads(out)["service_errors"] == {P.E_ENCODING: 1, P.E_UNKNOWN_AGENT: 2}


def test_host_streams_a_stale_part_to_the_fail_safe():
    import time

    sc, host = demo_host(deadline=30.0, part_deadlines={"agent2": 0.05})
    outlet = RecordingOutlet()
    host.attach(outlet)
    x = sc.initial_state()
    x[0] = 9.9

    def state(agent, t, shared=False):
        msg = {"v": 1, "t": t, "x": x[sc.agent_slices[agent]].tolist()}
        if shared:
            msg["shared"] = x[sc.shared_slice].tolist()
        return host.handle_state(agent, P.dumps(msg), None)

    def desired(seq, t):
        return host.handle_desired("agent1", P.dumps({"v": 1, "seq": seq, "t": t, "u_des": [1.0, 0.5], "dt": sc.dt}), None)

    assert state("agent1", 0.0, shared=True) is None
    r = desired(1, 0.0)  # agent2's and agent3's parts never arrived
    assert r["status"] == P.STATUS_FAIL_SAFE and r["fallback"] == P.FALLBACK_NO_STATE
    assert state("agent2", 0.0) is None and state("agent3", 0.0) is None
    r = desired(2, 0.0)
    assert r["status"] == "ok" and r["u"][0] == pytest.approx(0.2)
    time.sleep(0.1)  # agent2's part ages past its 0.05 s
    assert state("agent1", 0.1) is None
    r = desired(3, 0.1)
    assert r["fallback"] == P.FALLBACK_STALE and r["stale"] == ["agent2"] and r["u"] == [0.0, 0.0] and r["intervening"]
    assert [a for a, _ in outlet.safe] == ["agent1"] * 3 and [m["seq"] for _, m in outlet.safe] == [1, 2, 3]
    # a rejected stream message goes out as an error message, not a safe command
    assert state("agent1", -5.0) == P.E_TIME and desired(4, 0.2)["fallback"] == P.FALLBACK_STALE  # agent2 still stale
    assert host.handle_desired("agent1", b"{}", None) is None
    assert [code for _, (code, _) in outlet.errors] == [P.E_TIME, P.E_MISSING]  # b"{}" has no "v"
    # the watchdog (one pass, without its thread): every armed agent's own part is past its 30 s
    assert host.watchdog.check(now=time.monotonic() + 60.0) == ["agent1", "agent2", "agent3"]
    wd = {a: m for a, m in outlet.safe[-3:]}
    assert all(m["fallback"] == P.FALLBACK_WATCHDOG for m in wd.values())
    assert wd["agent1"]["seq"] == 4 and wd["agent2"]["seq"] == -1  # the last desired seq (none: -1)
    c = host.status()["counters"]["agent1"]
    assert c["stale_state"] == 2 and c["watchdog"] == 1 and c["safe_published"] == 5
    assert host.status()["instance"]["zid"] == "test-instance"


def test_a_transport_that_fails_to_open_closes_its_session(monkeypatch):
    """A failure after the session opened (here: the host's start) undoes the declarations and closes it."""
    from rta_service.service.keyexpr import ServiceKeys
    from rta_service.service.zenoh_transport import ZenohTransport

    sc, host = demo_host()
    opened = []

    def fail():
        opened.append(transport.session)
        raise RuntimeError("the host could not start")

    monkeypatch.setattr(host, "start", fail)
    from rta_service.cosim.service import free_port
    from rta_service.service.config import ZenohSettings

    transport = ZenohTransport(host, ServiceKeys("openfail"), ZenohSettings(listen=[f"tcp/127.0.0.1:{free_port()}"]))
    with pytest.raises(RuntimeError, match="could not start"):
        transport.open()
    assert len(opened) == 1 and opened[0].is_closed()
