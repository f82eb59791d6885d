import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rta_service as rta
from conftest import WALL, braking_h


def fd_grad(fn, x, eps=1e-6):
    x = np.asarray(x, dtype=np.float64)
    out = np.zeros_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = eps
        out[i] = (float(fn(x + e)) - float(fn(x - e))) / (2 * eps)
    return out


def test_polynomial_alpha_and_forms():
    a = rta.PolynomialAlpha(0.1, 0.01)
    assert float(a(2.0)) == pytest.approx(0.1 * 2 + 0.01 * 8)
    c = rta.Constraint("c", lambda x, p: x[0], alpha=(0.1, 0.01))
    assert float(c._chain[0](2.0)) == pytest.approx(0.28)
    with pytest.raises(ValueError, match="α\\(0\\) = 0"):
        rta.Constraint("bad", lambda x, p: x[0], alpha=lambda h: h + 1.0)
    with pytest.raises(ValueError, match="non-decreasing"):
        rta.Constraint("bad", lambda x, p: x[0], alpha=lambda h: -h)
    with pytest.raises(ValueError, match="c1, c3 >= 0"):
        rta.PolynomialAlpha(-1.0)
    with pytest.raises(TypeError, match="callable"):
        rta.Constraint("bad", lambda x, p: x[0], alpha="steep")


def test_barrier_row_matches_finite_differences(di):
    c = rta.Constraint("wall", braking_h, alpha=(0.5, 0.1))
    for x in [np.array([2.0, 1.0]), np.array([9.0, -0.5]), np.array([-3.0, 3.0])]:
        a, b = c.barrier_row(di, jnp.asarray(x), None)
        grad_fd = fd_grad(lambda z: braking_h(z, None), x)
        hx = float(braking_h(x, None))
        np.testing.assert_allclose(a, grad_fd @ np.array([[0.0], [1.0]]), rtol=1e-6)
        np.testing.assert_allclose(-b, grad_fd @ np.array([x[1], 0.0]) + 0.5 * hx + 0.1 * hx**3, rtol=1e-6)


def test_jax_gradients_of_rows_match_finite_differences(di):
    # the rows themselves are differentiable (useful for learning filters end to end)
    c = rta.Constraint("wall", braking_h, alpha=(0.5, 0.1))
    x = np.array([3.0, 0.7])
    db = jax.grad(lambda z: c.barrier_row(di, z, None)[1])(jnp.asarray(x))
    np.testing.assert_allclose(db, fd_grad(lambda z: c.barrier_row(di, jnp.asarray(z), None)[1], x), rtol=1e-5)


def test_hocbf_chain_matches_hand_derivation(di):
    # ψ0 = 10 − p, ψ1 = −v + k1·ψ0; row: −u − k1·v + k2·ψ1 ≥ 0  ⇔  (−1)·u ≥ k1·v − k2·ψ1
    k1, k2 = 0.7, 1.3
    c = rta.Constraint("wall", lambda x, p: WALL - x[0], relative_degree=2, alphas=[k1, k2])
    rta.ExplicitASIF(di, [c])  # declared degree checks out at the probe states
    for x in [np.array([2.0, 1.0]), np.array([9.5, 0.2]), np.array([12.0, -1.0])]:
        p_, v = x
        psi1 = -v + k1 * (WALL - p_)
        assert float(c.psi(di, None)(jnp.asarray(x))) == pytest.approx(psi1)
        a, b = c.barrier_row(di, jnp.asarray(x), None)
        np.testing.assert_allclose(a, [-1.0])
        assert float(b) == pytest.approx(k1 * v - k2 * psi1)


def test_third_order_chain_on_a_triple_integrator():
    s = rta.ControlAffineSystem(lambda x, p: jnp.array([x[1], x[2], 0.0]), lambda x, p: jnp.array([[0.0], [0.0], [1.0]]))
    c = rta.Constraint("wall", lambda x, p: 1.0 - x[0], relative_degree=3, alphas=[1.0, 2.0, 3.0])
    rta.ExplicitASIF(s, [c])
    x = jnp.array([0.2, 0.3, -0.1])
    # ψ1 = −x1 + (1 − x0); ψ2 = −x2 − x1 + 2ψ1; ψ̇2 = −u − 3x2 − 2x1; row: ψ̇2 + 3ψ2 ≥ 0
    psi1 = -x[1] + (1 - x[0])
    psi2 = -x[2] - x[1] + 2 * psi1
    a, b = c.barrier_row(s, x, None)
    np.testing.assert_allclose(a, [-1.0])
    assert float(b) == pytest.approx(float(3 * x[2] + 2 * x[1] - 3 * psi2))


def test_wrong_relative_degree_fails_with_a_clear_message(di):
    c = rta.Constraint("speed", lambda x, p: 2.0 - x[1], relative_degree=2)
    with pytest.raises(ValueError, match=r"speed.*relative_degree=2.*Use relative_degree=1"):
        rta.ExplicitASIF(di, [c])


def test_recovery_alpha_is_used_outside_the_safe_set(di):
    c = rta.Constraint("wall", lambda x, p: WALL - x[0] - x[1], alpha=0.1, recovery_alpha=5.0)
    inside = jnp.array([0.0, 0.0])
    outside = jnp.array([11.0, 0.0])
    assert float(c.barrier_row(di, inside, None)[1]) == pytest.approx(-(-0.0 + 0.1 * 10.0))
    assert float(c.barrier_row(di, outside, None)[1]) == pytest.approx(-(-0.0 + 5.0 * -1.0))


def test_names_must_be_unique(di):
    c = rta.Constraint("a", lambda x, p: x[0])
    with pytest.raises(ValueError, match="unique"):
        rta.ExplicitASIF(di, [c, rta.Constraint("a", lambda x, p: x[1])])
    with pytest.raises(ValueError, match="non-empty string"):
        rta.Constraint("", lambda x, p: x[0])


def test_custom_row_replaces_the_autodiff_row_but_values_are_still_reported(di):
    # responsibility sharing: this filter enforces only half of the strengthening term
    h = lambda x, p: WALL - x[0] - x[1]  # noqa: E731
    c = rta.Constraint("shared", h, alpha=1.0, row=lambda x, p: (jnp.array([-1.0]), x[1] - 0.5 * h(x, p)))
    asif = rta.ExplicitASIF(di, [c])
    res = asif.filter(np.array([9.0, 0.5]), np.array([1.0]), 0.1)
    assert res.u[0] == pytest.approx(-(0.5 - 0.5 * 0.5))
    assert res.values["shared"] == pytest.approx(0.5)


# ---- the relative-degree check is remembered per (constraint, system) ------------------------
@pytest.fixture
def probe_calls(monkeypatch):
    """How many batched probe evaluations the relative-degree check has run."""
    from rta_service import constraints

    calls = []
    real = constraints._at_probes
    monkeypatch.setattr(constraints, "_at_probes", lambda fn, X: calls.append(1) or real(fn, X))
    return calls


def _wall2():
    return rta.Constraint("wall", lambda x, p: WALL - x[0], alpha=1.0, relative_degree=2)


def test_a_passed_relative_degree_check_is_remembered_and_gives_the_same_filter(di, probe_calls):
    import time

    from conftest import double_integrator

    c = _wall2()
    t0 = time.perf_counter()
    first = rta.ExplicitASIF(di, [c])
    t_first = time.perf_counter() - t0
    assert probe_calls, "the first build probes"
    n = len(probe_calls)
    t0 = time.perf_counter()
    second = rta.ExplicitASIF(di, [c])
    t_second = time.perf_counter() - t0
    assert len(probe_calls) == n, "the same constraint on the same system: no probes"
    assert t_second < 0.5 * t_first
    x, u = np.array([9.0, 0.8]), np.array([1.0])
    a, b = first.filter(x, u, 0.1), second.filter(x, u, 0.1)
    np.testing.assert_array_equal(a.u, b.u)
    assert (a.status, a.mode) == (b.status, b.mode)

    # anything else the check depends on probes again
    rta.ExplicitASIF(double_integrator(), [c])  # another system
    assert len(probe_calls) > n
    n = len(probe_calls)
    rta.ExplicitASIF(di, [_wall2()])  # another constraint
    assert len(probe_calls) > n
    n = len(probe_calls)
    rta.ExplicitASIF(di, [c], params={"k": 1.0})  # other parameters
    assert len(probe_calls) > n
    n = len(probe_calls)
    rta.ExplicitASIF(di, [c], params={"k": 2.0})
    assert len(probe_calls) > n
    n = len(probe_calls)
    rta.ExplicitASIF(di, [c], probe_states=[np.array([1.0, 2.0])])  # other probe states
    assert len(probe_calls) > n


def test_a_refused_relative_degree_is_refused_every_time(di, probe_calls):
    import dataclasses

    c = _wall2()
    rta.ExplicitASIF(di, [c])
    # the same h declared with another relative degree (a new constraint object) is checked again
    wrong = dataclasses.replace(c, relative_degree=1)
    for _ in range(2):
        with pytest.raises(ValueError, match=r"wall.*relative_degree=1.*use relative_degree=2"):
            rta.ExplicitASIF(di, [wrong])
    speed = rta.Constraint("speed", lambda x, p: 2.0 - x[1], relative_degree=2)
    for _ in range(2):
        n = len(probe_calls)
        with pytest.raises(ValueError, match=r"speed.*Use relative_degree=1"):
            rta.ExplicitASIF(di, [speed])
        assert len(probe_calls) > n


def test_a_freed_constraint_or_system_never_hits(probe_calls):
    import gc

    from conftest import double_integrator
    from rta_service.constraints import RELATIVE_DEGREE_PASSES

    good, di = _wall2(), double_integrator()
    rta.ExplicitASIF(di, [good])
    # A wrong declaration on new objects that sit at the freed objects' ids, the old entries still
    # there (as if their clean-up had not run yet): same relative degree, parameters and probes,
    # so an id-keyed cache would call it a pass. CPython reuses freed ids, but not on demand, so
    # the entries are moved to the new ids by hand.
    bad, di2 = rta.Constraint("wall", lambda x, p: WALL - x[1], relative_degree=2), double_integrator()
    by_a = RELATIVE_DEGREE_PASSES._by_a._entries
    ref_c, by_b = by_a[id(good)]  # the pass just remembered
    by_a[id(bad)] = (ref_c, by_b)
    by_b._entries[id(di2)] = by_b._entries[id(di)]
    freed = id(good)
    del good, di
    gc.collect()
    assert freed not in by_a, "the entry dies with its constraint"
    n = len(probe_calls)
    with pytest.raises(ValueError, match=r"wall.*Use relative_degree=1"):
        rta.ExplicitASIF(di2, [bad])
    assert len(probe_calls) > n
    # while the objects live, a stale entry at their id (a live reference to another object) misses too
    good = _wall2()
    rta.ExplicitASIF(di2, [good])
    by_a[id(bad)] = by_a[id(good)]
    with pytest.raises(ValueError, match=r"wall.*Use relative_degree=1"):
        rta.ExplicitASIF(di2, [bad])


def test_passed_checks_key_on_identity_and_value():
    from rta_service.passed_checks import PassedChecks, value_key

    class Obj:
        pass

    memo, b = PassedChecks(), Obj()
    a = Obj()
    k = value_key({"w": np.array([1.0, 2.0])})
    memo.remember(a, b, k)
    assert memo.passed(a, b, k)
    assert not memo.passed(Obj(), b, k) and not memo.passed(a, Obj(), k)
    assert not memo.passed(a, b, value_key({"w": np.array([1.0, 2.5])}))
    recycled = 0
    for _ in range(20):  # remembered, freed (refcount: at once), and a new object at its id misses
        old = id(a)
        del a
        a = Obj()
        assert not memo.passed(a, b, k)
        memo.remember(a, b, k)
        recycled += id(a) == old
    assert recycled, "CPython hands a freed id out again (else this loop checks nothing)"
    # values: types, signs and shapes matter; what cannot be captured is None (checked every time)
    assert value_key(0.0) != value_key(-0.0) and value_key(1) != value_key(1.0)
    assert value_key(np.zeros(2)) != value_key(np.zeros((2, 1))) != value_key(np.zeros(2, np.float32))
    assert value_key({"a": 1.0}) == value_key({"a": 1.0}) and value_key(None) == value_key(None)
    assert value_key(Obj()) is None and value_key([object()]) is None
    assert jax.jit(lambda x: value_key(x) is None and x)(1.0)
    memo.remember(a, b, None)
    assert not memo.passed(a, b, None)
    not_weak = (1, 2)  # tuples cannot be weakly referenced: never remembered
    memo.remember(not_weak, b, k)
    assert not memo.passed(not_weak, b, k)
