"""The zoo's scenario contract (the service relies on it) and its models."""

import numpy as np
import pytest

import rta_service as rta
from rta_service.service.scenario import check_scenario
from rta_service.zoo import get_scenario
from rta_service.zoo import cwh


@pytest.mark.parametrize("name", ["inspection", "docking-2d", "docking-3d", "integrator"])
def test_contract(name):
    sc = get_scenario(name)
    check_scenario(sc)
    x = sc.initial_state()
    assert x.shape == (sc.state_dim,)
    assert sc.agents and set(sc.agent_slices) == set(sc.agents)
    for a in sc.agents:
        u = sc.primary(a, x, 0.0)
        assert u.shape == (sc.control_dim,)
        assert np.all(sc.fail_safe(a, x) == 0)
    x1 = sc.plant_step(x, {a: np.zeros(sc.control_dim) for a in sc.agents}, sc.dt)
    assert x1.shape == x.shape
    f = sc.make_filter(sc.agents[0], "explicit_asif")
    r = f.filter(x, sc.primary(sc.agents[0], x, 0.0), sc.dt)
    assert r.u.shape == (sc.control_dim,) and r.status == "ok"


BUILTIN_KINDS = ("explicit_asif", "explicit_simplex", "implicit_asif", "implicit_simplex")


def test_registry_names():
    assert {"inspection", "docking-2d", "docking-3d", "integrator"} <= set(rta.scenario_names())
    assert rta.filter_kinds()[:4] == BUILTIN_KINDS
    with pytest.raises(KeyError, match="unknown scenario 'nope'.*inspection"):
        get_scenario("nope")


def test_inspection_layout():
    sc = get_scenario("inspection")
    assert sc.state_dim == 31 and sc.agents == [f"deputy{i}" for i in range(1, 6)]
    assert sc.shared_slice == slice(30, 31)
    f = sc.make_filter("deputy3")
    assert len(f.constraint_names) == 10
    x = sc.initial_state()
    assert x[30] == pytest.approx(1.36751792)
    # θ_sun drifts at −n, exactly
    x1 = sc.plant_step(x, {a: np.zeros(3) for a in sc.agents}, 1.0)
    assert x1[30] == pytest.approx(x[30] - cwh.MEAN_MOTION, abs=1e-15)
    # deputy 3's filter sees its own block first: its chief distance φ is ‖p3‖ − 10
    r = f.filter(x, np.zeros(3), 1.0)
    assert r.phi["chief_collision"] == pytest.approx(np.linalg.norm(x[12:15]) - 10)
    assert r.phi["deputy_collision_1"] == pytest.approx(np.linalg.norm(x[12:15] - x[18:21]) - 10)
    with pytest.raises(ValueError):
        sc.make_filter("deputy1", "implicit_asif")


def test_inspection_constants_and_plant_exact():
    assert cwh.A_MAX == pytest.approx(0.0760611, abs=1e-7)
    A, B = cwh.cwh_matrices(3)
    sc = get_scenario("inspection", deputies=2)
    x = sc.initial_state()
    x[3:6] = [0.1, -0.2, 0.05]
    u = np.array([0.3, -0.5, 1.0])
    x1 = sc.plant_step(x, {"deputy1": u, "deputy2": np.zeros(3)}, 1.0)
    # against a fine RK4 of the continuous model
    z, h = x[:6].copy(), 1e-3
    for _ in range(1000):
        k1 = A @ z + B @ u; k2 = A @ (z + h / 2 * k1) + B @ u
        k3 = A @ (z + h / 2 * k2) + B @ u; k4 = A @ (z + h * k3) + B @ u
        z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(x1[:6], z, rtol=1e-12, atol=1e-9)


def test_hocbf_variant_declares_relative_degree_two():
    sc = get_scenario("inspection", hocbf=True)
    f = sc.make_filter("deputy1")
    c = f.constraints[0]
    assert c.name == "chief_collision" and c.relative_degree == 2


@pytest.mark.parametrize("name", ["docking-2d", "docking-3d", "integrator"])
def test_all_kinds_build(name):
    sc = get_scenario(name)
    x = sc.initial_state()
    for kind in BUILTIN_KINDS:
        f = sc.make_filter(sc.agents[0], kind)
        assert isinstance(f, rta.RTAFilter)
        r = f.filter(x, sc.primary(sc.agents[0], x, 0.0), sc.dt)
        assert r.status == "ok"


def test_deputy_rows_share_responsibility():
    """Deputy i's and deputy j's rows for the same pair sum to ḣ + α(h) ≥ 0 (h symmetric)."""
    import jax
    import jax.numpy as jnp

    sc = get_scenario("inspection", deputies=2)
    rng = np.random.default_rng(1)
    x = sc.initial_state()
    x[:3], x[6:9] = [100.0, 0, 0], [130.0, 5.0, -3.0]
    x[3:6], x[9:12] = rng.uniform(-0.3, 0.3, 3), rng.uniform(-0.3, 0.3, 3)
    fi, fj = sc.make_filter("deputy1"), sc.make_filter("deputy2")
    ci = [c for c in fi.constraints if c.name == "deputy_collision_1"][0]
    cj = [c for c in fj.constraints if c.name == "deputy_collision_1"][0]
    pi, pj = sc.agent_params
    from rta_service.zoo.cwh import deputy_first

    # each filter sees the full state reordered with its own deputy first
    zi, zj = deputy_first(jnp.asarray(x), pi), deputy_first(jnp.asarray(x), pj)
    ai, bi = ci.barrier_row(fi.system, zi, pi)
    aj, bj = cj.barrier_row(fj.system, zj, pj)
    h = float(ci.value(zi, pi))
    assert h == pytest.approx(float(cj.value(zj, pj)), rel=1e-12)
    ui, uj = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
    u = np.concatenate([ui, uj])
    hdot = float(jax.grad(lambda z: ci.value(deputy_first(z, pi), pi))(jnp.asarray(x)) @ (sc.A @ x + sc.B @ u + sc.c))
    lhs = float(ai @ ui - bi + aj @ uj - bj)
    assert lhs == pytest.approx(hdot + 0.01 * h + 0.001 * h**3, rel=1e-9, abs=1e-12)


def test_agent_filters_share_compiled_code_but_not_state():
    sc = get_scenario("inspection")
    f1, f2 = sc.make_filter("deputy1"), sc.make_filter("deputy2")
    x = sc.initial_state()
    r1 = f1.filter(x, sc.primary("deputy1", x, 0.0), 1.0)
    r2 = f2.filter(x, sc.primary("deputy2", x, 0.0), 1.0)
    # one compilation for both agents: the step (for every dt: it is an input) and the deferred backup program
    assert f1._compiled is f2._compiled and sorted(f1._compiled) == ["fallback", "step"]
    assert r1.values["chief_collision"] != r2.values["chief_collision"]  # each sees its own deputy
    assert f1.params is not f2.params and f1._flat is not f2._flat
