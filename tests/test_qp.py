"""QP layer: both backends against quadprog, infeasibility, non-finite data, jit/vmap/scan.

The random-problem tests solve 55 problems of each kind for 8 of the 20 problem shapes in CI
(``RTA_LONG=1``: all 20, 1100 problems of each kind)."""

import os

import numpy as np
import pytest

import rta_service._x64  # noqa: F401
import jax
import jax.numpy as jnp

quadprog = pytest.importorskip("quadprog")

from rta_service import status as st
from rta_service.qp import OSQPSolver, QPSolution, solve_qp, solve_qp_jax, verify

from qp_problems import ALL_SHAPES, close, feasible_batch, infeasible_batch, kkt_optimal, quadprog_solve, reference

PER_SHAPE = 55  # 20 shapes x 55 = 1100 problems of each kind
# Each (nz, p) is one XLA compile of the vmapped solver (1-3 s on two cores; the 55 problems take
# 0.1 s): the CI profile solves the problems of 8 of the shapes, the edge ones (no rows, one row,
# one variable, fewer rows than variables, the most rows and variables), exactly the problems
# RTA_LONG=1 solves for them (all 20 shapes are drawn, in order, from the one seeded generator).
# The feasible problems go through the "osqp" backend as the filters call it (solve_qp): OSQP alone
# (OSQPSolver) stops at its iteration cap on about 0.3-1.3 % of these problems with 15-30 rows, which
# the backend solves again exactly (tests/test_qp_retry.py keeps such problems); the infeasible ones
# through OSQPSolver, OSQP's own certificates (the backend re-decides them exactly: a compile per shape).
CI_SHAPES = [(1, 0), (3, 1), (1, 12), (2, 5), (7, 4), (3, 16), (6, 20), (8, 30)]
SHAPES = ALL_SHAPES if os.environ.get("RTA_LONG") == "1" else CI_SHAPES

_vsolve = jax.jit(jax.vmap(solve_qp_jax))


def test_jax_and_osqp_match_quadprog_on_feasible_problems():
    rng = np.random.default_rng(12345)
    n_checked = n_kkt = 0
    for nz, p in ALL_SHAPES:
        data = feasible_batch(rng, nz, p, PER_SHAPE)
        if (nz, p) not in SHAPES:
            continue
        sol = _vsolve(*data)
        z, status = np.asarray(sol.z), np.asarray(sol.status)
        for k in range(PER_SHAPE):
            prob = [x[k] for x in data]
            zr = reference(prob)
            assert status[k] == st.OK, (nz, p, k, status[k])
            assert verify(z[k], prob[2], prob[3], prob[4], prob[5])
            so = solve_qp(*prob, backend="osqp")
            assert so.status == st.OK, (nz, p, k, so.status)
            assert verify(so.z, prob[2], prob[3], prob[4], prob[5])
            if zr is None:
                n_kkt += 1
                assert kkt_optimal(z[k], *prob), (nz, p, k)
                zr = z[k]
            assert close(z[k], zr), (nz, p, k, z[k], zr)
            assert close(so.z, zr), (nz, p, k, so.z, zr)
            n_checked += 1
    assert n_checked == len(SHAPES) * PER_SHAPE
    assert n_kkt <= 10  # quadprog itself is the reference for all but a few


def test_infeasible_problems_are_always_detected():
    rng = np.random.default_rng(54321)
    n_checked = 0
    for nz, p in ALL_SHAPES:
        data = infeasible_batch(rng, nz, p, PER_SHAPE)
        if (nz, p) not in SHAPES:
            continue
        p = data[2].shape[1]
        status = np.asarray(_vsolve(*data).status)
        assert np.all(status == st.INFEASIBLE), (nz, p, np.bincount(status))
        osqp = OSQPSolver(nz, p)
        for k in range(PER_SHAPE):
            prob = [x[k] for x in data]
            with pytest.raises(ValueError):
                quadprog_solve(*prob)  # the reference agrees there is no solution
            so = osqp.solve(*prob)
            assert so.status == st.INFEASIBLE, (nz, p, k, so.status)
            n_checked += 1
    assert n_checked == len(SHAPES) * PER_SHAPE


def _small():
    P = np.array([1.0, 2.0, 1.0])
    q = np.array([-3.0, 1.0, 0.5])
    A = np.array([[-1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, -1.0, 1.0], [1.0, 0.0, 1.0]])
    b = np.array([-1.0, 0.2, -np.inf, 0.1])
    lb = np.array([-1.0, -np.inf, -0.3])
    ub = np.array([np.inf, 0.5, 0.3])
    return P, q, A, b, lb, ub


def test_small_problem_fields():
    prob = _small()
    sol = solve_qp_jax(*prob)
    assert isinstance(sol, QPSolution)
    assert sol.z.shape == (3,) and sol.z.dtype == jnp.float64
    assert sol.status.dtype == jnp.int32 and int(sol.status) == st.OK
    assert sol.active.shape == (4,) and sol.active.dtype == jnp.bool_
    assert sol.iterations.dtype == jnp.int32 and int(sol.iterations) >= 1
    zr = quadprog_solve(*prob)
    np.testing.assert_allclose(np.asarray(sol.z), zr, atol=1e-9)
    res = prob[2] @ zr - prob[3]
    np.testing.assert_array_equal(np.asarray(sol.active), np.abs(res) < 1e-7)
    assert bool(np.asarray(sol.active)[0])  # z0 = 1 is the upper row bound
    assert not bool(np.asarray(sol.active)[2])  # disabled row


@pytest.mark.parametrize("field,where", [("q", 1), ("A", (0, 2)), ("P", 0), ("b", 1), ("lb", 0), ("ub", 2)])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nonfinite_inputs(field, where, bad):
    names = ["P", "q", "A", "b", "lb", "ub"]
    prob = [x.copy() for x in _small()]
    i = names.index(field)
    prob[i][where] = bad
    if field in ("b", "lb", "ub") and np.isinf(bad):
        # ±inf there means "no bound"; +inf in b/lb is an impossible bound
        expected = {("b", 1): st.INFEASIBLE, ("lb", 0): st.INFEASIBLE, ("ub", 2): st.OK}[(field, where)]
    else:
        expected = st.NONFINITE
    assert int(solve_qp_jax(*prob).status) == expected
    assert int(solve_qp(*prob, backend="osqp").status) == expected


def test_nonpositive_hessian_is_refused():
    prob = list(_small())
    prob[0] = np.array([1.0, 0.0, 1.0])
    assert int(solve_qp_jax(*prob).status) == st.SOLVER_FAILED
    assert int(solve_qp(*prob, backend="osqp").status) == st.SOLVER_FAILED


def test_iteration_cap_is_solver_failed():
    prob = _small()
    full = solve_qp_jax(*prob)
    assert int(full.iterations) >= 3
    capped = solve_qp_jax(*prob, max_iter=1)
    assert int(capped.status) == st.SOLVER_FAILED
    assert int(capped.iterations) == 1
    s = OSQPSolver(3, 4, max_iter=2, polishing=False)
    assert int(s.solve(*prob).status) == st.SOLVER_FAILED


def test_unconstrained_and_no_rows():
    P = np.array([2.0, 4.0])
    q = np.array([1.0, -2.0])
    A = np.zeros((0, 2))
    b = np.zeros(0)
    inf = np.full(2, np.inf)
    sol = solve_qp_jax(P, q, A, b, -inf, inf)
    assert int(sol.status) == st.OK and sol.active.shape == (0,)
    np.testing.assert_allclose(np.asarray(sol.z), -q / P)
    so = solve_qp(P, q, A, b, -inf, inf, backend="osqp")
    assert so.status == st.OK
    np.testing.assert_allclose(so.z, -q / P, atol=1e-7)


def test_zero_row():
    P, q = np.ones(2), np.zeros(2)
    A = np.zeros((1, 2))
    box = np.full(2, 5.0)
    assert int(solve_qp_jax(P, q, A, np.array([-1.0]), -box, box).status) == st.OK  # 0 >= -1
    assert int(solve_qp_jax(P, q, A, np.array([1.0]), -box, box).status) == st.INFEASIBLE  # 0 >= 1


def test_equal_bounds_and_duplicated_active_rows():
    P = np.ones(3)
    q = np.array([1.0, 1.0, 1.0])
    A = np.array([[1.0, 1.0, 0.0]] * 4 + [[2.0, 2.0, 0.0]])
    b = np.array([1.0] * 4 + [2.0])
    lb = np.array([0.25, -np.inf, 0.5])
    ub = np.array([0.25, np.inf, 0.5])
    sol = solve_qp_jax(P, q, A, b, lb, ub)
    assert int(sol.status) == st.OK
    np.testing.assert_allclose(np.asarray(sol.z), [0.25, 0.75, 0.5], atol=1e-12)
    assert np.asarray(sol.active).all()


def test_verify():
    A = np.array([[1.0, 1.0]])
    b = np.array([1.0])
    lb, ub = np.array([0.0, -np.inf]), np.array([np.inf, 2.0])
    assert verify(np.array([0.5, 0.5]), A, b, lb, ub)
    assert not verify(np.array([0.5, 0.4]), A, b, lb, ub)
    assert not verify(np.array([-1e-3, 1.1]), A, b, lb, ub)
    assert not verify(np.array([0.0, 2.1]), A, b, lb, ub)
    assert not verify(np.array([np.nan, 1.0]), A, b, lb, ub)
    assert verify(np.array([0.5, 0.5 - 1e-9]), A, b, lb, ub)  # within tolerance
    assert bool(jax.jit(verify)(jnp.array([0.5, 0.5]), A, b, lb, ub))
    assert not bool(jax.jit(verify)(jnp.array([0.5, 0.4]), A, b, lb, ub))


def test_jit_vmap_scan():
    prob = [jnp.asarray(x) for x in _small()]
    ref = solve_qp_jax(*prob)

    @jax.jit
    def run(q0):
        def step(c, dq):
            s = solve_qp_jax(prob[0], q0 + dq, *prob[2:])
            return c + s.z, s.status
        return jax.lax.scan(step, jnp.zeros(3), jnp.zeros((7, 3)))

    tot, stats = run(prob[1])
    np.testing.assert_allclose(np.asarray(tot), 7 * np.asarray(ref.z), rtol=1e-12)
    assert np.all(np.asarray(stats) == st.OK)
    batch = [jnp.stack([x] * 4) for x in prob]
    bq = batch[1].at[2, 0].set(jnp.nan)
    vs = jax.jit(jax.vmap(lambda *a: solve_qp(*a, backend="jax")))(batch[0], bq, *batch[2:])
    np.testing.assert_array_equal(np.asarray(vs.status), [0, 0, st.NONFINITE, 0])
    np.testing.assert_allclose(np.asarray(vs.z)[3], np.asarray(ref.z), atol=1e-14)


def test_osqp_inside_jit_and_vmap():
    prob = _small()
    ref = quadprog_solve(*prob)
    f = jax.jit(lambda *a: solve_qp(*a, backend="osqp"))
    sol = f(*prob)
    assert int(sol.status) == st.OK
    np.testing.assert_allclose(np.asarray(sol.z), ref, atol=1e-7)
    batch = [np.stack([x] * 3) for x in prob]
    vs = jax.jit(jax.vmap(lambda *a: solve_qp(*a, backend="osqp")))(*batch)
    assert np.all(np.asarray(vs.status) == st.OK)
    np.testing.assert_allclose(np.asarray(vs.z), np.stack([ref] * 3), atol=1e-7)


def test_osqp_warm_start_reuses_setup_and_is_quiet(capfd):
    rng = np.random.default_rng(7)
    nz, p = 3, 10
    data = feasible_batch(rng, nz, p, 20)
    s = OSQPSolver(nz, p)
    for k in range(20):
        prob = [x[k] for x in data]
        out = s.solve(*prob)
        assert out.status == st.OK
        np.testing.assert_allclose(out.z, quadprog_solve(*prob), atol=1e-6)
        if k == 0:
            first = s._solver
    assert s._solver is first  # one setup, numeric updates afterwards
    assert capfd.readouterr().out == ""
    assert solve_qp(*_small(), backend="osqp").status == st.OK
    assert capfd.readouterr().out == ""


def test_unknown_backend():
    with pytest.raises(ValueError):
        solve_qp(*_small(), backend="cvxpy")
