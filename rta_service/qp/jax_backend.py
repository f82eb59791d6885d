"""Pure-JAX dual active-set QP solver (Goldfarb–Idnani) for a diagonal Hessian.

Method (Goldfarb & Idnani 1983, the algorithm inside ``quadprog``):

* substitute ``y = sqrt(P) z`` so the Hessian is the identity; every row and
  bound becomes a unit-norm half-space ``n_i · y >= d_i``;
* start at the unconstrained minimiser ``y = -q / sqrt(P)`` with an empty
  active set (always dual feasible);
* repeatedly pick the most violated half-space ``p`` and move along the
  primal direction ``J2 J2ᵀ n_p`` (projection onto the null space of the
  active normals) while the dual multipliers change by ``-R⁻¹ J1ᵀ n_p``;
  a full step adds ``p``, a partial step drops the active constraint whose
  multiplier reaches zero first;
* if ``n_p`` lies in the span of the active normals and no multiplier can
  decrease, the problem is primal infeasible (no dual step direction).

``N = J R`` (QR of the active normals) is kept up to date with Givens
rotations; all loops over ``nz`` are unrolled (``nz`` is static and small),
the outer loop is a ``lax.while_loop`` over fixed-shape state with masks, so
the solver is jittable, vmappable and usable inside ``lax.scan``.  The active
set stays linearly independent by construction, so duplicate or dependent
rows are handled (a dependent row is either already satisfied or forces a
drop / an infeasibility certificate).  Bounds are ordinary constraints here.
"""

from __future__ import annotations

import functools

import rta_service._x64  # noqa: F401
import jax
import jax.numpy as jnp
from jax import lax

from rta_service import small
from rta_service import status as st
from rta_service.qp import kkt
from rta_service.qp.types import QPSolution
from rta_service.qp.verify import row_scale, verify

_DEP_TOL = 1e-20  # |J2ᵀ n_p|² below this: n_p is in the span of the active normals
_R_TOL = 1e-12  # dual direction components below this are treated as zero
_ACTIVE_TOL = 1e-7  # residual tolerance (verify's scale) used for QPSolution.active


@functools.partial(jax.jit, static_argnames=("max_iter", "tol", "check"))
def solve_qp_jax(P, q, A, b, lb, ub, *, max_iter: int = 50, tol: float = 1e-9, check: bool = True) -> QPSolution:
    """Solve ``min ½zᵀdiag(P)z + qᵀz  s.t.  A z >= b, lb <= z <= ub`` exactly (active set).

    Pure JAX, float64; jittable, vmappable, usable inside ``lax.scan``.
    ``tol`` is the violation tolerance on unit-normalised rows in the scaled
    space (relative to ``1 + |d|``); ``max_iter`` caps active-set changes
    (adds + drops + the final optimality check). ``check=False`` skips the
    final :func:`verify` (status ``verify_failed``) for callers that verify
    the answer themselves, as the safety QP does.

    Differentiable (``jax.grad``, ``jax.vjp``, ``jax.jvp``) in all six inputs
    through the final active set's KKT system (:mod:`rta_service.qp.kkt`,
    docs/differentiable.md); the forward computation is this solver's, unchanged.
    """
    f64 = jnp.float64
    q = jnp.asarray(q, f64)
    nz = q.shape[-1]
    args = (jnp.asarray(P, f64), q, jnp.asarray(A, f64).reshape(-1, nz), jnp.asarray(b, f64).reshape(-1),
            jnp.asarray(lb, f64), jnp.asarray(ub, f64))
    return kkt.differentiable(solve_with_active_set, max_iter, tol, check, *args)


def solve_with_active_set(P, q, A, b, lb, ub, max_iter: int, tol: float, check: bool):
    """``(QPSolution, act)``: the solve, and the solver's final active set over all ``p + 2·nz`` half-spaces
    (rows of ``A``, then ``z ≥ lb``, then ``z ≤ ub``; linearly independent by construction)."""
    f64 = jnp.float64
    nz = q.shape[-1]
    p = A.shape[0]
    m = p + 2 * nz

    finite = small.all_finite(P, q, A) & ~small.any_(jnp.isnan(b)) & ~small.any_(jnp.isnan(lb)) & ~small.any_(jnp.isnan(ub))
    p_pos = small.all_(P > 0)
    Ps = jnp.where(jnp.isfinite(P) & (P > 0), P, 1.0)
    qs = jnp.where(jnp.isfinite(q), q, 0.0)
    As = jnp.where(jnp.isfinite(A), A, 0.0)
    eye = jnp.eye(nz, dtype=f64)
    C = jnp.concatenate([As, eye, -eye], axis=0)
    d = jnp.concatenate([b, lb, -ub])
    d = jnp.where(jnp.isnan(d), -jnp.inf, d)

    sq = jnp.sqrt(Ps)
    Ct = C / sq[None, :]
    nrm = jnp.sqrt(small.sum_(Ct * Ct))
    zero_row = nrm == 0
    bad_row = (d == jnp.inf) | (zero_row & (d > 0))  # 0 >= d > 0, or A z >= +inf
    enabled = (d > -jnp.inf) & ~zero_row
    pre_infeasible = small.any_(bad_row) | small.any_(lb > ub)
    # A row whose norm overflows (entries beyond ~1e154) would be normalised to zero and silently
    # dropped, and an unconstrained minimiser that overflows (huge q, tiny P) means nothing:
    # both are reported as non-finite numerics.
    finite = finite & small.all_(jnp.isfinite(nrm) | (d == -jnp.inf)) & small.all_(jnp.isfinite(-qs / sq))
    snrm = jnp.where(zero_row, 1.0, nrm)
    N = Ct / snrm[:, None]
    dn = jnp.where(enabled, d / snrm, 0.0)
    dscale = 1.0 + jnp.abs(dn)
    x0 = -qs / sq

    rowid = jnp.arange(m)
    start_done = ~finite | ~p_pos | pre_infeasible
    start_status = jnp.where(
        ~finite, st.NONFINITE, jnp.where(~p_pos, st.SOLVER_FAILED, jnp.where(pre_infeasible, st.INFEASIBLE, st.OK))
    ).astype(jnp.int32)
    # The unconstrained minimiser is often already feasible (a filter that does not
    # intervene): test it here, so the loop body (dozens of kernels) never runs.
    feasible0 = small.all_(jnp.where(enabled, (small.matvec(N, x0) - dn) / dscale, jnp.inf) >= -tol)

    init = dict(
        it=jnp.where(feasible0 & ~start_done, 1, 0).astype(jnp.int32),
        x=x0,
        Np=jnp.zeros((m, nz), f64),  # rows: pseudo-inverse of the active normals (zero for inactive)
        act=jnp.zeros((m,), bool),
        u=jnp.zeros((m,), f64),
        pidx=jnp.int32(-1),
        done=start_done | feasible0,
        status=start_status,
    )

    def cond(s):
        return (~s["done"]) & (s["it"] < max_iter)

    def body(s):
        x, Np, act, u = s["x"], s["Np"], s["act"], s["u"]
        sraw = small.matvec(N, x) - dn
        score = jnp.where(enabled & ~act, sraw / dscale, jnp.inf)
        kmin = small.argmin(score)
        need_pick = s["pidx"] < 0
        optimal = need_pick & (score[kmin] >= -tol)
        pidx = jnp.where(need_pick, kmin, s["pidx"])
        e_p = rowid == pidx

        n_p = N[pidx]
        s_p = sraw[pidx]
        r = small.matvec(Np, n_p)  # dual direction (zero off the active set)
        z = n_p - small.vecmat(r, N)  # primal direction: n_p projected off the active normals
        zz = small.dot(z, z)
        dep = zz <= _DEP_TOL
        t2 = jnp.where(dep, jnp.inf, jnp.maximum(-s_p, 0.0) / jnp.where(dep, 1.0, zz))
        cand = act & (r > _R_TOL)
        ratio = jnp.where(cand, jnp.maximum(u, 0.0) / jnp.where(cand, r, 1.0), jnp.inf)
        k = small.argmin(ratio)
        t1 = ratio[k]
        t = jnp.minimum(t1, t2)
        infeas = (~optimal) & jnp.isinf(t)
        move = ~(optimal | infeas)
        do_add = move & (t2 <= t1)
        do_drop = move & (t1 < t2)
        tt = jnp.where(move, t, 0.0)

        x = x + jnp.where(dep, 0.0, tt) * z
        u = jnp.where(act | e_p, u - tt * r + jnp.where(e_p, tt, 0.0), 0.0)
        e_k = rowid == k
        # add p:  N+ <- N+ + (e_p - r) wᵀ with w = z/|z|²
        w = z / jnp.where(dep, 1.0, zz)
        # drop k: N+_i <- N+_i - (N+_i·g / g·g) g with g = N+_k (row k becomes 0)
        g = Np[k]
        gg = small.dot(g, g)
        coef = small.matvec(Np, g) / jnp.where(gg > 0, gg, 1.0)
        coef = jnp.where(e_k, 1.0, coef)
        a_vec = jnp.where(do_add, e_p.astype(f64) - r, jnp.where(do_drop, -coef, 0.0))
        b_vec = jnp.where(do_add, w, g)
        Np = Np + a_vec[:, None] * b_vec[None, :]
        act = jnp.where(do_add, act | e_p, jnp.where(do_drop, act & ~e_k, act))
        u = jnp.where(do_drop & e_k, 0.0, u)
        status = jnp.where(optimal, st.OK, jnp.where(infeas, st.INFEASIBLE, s["status"])).astype(jnp.int32)
        return dict(
            it=s["it"] + 1, x=x, Np=Np, act=act, u=u,
            pidx=jnp.where(do_add | optimal | infeas, -1, pidx).astype(jnp.int32),
            done=optimal | infeas, status=status,
        )

    out = lax.while_loop(cond, body, init)
    zsol = out["x"] / sq
    status = jnp.where(out["done"] | start_done, out["status"], st.SOLVER_FAILED)
    status = jnp.where(finite, status, st.NONFINITE)
    z_fin = small.all_(jnp.isfinite(zsol))
    status = jnp.where((status == st.OK) & ~z_fin, st.NONFINITE, status)
    if check:
        ok_v = verify(zsol, As, b, lb, ub)
        status = jnp.where((status == st.OK) & ~ok_v, st.VERIFY_FAILED, status)
    status = status.astype(jnp.int32)

    slot_pos = (out["act"] & (out["u"] > 0))[:p]
    zf = jnp.where(jnp.isfinite(zsol), zsol, 0.0)
    near = jnp.abs(small.matvec(As, zf) - b) <= _ACTIVE_TOL * row_scale(As, b, zf, jnp)
    active = slot_pos | (near & (b > -jnp.inf))
    return QPSolution(z=zsol, status=status, active=active, iterations=out["it"].astype(jnp.int32)), out["act"]
