"""The ``"osqp"`` backend's exact second solve (rta_service/qp/dispatch.py): problems OSQP alone does not
solve are solved and verified, and an infeasible problem stays infeasible.

The kept problems are feasible QPs (quadprog solves them, or, where quadprog refuses a degenerate one,
the answer carries an independent KKT certificate) on which a fresh OSQPSolver stops short: its
iteration cap (``solver_failed``) on a vertex of nearly parallel rows, or a wrong infeasibility
certificate. They are named by (seed, index) in ``tests/qp_problems.py``'s random feasible problems
with 5 variables and 30 rows (docs/safety.md, "The QP solvers"). One shape: each is one compile.
"""

import numpy as np
import pytest

import rta_service._x64  # noqa: F401
import jax

pytest.importorskip("quadprog")

from rta_service import status as st
from rta_service.qp import OSQPSolver, solve_qp, verify

from qp_problems import ALL_SHAPES, close, feasible_batch, infeasible_batch, kkt_optimal, quadprog_solve, reference

SHAPE = (5, 30)
# (seed, index): OSQP's iteration cap (a fresh solver, eps 1e-9, 4000 iterations)
CAPPED = [(995, 53), (995, 58), (995, 119), (995, 488), (995, 532), (995, 715), (995, 800),
          (999, 656), (999, 681), (999, 747), (999, 752), (999, 900), (999, 906)]
# (seed, index): OSQP certifies a feasible problem infeasible (quadprog refuses this degenerate one)
FALSE_INFEASIBLE = (996, 789)


def _kept(seed_index):
    """The problems at (seed, index): every shape's batch drawn in order, as the QP tests draw them."""
    by_seed = {}
    for seed, k in seed_index:
        by_seed.setdefault(seed, []).append(k)
    out = {}
    for seed, ks in by_seed.items():
        rng = np.random.default_rng(seed)
        for shape in ALL_SHAPES:
            data = feasible_batch(rng, *shape, 1000)
            if shape == SHAPE:
                for k in ks:
                    out[(seed, k)] = [x[k] for x in data]
                break
    return [out[si] for si in seed_index]


@pytest.fixture(scope="module")
def capped():
    return _kept(CAPPED)


@pytest.fixture(scope="module")
def infeasible():
    P, q, A, b, lb, ub = infeasible_batch(np.random.default_rng(4321), *SHAPE, 6)
    return [[x[k] for x in (P, q, A, b, lb, ub)] for k in range(6)]


def _certified(z, prob):
    """``z`` is the problem's answer by a check outside the solvers: quadprog's answer, else KKT."""
    zr = reference(prob)
    return bool(verify(z, *prob[2:])) and (close(z, zr) if zr is not None else kkt_optimal(z, *prob))


def test_problems_osqp_stops_on_are_solved_and_verified(capped):
    for (seed, k), prob in zip(CAPPED, capped):
        quadprog_solve(*prob)  # feasible: the reference solves it (raises ValueError otherwise)
        alone = OSQPSolver(*SHAPE).solve(*prob)
        assert int(alone.status) == st.SOLVER_FAILED and int(alone.iterations) == 4000, (seed, k, alone.status)
        sol = solve_qp(*prob, backend="osqp")
        assert int(sol.status) == st.OK, (seed, k, sol.status)
        assert _certified(sol.z, prob), (seed, k)
        assert sol.active.dtype == bool and sol.active.shape == (SHAPE[1],)


def test_a_wrong_infeasibility_certificate_is_solved_again():
    (prob,) = _kept([FALSE_INFEASIBLE])
    assert int(OSQPSolver(*SHAPE).solve(*prob).status) == st.INFEASIBLE
    sol = solve_qp(*prob, backend="osqp")
    assert int(sol.status) == st.OK
    assert reference(prob) is None and _certified(sol.z, prob)


def test_infeasible_problems_stay_infeasible(infeasible):
    for k, prob in enumerate(infeasible):
        with pytest.raises(ValueError):
            quadprog_solve(*prob)  # the reference agrees there is no solution
        assert int(solve_qp(*prob, backend="osqp").status) == st.INFEASIBLE, k
        # OSQP stopped at its cap before deciding: the exact solve decides, and never says ok
        capped_early = solve_qp(*prob, backend="osqp", max_iter=2, polishing=False)
        assert int(capped_early.status) == st.INFEASIBLE, (k, capped_early.status)


def test_inside_jit_and_vmap_the_exact_solve_is_in_the_program(capped, infeasible):
    easy = feasible_batch(np.random.default_rng(5), *SHAPE, 4)
    probs = capped[:4] + [[x[k] for x in easy] for k in range(4)] + infeasible[:4]
    batch = [np.stack([pr[i] for pr in probs]) for i in range(6)]
    sol = jax.jit(jax.vmap(lambda *a: solve_qp(*a, backend="osqp")))(*batch)
    status, z = np.asarray(sol.status), np.asarray(sol.z)
    np.testing.assert_array_equal(status, [st.OK] * 8 + [st.INFEASIBLE] * 4)
    for k in range(8):
        assert _certified(z[k], probs[k]), k
