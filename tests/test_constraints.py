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
