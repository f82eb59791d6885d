"""``rta-service serve --filter pkg.mod:make``: a user's own filters served as they are (filter_source.py).

One real service process per module (the README's cart, served twice as a mapping), asked over Zenoh
on a free loopback port; the bad factories through the real command line (one of them as its own
process, for the exit status), each refused with exit 2 and a message naming the factory and what
it returned.
"""

from __future__ import annotations

import sys
import textwrap

import numpy as np
import pytest

from rta_service import cli
from rta_service.service.client import RTAClient
from rta_service.service.filter_source import FilterFactoryError, ServedFilters, load_filter_factory
from service_procs import Proc, ep, free_port, with_path

FACTORIES = textwrap.dedent('''
    import jax.numpy as jnp
    import rta_service as rta

    def cart_system(n=2):
        f = (lambda x, p: jnp.array([x[1], 0.0])) if n == 2 else (lambda x, p: jnp.array([x[1], 0.0, 0.0]))
        g = (lambda x, p: jnp.array([[0.0], [1.0]])) if n == 2 else (lambda x, p: jnp.array([[0.0], [1.0], [0.0]]))
        return rta.ControlAffineSystem(f=f, g=g, u_min=-1.0, u_max=1.0)

    def cart(n=2, wall_at=10.0):
        wall = rta.Constraint("wall", lambda x, p: jnp.sqrt(2 * 0.8 * jnp.maximum(p["w"] - 0.05 - x[0], 0.0)) - x[1],
                              phi=lambda x, p: p["w"] - x[0], alpha=(1.0, 0.0))
        brake = rta.BackupController.stateless(lambda x, p: jnp.array([-1.0]))
        return rta.ExplicitASIF(cart_system(n), [wall], backup=brake, params={"w": jnp.float64(wall_at)})

    def make():
        return cart()

    def pair():                       # one filter object for two agents: each gets its own copy
        f = cart()
        return {"left": f, "right": (f, {"w": jnp.float64(20.0)})}

    not_callable = 42

    def raises():
        raise RuntimeError("no licence for the plant model")

    def returns_list():
        return [cart()]

    def wrong_sizes():
        return {"small": cart(2), "big": cart(3)}

    def empty():
        return {}

    def returns_none():
        cart()                        # built, but not returned

    def not_a_filter():
        return {"a": "explicit_asif"}
''')


@pytest.fixture(scope="module")
def factories(tmp_path_factory):
    d = tmp_path_factory.mktemp("factories")
    (d / "rta_h_factories.py").write_text(FACTORIES)
    sys.path.insert(0, str(d))
    yield d
    sys.path.remove(str(d))
    sys.modules.pop("rta_h_factories", None)


@pytest.fixture(scope="module")
def served(factories, tmp_path_factory):
    port = free_port()
    proc = Proc(["serve", "--filter", "rta_h_factories:pair", "--listen", ep(port), "--service-name", "own"],
                tmp_path_factory.mktemp("logs"), env=with_path(factories))
    try:
        proc.wait_line("READY")
        with RTAClient(connect=[ep(port)], service="own", timeout=5.0) as client:
            client.wait_ready(20)
            yield client
    finally:
        proc.stop()


def _expected(wall_at, x, u_des, dt):
    """The same filter's decision in this process (the factory's own filter, nothing hard-coded)."""
    import rta_h_factories as F

    return F.cart(wall_at=wall_at).filter(np.asarray(x, float), np.asarray(u_des, float), dt)


def test_a_served_filter_answers_with_the_filters_own_safe_command(served):
    x, u_des, dt = [9.0, 1.1], [1.0], 0.05
    want = _expected(10.0, x, u_des, dt)
    got = served.filter("left", x, u_des, dt=dt, t=0.0)
    assert want.intervening and want.status == "ok"
    np.testing.assert_allclose(got.u, want.u, rtol=0, atol=1e-9)
    assert -1.0 <= got.u[0] < 0.0  # it brakes: the desired +1 would cross the wall's safe set
    assert got.intervening and got.status == "ok" and got.fallback is None
    assert got.values["wall"] == pytest.approx(want.values["wall"], abs=1e-9)


def test_per_agent_parameters_and_state(served):
    """The right cart's wall is at 20 (its (filter, params) pair): the same command passes there."""
    x, u_des, dt = [9.0, 1.1], [1.0], 0.05
    want = _expected(20.0, x, u_des, dt)
    got = served.filter("right", x, u_des, dt=dt, t=0.0)
    assert not want.intervening
    np.testing.assert_allclose(got.u, want.u, rtol=0, atol=1e-9)
    assert not got.intervening and got.u[0] == pytest.approx(1.0)


def test_status_states_what_the_filters_say(served):
    st = served.status()
    assert st["agents"] == ["left", "right"]
    assert st["filter_kind"] == "factory" and st["scenario"] == "filter:rta_h_factories:pair"
    assert (st["state_dim"], st["control_dim"]) == (2, 1)
    left = st["layout"]["agents"]["left"]
    assert left["control_lower"] == [-1.0] and left["control_upper"] == [1.0]
    assert left["constraints"] == ["wall"] and left["slice"] == [0, 1]


def test_the_fail_safe_is_the_filters_backup_not_zero(served):
    """A desired command with no state yet: the service's no_state fail-safe is the cart's own brake."""
    import threading

    got, done = [], threading.Event()
    served.subscribe_safe("left", lambda r: (got.append(r), done.set()))
    import time

    time.sleep(0.3)  # the subscriber's declaration reaches the service
    served.publish_desired("left", [1.0], dt=0.05, t=0.0, seq=100)
    assert done.wait(10), "no safe message"
    r = got[0]
    assert r.fallback == "no_state" and r.status == "fail_safe" and r.intervening
    assert list(r.u) == [-1.0]


BAD = [
    ("rta_h_factories:not_callable", ["'not_callable' is not callable", "int 42"]),
    ("rta_h_factories:raises", ["raised RuntimeError: no licence for the plant model", "rta_h_factories.py:"]),
    ("rta_h_factories:returns_list", ["returned list [", "expected a filter, a mapping"]),
    ("rta_h_factories:wrong_sizes", ["disagree on the state and control sizes", "small: state 2, control 1",
                                     "big: state 3, control 1"]),
    ("rta_h_factories:empty", ["returned an empty mapping"]),
    ("rta_h_factories:returns_none", ["returned NoneType None", "expected a filter"]),
    ("rta_h_factories:not_a_filter", ["agent 'a' maps to str 'explicit_asif', not a filter"]),
    ("rta_h_factories:nowhere", ["module 'rta_h_factories' has no 'nowhere'"]),
    ("no_such_module_h:make", ["cannot import 'no_such_module_h'"]),
    ("no_colon", ["must be 'package.module:function'"]),
]


@pytest.mark.parametrize("spec,words", BAD, ids=[b[0].split(":")[-1] for b in BAD])
def test_a_bad_factory_is_refused_at_start_up_naming_it(factories, capsys, spec, words):
    rc = cli.main(["serve", "--filter", spec, "--no-warmup", "--listen", ep(free_port())])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert f"{spec!r}" in err or "no_colon" in err
    assert "config error at " + ("'--filter'" if spec == "no_colon" else "'filter.factory'") in err
    for w in words:
        assert w in err, err


def test_a_bad_factory_exits_2_as_a_process(factories, tmp_path):
    proc = Proc(["serve", "--filter", "rta_h_factories:raises", "--listen", ep(free_port())], tmp_path,
                env=with_path(factories))
    assert proc.p.wait(60) == 2
    proc.stop()
    assert "filter factory 'rta_h_factories:raises' raised RuntimeError: no licence" in proc.stderr()
    assert not any(line.startswith("READY") for line in proc.lines)


@pytest.mark.parametrize("argv,words", [
    (["--filter", "rta_h_factories:make", "--scenario", "integrator"], "either --scenario or --filter"),
    (["--filter", "rta_h_factories:make", "--filter-kind", "implicit_asif"], "give no --filter-kind"),
])
def test_a_factory_with_a_scenario_or_kind_is_refused(factories, capsys, argv, words):
    assert cli.main(["serve", *argv, "--no-warmup"]) == 2
    assert words in capsys.readouterr().err


def test_toml_factory_is_the_flags_equivalent(factories, tmp_path):
    from rta_service.service import config as C
    from rta_service.service.scenario import load_scenario

    path = tmp_path / "svc.toml"
    path.write_text('[filter]\nfactory = "rta_h_factories:cart"\noptions = { wall_at = 20.0 }\n')
    cfg = C.load(str(path))
    assert (cfg.scenario, cfg.filter_kind, cfg.scenario_options) == ("filter:rta_h_factories:cart", "factory",
                                                                     {"wall_at": 20.0})
    sc = load_scenario(cfg.scenario, cfg.scenario_options)
    assert sc.agents == ["agent"] and float(sc.make_filter("agent").params["w"]) == 20.0
    with pytest.raises(C.ConfigError, match="give no \\[scenario\\]"):
        C.from_dict({"filter": {"factory": "a.b:c"}, "scenario": {"name": "integrator"}})
    with pytest.raises(C.ConfigError, match="filter.factory"):
        C.from_dict({"filter": {"factory": "a.b:c", "kind": "explicit_asif"}})


def test_served_filters_describe_parts_and_are_checked(factories):
    import rta_h_factories as F

    sc = load_filter_factory("rta_h_factories:make")
    assert sc.agent_slices == {"agent": slice(0, 2)} and sc.dt == 0.1
    np.testing.assert_array_equal(sc.initial_state(), [0.0, 0.0])
    f = F.cart()
    from rta_service.service.filter_source import FilterScenario

    good = FilterScenario("t:m", ServedFilters({"a": f, "b": f}, agent_slices={"a": slice(0, 1), "b": slice(1, 2)},
                                               x0=[1.0, 0.0], dt=0.05))
    assert good.make_filter("a") is not good.make_filter("b")  # one object for two agents: copied
    assert good.initial_state().tolist() == [1.0, 0.0] and good.dt == 0.05
    for bad, words in [(ServedFilters(f, agent_slices={"x": slice(0, 2)}), "agent_slices must name exactly"),
                       (ServedFilters(f, x0=[0.0, float("nan")]), "x0 must be 2 finite numbers"),
                       (ServedFilters(f, dt=0.0), "dt must be a positive number"),
                       (ServedFilters(f, shared=slice(0, 5)), "outside the state")]:
        with pytest.raises(FilterFactoryError, match=words):
            FilterScenario("t:m", bad)
    with pytest.raises(ValueError, match="not kind 'implicit_asif'"):
        good.make_filter("a", kind="implicit_asif")


def test_the_fail_safe_falls_back_to_the_filters_vector_and_is_clipped(factories):
    """A non-finite state cannot give a backup action: the filter's own fail-safe vector, clipped, stands in."""
    import rta_h_factories as F
    import rta_service as rta
    from rta_service.service.filter_source import FilterScenario

    slow = rta.ExplicitASIF(F.cart_system(), [rta.Constraint("slow", lambda x, p: 0.5 - x[1])], fail_safe=[5.0])
    sc = FilterScenario("t:m", slow)
    assert sc.fail_safe("agent", np.array([np.nan, 0.0])).tolist() == [1.0]  # 5 clipped to u_max
    assert sc.fail_safe("agent", np.array([0.0, 0.0])).tolist() == [1.0]  # no backup: the vector, clipped
    cart = FilterScenario("t:m", F.cart())
    assert cart.fail_safe("agent", np.array([np.nan, 0.0])).tolist() == [0.0]  # the cart's default fail-safe
    assert cart.fail_safe("agent", np.array([0.0, 0.0])).tolist() == [-1.0]  # its brake


def test_an_audited_factory_service_replays_bit_identically(factories, tmp_path, capsys):
    """The audit header names the factory (scenario 'filter:...'), so replay rebuilds the same filters."""
    from rta_service.service import config as C
    from rta_service.service import protocol as P
    from rta_service.service.host import ServiceHost
    from rta_service.service.replay import ReplayOptions
    from rta_service.service.replay import main as replay_main
    from rta_service.service.scenario import load_scenario

    log = tmp_path / "audit.log"
    cfg = C.from_dict({"filter": {"factory": "rta_h_factories:pair"}, "audit": {"path": str(log)},
                       "service": {"warmup": False}})
    host = ServiceHost(load_scenario(cfg.scenario, cfg.scenario_options), cfg)
    host.start()
    for i in range(4):
        for agent in ("left", "right"):
            ok, _, _ = host.handle_filter(agent, P.encode_filter_request(i, float(i), [9.0, 1.1 - 0.2 * i], [1.0], 0.05),
                                          P.JSON)
            assert ok
    host.stop()
    assert replay_main(ReplayOptions([str(log)], True)) == 0
    import json

    report = json.loads(capsys.readouterr().out)
    assert report["compared"] == 8 and report["identical"] == 8 and report["runs"][0]["filter_kind"] == "factory"


def test_a_team_filter_serves_one_agent_per_member_with_its_parameters(factories):
    import jax.numpy as jnp

    import rta_h_factories as F
    import rta_service as rta
    from rta_service.service.filter_source import FilterScenario

    team = rta.TeamFilter(F.cart(), [{"w": jnp.float64(10.0)}, {"w": jnp.float64(20.0)}], ["near", "far"])
    sc = FilterScenario("t:team", team)
    assert sc.agents == ["near", "far"]
    x, u = np.array([9.0, 1.1]), np.array([1.0])
    near, far = sc.make_filter("near").filter(x, u, 0.05), sc.make_filter("far").filter(x, u, 0.05)
    assert near.intervening and not far.intervening
    np.testing.assert_allclose(near.u, _expected(10.0, x, u, 0.05).u, rtol=0, atol=1e-12)


def test_the_command_line_overrides_the_files_scenario_or_factory(tmp_path):
    from rta_service.service.cli import build_config

    parser = cli.build_parser()
    factory_toml = tmp_path / "factory.toml"
    factory_toml.write_text('[filter]\nfactory = "a.b:make"\noptions = { k = 1 }\n')
    cfg = build_config(parser.parse_args(["serve", "--config", str(factory_toml), "--scenario", "integrator"]))
    assert (cfg.scenario, cfg.filter_kind, cfg.scenario_options) == ("integrator", "explicit_asif", {})
    cfg = build_config(parser.parse_args(["serve", "--config", str(factory_toml), "--filter", "c.d:other"]))
    assert (cfg.scenario, cfg.filter_kind, cfg.scenario_options) == ("filter:c.d:other", "factory", {"k": 1})
    scenario_toml = tmp_path / "scenario.toml"
    scenario_toml.write_text('[scenario]\nname = "inspection"\noptions = { n_deputies = 3 }\n[filter]\nkind = "implicit_asif"\n')
    cfg = build_config(parser.parse_args(["serve", "--config", str(scenario_toml), "--filter", "c.d:make"]))
    assert (cfg.scenario, cfg.filter_kind, cfg.scenario_options) == ("filter:c.d:make", "factory", {})
    with pytest.raises(Exception, match="give no --filter-kind"):
        build_config(parser.parse_args(["serve", "--config", str(factory_toml), "--filter-kind", "implicit_asif"]))


def test_a_factorys_agents_are_one_construction_for_team_requests(factories):
    """The mapping's copies share one compiled filter, so a team request decides them with one vmapped
    program (team_requests.py groups agents by construction); the answers are each agent's own."""
    import time

    from rta_service.service import protocol as P
    from rta_service.service.config import ServiceConfig
    from rta_service.service.host import ServiceHost

    sc = load_filter_factory("rta_h_factories:pair")
    host = ServiceHost(sc, ServiceConfig(scenario=sc.name, filter_kind="factory", warmup=False))
    end, seq, reply = time.monotonic() + 60, 0, None
    while time.monotonic() < end:  # the team program compiles on a thread at its first use
        body = P.dumps({"v": 1, "seq": seq, "t": float(seq), "dt": 0.05, "x": [9.0, 1.1],
                        "agents": {"left": {"u_des": [1.0]}, "right": {"u_des": [1.0]}}})
        ok, out, _ = host.handle_team_filter(body, P.JSON)
        assert ok, out
        reply = P.loads(out)
        if reply["vmapped"] == 2:
            break
        seq += 1
        time.sleep(0.1)
    assert reply["vmapped"] == 2
    left, right = reply["agents"]["left"], reply["agents"]["right"]
    np.testing.assert_allclose(left["u"], _expected(10.0, [9.0, 1.1], [1.0], 0.05).u, rtol=0, atol=1e-12)
    assert left["intervening"] and not right["intervening"] and right["u"] == [1.0]
