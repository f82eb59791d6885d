"""Random QPs for the QP tests and bench/qp_retry.py: feasible ones (degenerate on purpose), infeasible
ones with a certificate built in, and the independent references (quadprog; a KKT certificate where
quadprog refuses a degenerate problem; the feasibility check there is rta_service.qp.verify).

Every batch is drawn from the caller's generator in a fixed order, so a (seed, shape, index)
names one problem for good: the problems tests/test_qp_retry.py keeps are named that way."""

import numpy as np
import quadprog

from rta_service.qp import verify

# (nz, p): variables, rows
ALL_SHAPES = [(1, 0), (1, 3), (2, 0), (2, 5), (3, 6), (3, 10), (3, 16), (4, 8), (5, 12),
              (5, 30), (6, 20), (7, 4), (8, 15), (8, 30), (3, 1), (4, 25), (6, 2), (2, 30),
              (7, 18), (1, 12)]


def feasible_batch(rng, nz, p, n):
    """Random feasible problems: rows built around a feasible point z0, with
    disabled rows, infinite bounds, duplicate / scaled-duplicate rows and many
    rows tight at z0 (degenerate)."""
    P = rng.uniform(0.1, 10.0, (n, nz))
    q = rng.normal(0, 3.0, (n, nz))
    A = rng.normal(size=(n, p, nz))
    z0 = rng.normal(0, 1.0, (n, nz))
    lb = z0 - rng.uniform(0.05, 2.0, (n, nz))
    ub = z0 + rng.uniform(0.05, 2.0, (n, nz))
    lb[rng.random((n, nz)) < 0.3] = -np.inf
    ub[rng.random((n, nz)) < 0.3] = np.inf
    slack = rng.exponential(0.5, (n, p)) * (rng.random((n, p)) > 0.2)  # 20% tight at z0
    b = np.einsum("kij,kj->ki", A, z0) - slack
    if p >= 2:
        for k in range(n):
            if rng.random() < 0.4:  # duplicate row, or positively scaled copy
                i, j = rng.choice(p, 2, replace=False)
                c = rng.choice([1.0, rng.uniform(0.1, 5.0)])
                A[k, j] = c * A[k, i]
                b[k, j] = c * b[k, i]
    b[rng.random((n, p)) < 0.1] = -np.inf
    return P, q, A, b, lb, ub


def infeasible_batch(rng, nz, p, n):
    """Random infeasible problems (certificate built in): lb > ub, a row
    contradicting the box, a row pair a·z >= c, -a·z >= -c + δ, or a Farkas
    combination -(Σλ_i a_i)·z >= -Σλ_i b_i + δ; δ in [1e-3, 1]."""
    P, q, A, b, lb, ub = feasible_batch(rng, nz, max(p, 1), n)
    p = A.shape[1]
    for k in range(n):
        kind = rng.integers(4) if p >= 2 else rng.integers(2)
        delta = 10 ** rng.uniform(-3, 0)
        if kind == 0:
            j = rng.integers(nz)
            lb[k, j], ub[k, j] = (ub[k, j] if np.isfinite(ub[k, j]) else 1.0) + delta, lb[k, j] if np.isfinite(lb[k, j]) else 1.0
            if not lb[k, j] > ub[k, j]:
                lb[k, j] = ub[k, j] + delta
        elif kind == 1:
            lo = np.where(np.isfinite(lb[k]), lb[k], -3.0)
            hi = np.where(np.isfinite(ub[k]), ub[k], 3.0)
            lb[k], ub[k] = lo, hi
            a = A[k, 0]
            b[k, 0] = np.sum(np.maximum(a * lo, a * hi)) + delta
        elif kind == 2:
            i, j = rng.choice(p, 2, replace=False)
            b[k, i] = A[k, i] @ rng.normal(size=nz)
            A[k, j] = -A[k, i]
            b[k, j] = -b[k, i] + delta
        else:
            kk = min(p - 1, rng.integers(1, nz + 2))
            idx = rng.choice(p, kk + 1, replace=False)
            lam = rng.uniform(0.2, 2.0, kk)
            b[k, idx[:kk]] = np.where(np.isfinite(b[k, idx[:kk]]), b[k, idx[:kk]], 0.0)
            A[k, idx[kk]] = -(lam @ A[k, idx[:kk]])
            b[k, idx[kk]] = -(lam @ b[k, idx[:kk]]) + delta
    return P, q, A, b, lb, ub


def quadprog_solve(P, q, A, b, lb, ub):
    nz = q.shape[0]
    rows = [A[np.isfinite(b)]]
    rhs = [b[np.isfinite(b)]]
    fl, fu = np.isfinite(lb), np.isfinite(ub)
    rows += [np.eye(nz)[fl], -np.eye(nz)[fu]]
    rhs += [lb[fl], -ub[fu]]
    C = np.concatenate(rows, axis=0)
    d = np.concatenate(rhs)
    # quadprog can stumble on exactly duplicated rows: give it each half-space once
    nrm = np.linalg.norm(C, axis=1, keepdims=True)
    key = np.round(np.concatenate([C / nrm, d[:, None] / nrm], axis=1), 12)
    _, keep = np.unique(key, axis=0, return_index=True)
    C, d = C[np.sort(keep)], d[np.sort(keep)]
    if C.shape[0] == 0:
        return -q / P
    return quadprog.solve_qp(np.diag(P), -q, C.T.copy(), d, 0)[0]


def kkt_optimal(z, P, q, A, b, lb, ub, tol=1e-6):
    """Independent optimality certificate (for the rare degenerate problems
    quadprog refuses): z feasible and P z + q = Σ λ_i c_i over the constraints
    tight at z with λ >= 0 (non-negative least squares), which for a convex QP
    is sufficient."""
    from scipy.optimize import nnls

    nz = q.shape[0]
    C = np.concatenate([A[np.isfinite(b)], np.eye(nz)[np.isfinite(lb)], -np.eye(nz)[np.isfinite(ub)]])
    d = np.concatenate([b[np.isfinite(b)], lb[np.isfinite(lb)], -ub[np.isfinite(ub)]])
    tight = np.abs(C @ z - d) <= 1e-8 * (1 + np.abs(d) + np.abs(C) @ np.abs(z))
    g = P * z + q
    if not tight.any():
        return np.linalg.norm(g) <= tol
    _, res = nnls(C[tight].T, g)
    return bool(verify(z, A, b, lb, ub)) and res <= tol * (1 + np.linalg.norm(g))


def reference(prob):
    try:
        return quadprog_solve(*prob)
    except ValueError:  # degenerate problem quadprog cannot handle
        return None


def close(z, zr):
    return np.all(np.abs(z - zr) <= 1e-6 * (1.0 + np.abs(zr)))
