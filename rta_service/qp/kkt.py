"""Derivatives of a QP's answer by implicit differentiation of its active set's KKT system.

At an answer ``z`` with the solver's final active set ``𝒜`` (rows ``C_i z ≥ d_i``
of ``C = [A; I; −I]``, ``d = [b; lb; −ub]``) and multipliers ``λ``, the KKT
conditions are the equations

    diag(P) z + q − Cᵀ (a ⊙ λ) = 0
    a ⊙ (C z − d) + (1 − a) ⊙ λ = 0           (a = 1 on 𝒜, 0 elsewhere)

of size ``nz + p + 2·nz``: every half-space has a row, the inactive ones just
say ``λ_i = 0``, so the shapes are static (jit, vmap). Their Jacobian ``J`` in
``(z, λ)`` is invertible when the active normals are linearly independent,
which the dual active-set solver keeps by construction. The implicit function
theorem then gives the tangent of ``z`` as one linear solve with ``J``:

    J [dz; dλ] = [−dP ⊙ z − dq + dCᵀ (a ⊙ λ);  a ⊙ (dd − dC z)]

This is a ``jax.custom_jvp`` rule; being linear in the input tangents, JAX
transposes it for ``jax.grad`` / ``jax.vjp`` (a solve with ``Jᵀ``), so both
modes work (forward mode matters: the implicit filters take ``jax.jacfwd`` of a
backup's closed loop, and a backup may solve a QP). The forward computation is
the solver's, untouched.

Where the derivative does not exist it is a choice, documented in
docs/differentiable.md: at a point where the active set changes (a row active
with a zero multiplier, or about to become active) this is the derivative of
the one active set the solver ended with, a one-sided derivative; an answer
that is not OK (infeasible, failed, non-finite) has a zero tangent, as does
one whose KKT matrix is singular (the multipliers ``λ`` come out non-finite).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

import rta_service._x64  # noqa: F401
from rta_service import status as st
from rta_service.qp.types import QPSolution


def _stacked(A, b, lb, ub):
    """``(C, d)``: every half-space ``C_i z ≥ d_i`` in the solver's order (rows, lower bounds, upper bounds)."""
    nz = A.shape[-1]
    eye = jnp.eye(nz, dtype=jnp.float64)
    return jnp.concatenate([A, eye, -eye], axis=0), jnp.concatenate([b, lb, -ub])


def kkt_matrix(P, C, act):
    """``J``, the Jacobian of the KKT equations in ``(z, λ)`` (see the module docstring); ``act``: bool per half-space."""
    a = act.astype(jnp.float64)
    nz, m = C.shape[1], C.shape[0]
    top = jnp.concatenate([jnp.diag(P), -C.T * a[None, :]], axis=1)
    bottom = jnp.concatenate([a[:, None] * C, jnp.diag(1.0 - a)], axis=1)
    return jnp.concatenate([top, bottom], axis=0).reshape(nz + m, nz + m)


def multipliers(P, q, C, d, act):
    """``(λ, usable)``: the active set's multipliers from the KKT system, and whether ``J`` gave finite ones."""
    nz = C.shape[1]
    a = act.astype(jnp.float64)
    Pf = jnp.where(jnp.isfinite(P) & (P > 0), P, 1.0)
    Cf = jnp.where(jnp.isfinite(C), C, 0.0)
    J = kkt_matrix(Pf, Cf, act)
    rhs = jnp.concatenate([-jnp.where(jnp.isfinite(q), q, 0.0), a * jnp.where(act & jnp.isfinite(d), d, 0.0)])
    sol = jnp.linalg.solve(J, rhs)
    return sol[nz:], jnp.all(jnp.isfinite(sol)), Pf, Cf, J


def answer_tangent(primals, tangents, sol: QPSolution, act):
    """``dz``: the tangent of the answer ``sol.z`` along the input tangents (zero where it is not defined)."""
    P, q, A, b, lb, ub = primals
    dP, dq, dA, db, dlb, dub = tangents
    nz = q.shape[-1]
    C, d = _stacked(A, b, lb, ub)
    dC = jnp.concatenate([dA, jnp.zeros((2 * nz, nz), jnp.float64)], axis=0)
    dd = jnp.concatenate([db, dlb, -dub])
    lam, usable, Pf, Cf, J = multipliers(P, q, C, d, act)
    z = jnp.where(jnp.isfinite(sol.z), sol.z, 0.0)
    defined = (sol.status == st.OK) & jnp.all(jnp.isfinite(sol.z)) & usable
    # An undefined point solves with the identity instead: a singular J would put NaN into the
    # transposed solve (jax.grad) even where the mask below zeroes the tangent.
    J = jnp.where(defined, J, jnp.eye(J.shape[0], dtype=jnp.float64))
    a = act.astype(jnp.float64)
    lam_a = jnp.where(defined & act, lam, 0.0)
    rhs = jnp.concatenate([
        -dP * z - dq + dC.T @ lam_a,
        a * (jnp.where(act, dd, 0.0) - jnp.where(act[:, None], dC, 0.0) @ z),
    ])
    dz = jnp.linalg.solve(J, rhs)[:nz]
    return jnp.where(defined, dz, 0.0)


def _zero_tangent(x):
    return np.zeros(np.shape(x), dtype=jax.dtypes.float0)


def differentiable(solve, max_iter: int, tol: float, check: bool, P, q, A, b, lb, ub) -> QPSolution:
    """``solve(P, q, A, b, lb, ub, max_iter, tol, check) -> (QPSolution, act)`` with the KKT tangent rule."""
    return _qp(solve, max_iter, tol, check, P, q, A, b, lb, ub)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2, 3))
def _qp(solve, max_iter, tol, check, P, q, A, b, lb, ub):
    return solve(P, q, A, b, lb, ub, max_iter, tol, check)[0]


@_qp.defjvp
def _qp_jvp(solve, max_iter, tol, check, primals, tangents):
    sol, act = solve(*primals, max_iter, tol, check)
    dz = answer_tangent(primals, tangents, sol, act)
    zeros = QPSolution(z=dz, status=_zero_tangent(sol.status), active=_zero_tangent(sol.active),
                       iterations=_zero_tangent(sol.iterations))
    return sol, zeros
