"""``solve_qp``: one entry point over the backends."""

from __future__ import annotations

import threading

import numpy as np

import rta_service._x64  # noqa: F401
import jax
import jax.numpy as jnp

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


def solve_qp(P, q, A, b, lb, ub, backend: str = "jax", **kw) -> QPSolution:
    """Solve the QP with ``backend`` ("jax" or "osqp").

    ``"jax"``: :func:`solve_qp_jax` (kw: ``max_iter``, ``tol``).
    ``"osqp"``: a cached warm-started :class:`OSQPSolver` (kw: its settings).
    Called with numpy inputs outside a trace it returns numpy fields; called
    with traced inputs (inside ``jax.jit``/``vmap``/``scan``) it goes through
    ``jax.pure_callback`` (sequential under vmap, no gradients).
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
        return _solve_osqp_host(*(np.asarray(a, np.float64) for a in args), **kw)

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
    return jax.pure_callback(cb, shapes, *args, vmap_method="sequential")
