"""``solve_qp``: one entry point over the backends.

The ``"osqp"`` backend is OSQP followed, where its answer is not final, by one
exact solve with the dual active-set solver (:func:`solve_qp_jax`, whose answer
is verified by :func:`~rta_service.qp.verify.verify` before its status may be
``ok``). Not final: ``solver_failed`` (the iteration cap, an inaccurate solve),
``verify_failed`` (it said solved, a row or bound is violated) and
``infeasible`` (OSQP's certificate is an approximate one, to ``eps_prim_inf =
1e-4``: on slowly converging feasible problems it is sometimes wrong). Why:
ADMM converges linearly, slowly where the answer is a vertex of nearly parallel
rows (an ill-conditioned active set, e.g. barrier rows of neighbouring
trajectory points); at the 1e-9 tolerances the verification needs, it stops at
its cap on about 0.4 % of random feasible QPs with 15-30 rows, whatever the
scaling, rho adaptation or warm start (docs/safety.md, "The QP solvers"). A
non-finite problem is not solved again: that answer is final.
"""

from __future__ import annotations

import threading

import numpy as np

import rta_service._x64  # noqa: F401
import jax
import jax.numpy as jnp
from jax import lax

from rta_service import status as st
from rta_service.qp.jax_backend import solve_qp_jax
from rta_service.qp.osqp_backend import OSQPSolver
from rta_service.qp.types import QPSolution

_OSQP_KEYS = ("eps_abs", "eps_rel", "max_iter", "polishing", "verbose")
_cache: dict = {}
_lock = threading.Lock()


def _osqp_solver(nz: int, p: int, kw: dict) -> OSQPSolver:
    """One warm-started OSQPSolver per (shape, settings, thread)."""
    key = (nz, p, tuple(sorted(kw.items())), threading.get_ident())
    with _lock:
        s = _cache.get(key)
        if s is None:
            s = _cache[key] = OSQPSolver(nz, p, **kw)
    return s


def _solve_osqp_host(P, q, A, b, lb, ub, **kw) -> QPSolution:
    nz = np.shape(q)[-1]
    p = np.shape(A)[0]
    return _osqp_solver(nz, p, kw).solve(P, q, A, b, lb, ub)


def osqp_not_final(status):
    """Whether an OSQP status asks for the exact second solve (numpy or jax)."""
    return (status == st.SOLVER_FAILED) | (status == st.VERIFY_FAILED) | (status == st.INFEASIBLE)


def exact_iteration_cap(nz: int, p: int) -> int:
    """The active-set solver's cap in the second solve: a few changes per half-space (it needed at most 23
    on the problems OSQP failed on in tests/test_qp_retry.py; the cap only bounds a pathological cycle)."""
    return 10 + 3 * (p + 2 * nz)


def _exact(P, q, A, b, lb, ub, iterations) -> QPSolution:
    nz, p = q.shape[-1], A.shape[-2]
    ex = solve_qp_jax(P, q, A, b, lb, ub, max_iter=exact_iteration_cap(nz, p), check=True)
    return ex._replace(iterations=(ex.iterations + iterations).astype(jnp.int32))


def _exact_where_not_final(sol: QPSolution, *args) -> QPSolution:
    """In a trace: ``sol``, or the exact solve where OSQP's answer is not final. A ``while_loop`` of at most one
    pass rather than ``lax.cond``: under ``vmap`` a cond computes both branches for every member, the loop
    runs its body only when some member's answer is not final (and keeps the others' answers)."""

    def body(carry):
        _, s = carry
        return jnp.bool_(False), _exact(*args, s.iterations)

    return lax.while_loop(lambda carry: carry[0], body, (osqp_not_final(sol.status), sol))[1]


def solve_qp(P, q, A, b, lb, ub, backend: str = "jax", **kw) -> QPSolution:
    """Solve the QP with ``backend`` ("jax" or "osqp").

    ``"jax"``: :func:`solve_qp_jax` (kw: ``max_iter``, ``tol``).
    ``"osqp"``: a cached warm-started :class:`OSQPSolver` (kw: its settings), then the exact active-set
    solve where OSQP's answer is not final (module docstring; ``iterations`` counts both solvers').
    Called with numpy inputs outside a trace it returns numpy fields (the exact solver compiles for a
    shape the first time it is needed there); called with traced inputs (inside
    ``jax.jit``/``vmap``/``scan``) OSQP runs through ``jax.pure_callback`` (sequential under vmap, no
    gradients) and the exact solve is part of the compiled program.
    """
    if backend == "jax":
        return solve_qp_jax(P, q, A, b, lb, ub, **kw)
    if backend != "osqp":
        raise ValueError(f"unknown QP backend {backend!r} (expected 'jax' or 'osqp')")
    bad = set(kw) - set(_OSQP_KEYS)
    if bad:
        raise TypeError(f"unexpected OSQP settings: {sorted(bad)}")
    args = (P, q, A, b, lb, ub)
    if not any(isinstance(a, jax.core.Tracer) for a in args):
        args = tuple(np.asarray(a, np.float64) for a in args)
        sol = _solve_osqp_host(*args, **kw)
        if not osqp_not_final(int(sol.status)):
            return sol
        ex = _exact(*args, sol.iterations)
        return QPSolution(z=np.asarray(ex.z, np.float64), status=np.int32(ex.status),
                          active=np.asarray(ex.active, bool), iterations=np.int32(ex.iterations))

    nz = jnp.shape(q)[-1]
    p = jnp.shape(A)[-2]
    shapes = QPSolution(
        z=jax.ShapeDtypeStruct((nz,), jnp.float64),
        status=jax.ShapeDtypeStruct((), jnp.int32),
        active=jax.ShapeDtypeStruct((p,), jnp.bool_),
        iterations=jax.ShapeDtypeStruct((), jnp.int32),
    )

    def cb(*xs):
        sol = _solve_osqp_host(*(np.asarray(x, np.float64) for x in xs), **kw)
        return QPSolution(
            z=np.asarray(sol.z, np.float64), status=np.asarray(sol.status, np.int32),
            active=np.asarray(sol.active, bool), iterations=np.asarray(sol.iterations, np.int32),
        )

    args = tuple(jnp.asarray(a, jnp.float64) for a in args)
    sol = jax.pure_callback(cb, shapes, *args, vmap_method="sequential")
    return _exact_where_not_final(sol, *args)
