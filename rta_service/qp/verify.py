"""Independent feasibility check applied to every QP answer before use."""

from __future__ import annotations

import numpy as np

import rta_service._x64  # noqa: F401
import jax
import jax.numpy as jnp

from rta_service import small


def _is_host(*xs) -> bool:
    return not any(isinstance(x, jax.Array) for x in xs)


def row_scale(A, b, z, xp=np):
    """Scale of the floating-point work in ``A z - b`` (per row): 1 + |b| + |A||z|."""
    b_fin = xp.where(xp.isfinite(b), xp.abs(b), 0.0)
    matvec = np.matmul if xp is np else small.matvec
    return 1.0 + b_fin + matvec(xp.abs(A), xp.abs(z))


def verify(sol_z, A, b, lb, ub, tol=1e-7):
    """True iff ``sol_z`` is finite and satisfies every row and bound within ``tol``.

    Row i holds if ``A_i z - b_i >= -tol * (1 + |b_i| + |A_i|·|z|)`` (rows with
    ``b_i = -inf`` are disabled; an enabled row whose scale overflows fails); bound j holds if
    ``lb_j - tol*(1+|lb_j|) <= z_j <= ub_j + tol*(1+|ub_j|)``.  NaN in ``b``,
    ``lb`` or ``ub`` makes the answer False.  Works on numpy (returns a numpy
    bool) and on jax arrays / tracers (returns a jax bool scalar, jittable).
    """
    xp = np if _is_host(sol_z, A, b, lb, ub) else jnp
    every, matvec = (np.all, np.matmul) if xp is np else (small.all_, small.matvec)
    z = xp.asarray(sol_z, dtype=xp.float64)
    A = xp.asarray(A, dtype=xp.float64).reshape(-1, z.shape[-1])
    b = xp.asarray(b, dtype=xp.float64).reshape(-1)
    lb = xp.asarray(lb, dtype=xp.float64)
    ub = xp.asarray(ub, dtype=xp.float64)
    z_ok = every(xp.isfinite(z)) & every(xp.isfinite(A))
    zs = xp.where(xp.isfinite(z), z, 0.0)
    As = xp.where(xp.isfinite(A), A, 0.0)
    res = matvec(As, zs) - b  # -inf rows: +inf residual (always hold); NaN b: NaN -> fails
    scale = row_scale(As, b, zs, xp)
    # an overflowing scale (|A|·|z| beyond the float range) would accept any residual
    rows_ok = every((res >= -tol * scale) & ((scale < xp.inf) | (b == -xp.inf)))
    lb_ok = every(zs >= lb - tol * (1.0 + xp.where(xp.isfinite(lb), xp.abs(lb), 0.0)))
    ub_ok = every(zs <= ub + tol * (1.0 + xp.where(xp.isfinite(ub), xp.abs(ub), 0.0)))
    return z_ok & rows_ok & lb_ok & ub_ok
