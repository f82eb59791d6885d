"""``dt`` is a run-time argument of the object form: a jittering control period compiles once.

A client whose measured period jitters (1.0001, 0.9999, ...) must not pay a
compilation per request, nor grow a cache per value. Each filter below is
called with 20 different periods; after the first call nothing compiles, and
every decision equals the functional ``step`` compiled for that one ``dt``
(the semantics of a filter compiled per period).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax._src import dispatch

import rta_service as rta
from conftest import WALL, braking_h, double_integrator

DT = 0.05
# 18 jittered periods around DT and two far from it: the period must really be an input
DTS = [DT * (1.0 + 2e-4 * s) for s in np.linspace(-1.0, 1.0, 18)] + [0.8 * DT, 1.3 * DT]
BRAKE = rta.BackupController.stateless(lambda x, p: jnp.array([-1.0]), name="brake")


class CompileCounter:
    """Counts the programs compiled while active: XLA backend compilations, and the compilations the
    session's compilation cache (tests/conftest.py) answered instead."""

    def __init__(self):
        self.count = 0
        self.active = False
        jax.monitoring.register_event_duration_secs_listener(self._on_event)
        jax.monitoring.register_event_listener(self._on_cache_event)

    def _on_event(self, event, duration, **kw):
        if self.active and event == dispatch.BACKEND_COMPILE_EVENT:
            self.count += 1

    def _on_cache_event(self, event, **kw):
        if self.active and event == "/jax/compilation_cache/cache_hits":
            self.count += 1

    def __enter__(self):
        self.count, self.active = 0, True
        return self

    def __exit__(self, *exc):
        self.active = False


COUNTER = CompileCounter()


def linear_di():
    """The double integrator as an exact ZOH LinearSystem (its propagator discretises for each dt)."""
    return rta.LinearSystem(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), u_min=-1.0, u_max=1.0)


def wall():
    return rta.Constraint("wall", lambda x, p: WALL - x[0], alpha=(20.0, 0.0))


def stopped():
    return rta.Constraint("stopped", lambda x, p: -x[1], alpha=20.0)


def explicit_asif(sys_fn=double_integrator):
    return rta.ExplicitASIF(sys_fn(), [rta.Constraint("wall", braking_h, alpha=5.0)], backup=BRAKE)


def explicit_simplex(sys_fn=double_integrator):
    return rta.ExplicitSimplex(sys_fn(), [rta.Constraint("wall", braking_h)], BRAKE, latch_steps=2)


def implicit_simplex(sys_fn=double_integrator, **kw):
    return rta.ImplicitSimplex(sys_fn(), [wall()], BRAKE, backup_window=40, backup_set=stopped(), latch_steps=1, **kw)


def implicit_asif(sys_fn=double_integrator, **kw):
    return rta.ImplicitASIF(sys_fn(), [wall()], BRAKE, backup_window=40, keep_min=3, backup_set=stopped(),
                            condition="discrete", **kw)


def cart(x, u, dt):
    """The host simulator: an exact double integrator with 5 % weaker actuation than the model."""
    a = 0.95 * u[0]
    return np.array([x[0] + x[1] * dt + 0.5 * a * dt**2, x[1] + a * dt])


def external(kind):
    prop = rta.CallbackPropagator(cart, u_min=-1.0, u_max=1.0)
    return (implicit_asif if kind == "asif" else implicit_simplex)(propagator=prop)


FILTERS = {
    "explicit_asif": explicit_asif,
    "explicit_simplex": explicit_simplex,
    "explicit_simplex_linear": lambda: explicit_simplex(linear_di),
    "implicit_simplex": implicit_simplex,
    "implicit_asif": implicit_asif,
    "implicit_asif_linear": lambda: implicit_asif(linear_di),
    "implicit_simplex_linear_backup_dt": lambda: implicit_simplex(linear_di, backup_dt=0.1),
    "implicit_asif_external": lambda: external("asif"),
    "implicit_simplex_external": lambda: external("simplex"),
}


def states(count, seed=0):
    """States near the wall, where the filters act and the period matters."""
    rng = np.random.default_rng(seed)
    xs = np.column_stack([rng.uniform(7.0, 9.9, count), rng.uniform(-0.2, 2.5, count)])
    us = rng.uniform(-1.0, 1.0, (count, 1))
    return xs, us


def reference(f, state, x, u, dt, p=None):
    """The functional step for this one ``dt`` (a constant), compiled for it where the filter jits."""
    def one(s, x, u, p):
        return f.step(s, x, u, dt, p)

    fn = one if f.runs_host_simulator else jax.jit(one)
    u_ref, s_ref, info = fn(state, x, u, f.params if p is None else p)
    return np.asarray(u_ref), s_ref, info


def assert_same(res, u_ref, info, names):
    np.testing.assert_allclose(res.u, u_ref, rtol=0, atol=1e-12)
    assert res.intervening == bool(info.intervening)
    assert rta.status.STATUS_NAMES[int(info.status)] == res.status
    h = np.asarray(info.h)
    np.testing.assert_allclose([res.values[n] for n in names], h, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", list(FILTERS))
def test_jittered_dt_compiles_once_and_matches_a_filter_compiled_per_dt(name):
    f = FILTERS[name]()
    xs, us = states(len(DTS))
    f.filter(xs[0], us[0], DTS[0])  # compiles (and the deferred backup program, where there is one)
    f.reset()
    entries = len(f._compiled)
    results, before = [], []
    with COUNTER as c:
        for x, u, dt in zip(xs, us, DTS):
            before.append(f.state)
            results.append(f.filter(x, u, dt))
    assert c.count == 0, f"{c.count} compilations for {len(DTS)} periods"
    assert len(f._compiled) == entries  # no entry per period
    assert entries == 1 + ("fallback" in f._compiled)
    assert len({r.u.tobytes() for r in results}) > 1  # the calls really differ
    for k, (x, u, dt) in enumerate(zip(xs, us, DTS)):
        if k % 9 and k < 18:  # a sample of the jittered periods and both far ones
            continue
        u_ref, s_ref, info = reference(f, before[k], x, u, dt)
        assert_same(results[k], u_ref, info, f.constraint_names)
        if k + 1 < len(DTS):  # the state it carried on with (latches)
            for a, b in zip(jax.tree_util.tree_leaves(before[k + 1]), jax.tree_util.tree_leaves(s_ref)):
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12)


def test_the_period_changes_the_decision():
    """Not a constant in disguise: the Simplex prediction over a longer period sees the wall."""
    f = explicit_simplex(linear_di)
    x, u = np.array([9.0, 1.0]), np.array([0.0])
    assert f.filter(x, u, 0.01).mode == "primary"
    f.reset()
    assert f.filter(x, u, 0.5).mode == "backup"
    f.reset()
    assert f.filter(x, u, 0.01).mode == "primary"


def test_team_filter_compiles_once_across_periods():
    sys = double_integrator()
    wall_at = rta.Constraint("wall", lambda x, p: jnp.sqrt(2.0 * 0.8 * jnp.abs(p - x[0]) + 1e-12) - x[1], alpha=5.0)
    base = rta.ExplicitSimplex(sys, [wall_at], BRAKE, params=9.0)
    team = rta.TeamFilter(base, [9.0, 9.5, 10.0])
    x = np.array([8.5, 1.2])
    U = np.array([[0.5], [0.0], [-0.2]])
    team.filter(x, U, DTS[0])
    team.reset()
    out, before = [], []
    with COUNTER as c:
        for dt in DTS:
            before.append(team.states)
            out.append(team.filter(x, U, dt))
    assert c.count == 0
    assert len(team._compiled) == 1 + ("fallback" in team._compiled)
    for k in (0, 7, 18, 19):
        for i, p in enumerate([9.0, 9.5, 10.0]):
            u_ref, _, info = reference(base, before[k][i], x, U[i], DTS[k], p)
            assert_same(out[k][i], u_ref, info, base.constraint_names)
            assert out[k][i].mode == rta.filters.records.MODE_NAMES[int(info.mode)]


def test_warmup_compiles_and_the_next_period_does_not():
    f = implicit_asif()
    x, u = np.array([8.0, 1.0]), np.array([0.5])
    with COUNTER as c:
        f.warmup(x, u, 0.05)
    assert c.count >= 1
    with COUNTER as c:
        f.filter(x, u, 0.0500001)
        f.filter(x, u, 0.0499999)
    assert c.count == 0


@pytest.mark.parametrize("bad", [0, 0.0, -1, -0.05, float("nan"), float("inf"), -float("inf"), "x", None])
@pytest.mark.parametrize("make", [explicit_asif, lambda: explicit_simplex(linear_di)], ids=["asif", "simplex"])
def test_bad_dt_is_invalid_input_before_and_after_compiling(make, bad):
    f = make()
    x, u = np.array([8.0, 1.0]), np.array([0.5])
    with pytest.raises(rta.InvalidInputError, match="dt"):
        f.filter(x, u, bad)
    f.filter(x, u, DT)
    state = f.state
    with pytest.raises(rta.InvalidInputError, match="dt"):
        f.filter(x, u, bad)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(f.state)))


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), "x"])
def test_team_filter_rejects_a_bad_dt(bad):
    team = rta.TeamFilter(explicit_asif(), [None, None])
    x, U = np.array([8.0, 1.0]), np.array([[0.5], [0.0]])
    team.filter(x, U, DT)
    with pytest.raises(rta.InvalidInputError, match="dt"):
        team.filter(x, U, bad)


def test_numpy_and_int_periods_are_accepted():
    f = explicit_simplex(linear_di)
    x, u = np.array([8.0, 1.0]), np.array([0.5])
    a = f.filter(x, u, 0.05)
    f.reset()
    b = f.filter(x, u, np.float64(0.05))
    f.reset()
    c = f.filter(x, u, np.float32(0.25) * 4)  # 1.0
    f.reset()
    d = f.filter(x, u, 1)
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(c.u, d.u)


def test_a_period_beyond_the_linear_series_range_is_still_exact():
    """A LinearSystem with a traced dt sums a series exact up to a range (25 s for CWH); beyond it the
    object form runs a second program with the matrix exponential, compiled once, on demand."""
    from rta_service.zoo.cwh import cwh_system

    sys = cwh_system(3)
    keep_in = rta.Constraint("box", lambda x, p: 100.0 - x[0] ** 2 / 100.0 - x[3] ** 2)
    back = rta.BackupController.stateless(lambda x, p: -jnp.clip(x[3:], -1.0, 1.0), name="stop")
    f = rta.ExplicitSimplex(sys, [keep_in], back)
    x, u = np.array([50.0, 3.0, -2.0, 0.4, -0.1, 0.05]), np.array([0.3, -0.2, 0.1])
    for dt in (1.0, 1.0001, 40.0, 41.0, 0.9999):
        s0 = f.state
        res = f.filter(x, u, dt)
        u_ref, _, info = reference(f, s0, x, u, dt)
        assert_same(res, u_ref, info, f.constraint_names)
        h_next = jax.jit(lambda x, u, dt=dt: sys.step(x, u, dt))(x, u)
        np.testing.assert_allclose(h_next, np.asarray(sys.discretize(dt)[0]) @ x + sys.discretize(dt)[1] @ u,
                                   rtol=1e-13, atol=1e-12)
    assert sorted(f._compiled) == ["step", "step_exact"]
    assert f._programs.dt_range[0] < 40.0
