"""Benchmark the QP backends on safety-filter-like problems; prints one JSON object.

Problem: nz = 3, 10 rows + 6 finite bounds (box |u| <= 1), P = 1 (min ‖u − u_des‖²),
rows a·u >= b built around a feasible point (exponential slacks), u_des uniform
in [-1.5, 1.5]^3 (so bounds and rows are often active).

Timings (µs), medians over repeats:
- jax_single_jit: one jitted ``solve_qp_jax`` call, numpy in, numpy z/status out.
- jax_scan_vmap5_per_step: ``vmap`` over 5 problems inside a jitted
  ``lax.scan`` of 2000 steps; per-step time = total / 2000 (p50/p99 over repeats
  of the whole scan); ``..._per_qp`` divides by 5.
- osqp_warm: ``OSQPSolver.solve`` (warm-started, setup reused, polishing on).
- quadprog: ``quadprog.solve_qp`` on prebuilt matrices (the exact reference).
- qpax (candidate pure-JAX interior point), same scan/vmap layout, float64.
Usage: python bench/qp_solvers.py [--quick]
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

import rta_service._x64  # noqa: F401
import jax
import jax.numpy as jnp

from rta_service import status as st
from rta_service.qp import OSQPSolver, solve_qp_jax, verify

NZ, P_ROWS, T, B = 3, 10, 2000, 5


def make_problems(rng, shape):
    P = np.ones(shape + (NZ,))
    q = -rng.uniform(-1.5, 1.5, shape + (NZ,))
    A = rng.normal(size=shape + (P_ROWS, NZ))
    u0 = rng.uniform(-0.5, 0.5, shape + (NZ,))
    b = np.einsum("...ij,...j->...i", A, u0) - rng.exponential(1.0, shape + (P_ROWS,))
    lb = -np.ones(shape + (NZ,))
    ub = np.ones(shape + (NZ,))
    return P, q, A, b, lb, ub


def pct(ts):
    ts = np.asarray(ts) * 1e6
    return float(np.percentile(ts, 50)), float(np.percentile(ts, 99))


def time_calls(fn, probs, repeats=3):
    p50s, p99s = [], []
    for _ in range(repeats):
        ts = []
        for pr in probs:
            t0 = time.perf_counter()
            fn(pr)
            ts.append(time.perf_counter() - t0)
        a, b_ = pct(ts)
        p50s.append(a)
        p99s.append(b_)
    return {"p50_us": round(float(np.median(p50s)), 2), "p99_us": round(float(np.median(p99s)), 2)}


def time_scan(step_solver, data, repeats):
    @jax.jit
    def sim(*xs):
        def step(c, x):
            z, stat = jax.vmap(step_solver)(*x)
            return c + jnp.sum(z), (z, stat)

        return jax.lax.scan(step, jnp.float64(0.0), xs)

    xs = tuple(jnp.asarray(x) for x in data)
    out = jax.block_until_ready(sim(*xs))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(sim(*xs))
        ts.append((time.perf_counter() - t0) / T)
    p50, p99 = pct(ts)
    return {"p50_us": round(p50, 2), "p99_us": round(p99, 2), "per_qp_p50_us": round(p50 / B, 3),
            "total_ms_p50": round(p50 * T / 1e3, 2)}, out[1]


def qpax_solver():
    import qpax

    def solve(P, q, A, b, lb, ub):
        G = jnp.concatenate([-A, jnp.eye(NZ), -jnp.eye(NZ)])
        h = jnp.concatenate([-b, ub, -lb])
        x, s, z, y, conv, it = qpax.solve_qp(jnp.diag(P), q, jnp.zeros((0, NZ)), jnp.zeros(0), G, h,
                                             solver_tol=1e-9, max_iter=50)
        ok = (conv > 0) & jnp.all(jnp.isfinite(x))
        return x, jnp.where(ok, st.OK, st.SOLVER_FAILED)

    return solve


def main(quick=False):
    rng = np.random.default_rng(2024)
    n_single = 300 if quick else 2000
    reps = 5 if quick else 15
    single = make_problems(rng, (n_single,))
    probs = [tuple(x[k] for x in single) for k in range(n_single)]
    data = make_problems(rng, (T, B))
    out = {"problem": {"nz": NZ, "rows": P_ROWS, "bounds": 2 * NZ, "steps": T, "agents": B},
           "device": str(jax.devices()[0]), "jax": jax.__version__}

    f = solve_qp_jax
    jax.block_until_ready(f(*probs[0]))

    def jax_host(pr):
        s = f(*pr)
        return np.asarray(s.z), int(s.status)

    out["jax_single_jit"] = time_calls(jax_host, probs)

    def ours(*a):
        s = solve_qp_jax(*a)
        return s.z, s.status

    res, (zs, stats) = time_scan(ours, data, reps)
    stats = np.asarray(stats)
    res["status_counts"] = {str(k): int(v) for k, v in zip(*np.unique(stats, return_counts=True))}
    out["jax_scan_vmap5_per_step"] = res

    osqp = OSQPSolver(NZ, P_ROWS)
    osqp.solve(*probs[0])
    out["osqp_warm"] = time_calls(lambda pr: osqp.solve(*pr), probs)

    import quadprog

    qp_in = []
    for P, q, A, b, lb, ub in probs:
        C = np.concatenate([A, np.eye(NZ), -np.eye(NZ)]).T.copy()
        qp_in.append((np.diag(P), -q, C, np.concatenate([b, lb, -ub])))
    out["quadprog"] = time_calls(lambda a: quadprog.solve_qp(*a, 0), qp_in)

    # accuracy of ours vs quadprog on the scan problems
    zs = np.asarray(zs)
    err = 0.0
    for t in range(0, T, 10 if quick else 1):
        for k in range(B):
            P, q, A, b, lb, ub = (x[t, k] for x in data)
            C = np.concatenate([A, np.eye(NZ), -np.eye(NZ)]).T.copy()
            zr = quadprog.solve_qp(np.diag(P), -q, C, np.concatenate([b, lb, -ub]), 0)[0]
            err = max(err, float(np.max(np.abs(zs[t, k] - zr))))
    out["jax_scan_vmap5_per_step"]["max_abs_err_vs_quadprog"] = err

    try:
        qs = qpax_solver()
        res, (zq, sq) = time_scan(qs, data, max(3, reps // 3))
        zq, sq = np.asarray(zq), np.asarray(sq)
        ok = sq == st.OK
        res["not_converged"] = int((~ok).sum())
        res["max_abs_err_vs_ours"] = float(np.nanmax(np.abs(zq - zs)))
        res["verify_fail"] = int(sum(not verify(zq[t, k], data[2][t, k], data[3][t, k], data[4][t, k], data[5][t, k])
                                     for t in range(0, T, 10) for k in range(B)))
        out["qpax_scan_vmap5_per_step"] = res
        qj = jax.jit(qs)
        jax.block_until_ready(qj(*probs[0]))
        out["qpax_single_jit"] = time_calls(lambda pr: np.asarray(qj(*pr)[0]), probs[: min(500, n_single)], 1)
    except Exception as e:  # pragma: no cover
        out["qpax_scan_vmap5_per_step"] = {"error": repr(e)}
    print(json.dumps(out))


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
