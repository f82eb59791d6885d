"""Differentiable filters: jax.grad / jax.jacfwd of the QP answer and of the safe command match finite differences.

Promises (docs/differentiable.md): the jax QP backend's answer has the derivative of its final active
set's KKT system in every input, in both modes; a filter's safe command is differentiable in the
desired command, the state and the parameters through it; undefined points give a zero (never NaN)
tangent; the forward answers are the solver's own.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rta_service as rta
from rta_service.analysis.differentiable import safe_command, safe_command_and_info
from rta_service.qp import solve_qp, solve_qp_jax
from rta_service.qp.jax_backend import solve_with_active_set

EPS = 1e-6
TOL = 1e-6


def central_difference(fn, args, k):
    """∂fn/∂args[k] by central differences, shaped (output..., args[k]...)."""
    base = [np.asarray(a, np.float64) for a in args]
    flat = base[k].ravel()
    cols = []
    for i in range(flat.size):
        up, dn = list(base), list(base)
        e = np.zeros_like(flat)
        e[i] = EPS
        up[k], dn[k] = (flat + e).reshape(base[k].shape), (flat - e).reshape(base[k].shape)
        cols.append((np.asarray(fn(*up)) - np.asarray(fn(*dn))) / (2 * EPS))
    out = np.stack(cols, axis=-1)
    return out.reshape(np.shape(fn(*base)) + base[k].shape)


def assert_matches_fd(jac, fd, what=""):
    jac, fd = np.asarray(jac), np.asarray(fd)
    assert np.all(np.isfinite(jac)), f"{what}: non-finite derivative"
    err = np.max(np.abs(jac - fd)) if jac.size else 0.0
    assert err <= TOL * (1.0 + np.max(np.abs(fd))), f"{what}: derivative off finite differences by {err:.3e}"


def random_feasible_qp(rng):
    """A QP with a strictly feasible point (rows b = A z0 − slack), a pull q that makes rows and bounds bind."""
    nz, p = 3, 4  # one shape: one compile
    P = rng.uniform(0.5, 2.0, nz)
    A = rng.normal(size=(p, nz))
    z0 = rng.uniform(-0.5, 0.5, nz)
    b = A @ z0 - rng.uniform(0.05, 1.0, p)
    q = 3.0 * rng.normal(size=nz)
    return [P, q, A, b, -np.ones(nz), np.ones(nz)]


def qp_answer(P, q, A, b, lb, ub):
    return solve_qp_jax(P, q, A, b, lb, ub).z


def test_qp_derivatives_match_finite_differences_on_random_feasible_problems():
    rng = np.random.default_rng(20)
    rev = jax.jit(jax.jacrev(qp_answer, argnums=tuple(range(6))))
    fwd = jax.jit(jax.jacfwd(qp_answer, argnums=tuple(range(6))))
    active_rows = active_bounds = 0
    for trial in range(12):
        args = random_feasible_qp(rng)
        sol = solve_qp_jax(*args)
        assert int(sol.status) == rta.status.OK
        z = np.asarray(sol.z)
        active_rows += int(np.any(sol.active))
        active_bounds += int(np.any(np.isclose(np.abs(z), 1.0)))
        jr, jf = rev(*args), fwd(*args)
        for k, name in enumerate(("P", "q", "A", "b", "lb", "ub")):
            fd = central_difference(qp_answer, args, k)
            assert_matches_fd(jr[k], fd, f"problem {trial}, jax.jacrev in {name}")
            assert_matches_fd(jf[k], fd, f"problem {trial}, jax.jacfwd in {name}")
    # the problems exercise the KKT rule, not only the unconstrained minimiser
    assert active_rows >= 8 and active_bounds >= 4, (active_rows, active_bounds)


def test_a_wrong_derivative_fails_the_comparison():
    """The comparison has teeth: the derivative that ignores the active set, or one off by 1e-4, is refused."""
    rng = np.random.default_rng(21)
    args = random_feasible_qp(rng)
    while not np.any(solve_qp_jax(*args).active):
        args = random_feasible_qp(rng)
    fd = central_difference(qp_answer, args, 1)
    unconstrained = -np.diag(1.0 / args[0])  # dz/dq of the unconstrained minimiser
    with pytest.raises(AssertionError, match="off finite differences"):
        assert_matches_fd(unconstrained, fd, "ignoring the active set")
    right = jax.jacrev(qp_answer, argnums=1)(*args)
    with pytest.raises(AssertionError, match="off finite differences"):
        assert_matches_fd(np.asarray(right) + 1e-4, fd, "off by 1e-4")
    assert_matches_fd(right, fd, "the rule itself")


def test_forward_answers_are_the_solvers_own_bit_for_bit():
    """The differentiable wrapper returns exactly what the active-set solve returns, infeasible problems included."""
    rng = np.random.default_rng(22)
    core = jax.jit(lambda *a: solve_with_active_set(*a, 50, 1e-9, True)[0])
    statuses = set()
    for trial in range(16):
        P, q, A, b, lb, ub = random_feasible_qp(rng)
        if trial % 4 == 3:
            b = b + 20.0  # rows out of reach of the box: infeasible
        ours, theirs = solve_qp_jax(P, q, A, b, lb, ub), core(*map(jnp.asarray, (P, q, A, b, lb, ub)))
        for a, c in zip(ours, theirs):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
        statuses.add(int(ours.status))
    assert statuses == {rta.status.OK, rta.status.INFEASIBLE}


def walled_integrator():
    """ẋ = [v, u], |u| ≤ 1; the wall position is the parameter ``p["wall"]``."""
    system = rta.ControlAffineSystem(lambda x, p: jnp.array([x[1], 0.0]), lambda x, p: jnp.array([[0.0], [1.0]]),
                                     u_min=-1.0, u_max=1.0, params={"wall": jnp.float64(5.0)})

    def h(x, p):
        d = p["wall"] - x[0]
        return jnp.sign(d) * jnp.sqrt(2 * 0.8 * jnp.abs(d) + 1e-12) - x[1]

    def h_speed(x, p):
        return 4.0 - x[1] ** 2

    cs = [rta.Constraint("wall", h, alpha=(1.0, 0.1)), rta.Constraint("speed", h_speed, alpha=2.0)]
    backup = rta.BackupController.stateless(lambda x, p: jnp.clip(-2.0 * x[1:2], -1.0, 1.0))
    return rta.ExplicitASIF(system, cs, backup=backup)


def test_safe_command_derivatives_in_u_des_state_and_params_match_finite_differences():
    filt = walled_integrator()
    u_of = jax.jit(lambda x, u, wall: safe_command(filt, x, u, 0.1, {"wall": wall}))
    jac = jax.jit(jax.jacrev(lambda x, u, wall: safe_command(filt, x, u, 0.1, {"wall": wall}), argnums=(0, 1, 2)))
    with_info = jax.jit(lambda x, u: safe_command_and_info(filt, x, u, 0.1))
    rng = np.random.default_rng(23)
    intervened = 0
    for _ in range(5):
        d = rng.uniform(0.5, 2.5)  # just inside the braking curve, pushing on: the wall row binds
        x = np.array([5.0 - d, np.sqrt(1.6 * d) - rng.uniform(0.01, 0.05)])
        u = np.array([rng.uniform(0.2, 0.9)])
        args = [x, u, np.float64(5.0)]
        u_safe, info = with_info(x, u)
        assert int(info.status) == rta.status.OK
        intervened += int(not np.allclose(np.asarray(u_safe), u))
        got = jac(*args)
        for k, name in enumerate(("state", "u_des", "wall parameter")):
            assert_matches_fd(got[k], central_difference(u_of, args, k), f"x={x}, u_des={u}: in the {name}")
    assert intervened == 5  # the row binds: the derivative goes through the KKT system


def test_implicit_asif_safe_command_derivative_matches_finite_differences():
    sc = rta.registry.make_scenario("integrator-1d")
    filt = sc.make_filter("agent", "implicit_asif", backup_window=20)  # 2 s: enough to brake from 1.4 m/s
    u_of = jax.jit(lambda x, u: safe_command(filt, x, u, 0.1))
    jac = jax.jit(jax.jacrev(lambda x, u: safe_command(filt, x, u, 0.1), argnums=(0, 1)))
    x, u = np.array([3.8, 1.4]), np.array([0.6])
    assert not np.allclose(np.asarray(u_of(x, u)), u)  # intervening
    got = jac(x, u)
    for k in range(2):
        assert_matches_fd(got[k], central_difference(u_of, [x, u], k), f"implicit ASIF, argument {k}")


def test_a_fallback_decision_has_a_zero_finite_derivative():
    """Infeasible QP → backup action: the derivative in u_des is exactly 0, never NaN from the singular KKT system."""
    filt = walled_integrator()
    x, u = jnp.array([4.99, 2.5]), jnp.array([0.5])  # past the braking curve and the speed limit: infeasible
    _, info = jax.jit(lambda x, u: safe_command_and_info(filt, x, u, 0.1))(x, u)
    assert int(info.status) != rta.status.OK and info.fallback
    gx, gu = jax.jit(jax.grad(lambda x, u: safe_command(filt, x, u, 0.1)[0], argnums=(0, 1)))(x, u)
    np.testing.assert_array_equal(np.asarray(gu), [0.0])
    assert np.all(np.isfinite(np.asarray(gx)))


def test_osqp_backend_has_no_derivative():
    args = [jnp.asarray(a) for a in random_feasible_qp(np.random.default_rng(24))]
    with pytest.raises(Exception, match="(?i)jvp|differentiat|callback"):
        jax.grad(lambda q: jnp.sum(solve_qp(args[0], q, *args[2:], backend="osqp").z))(args[1])
