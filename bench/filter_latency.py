"""Per-call latency of ``rta.filter`` (numpy in/out): 6 states, 3 controls, 10 nonlinear constraints.

Prints one JSON object. Each QP backend is measured through the full object
interface; beside it, quadprog (the reference implementation's solver) on the
very same rows, both alone and as a host pipeline (jitted rows + quadprog),
which is how the published implementation is built.

    python bench/filter_latency.py [--calls 3000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

import rta_service as rta

N_ORB, MASS = 0.001027, 12.0


def cwh_deputy_filter(backend: str) -> rta.ExplicitASIF:
    A = np.zeros((6, 6))
    A[0:3, 3:6] = np.eye(3)
    A[3, 0], A[3, 4], A[4, 3], A[5, 2] = 3 * N_ORB**2, 2 * N_ORB, -2 * N_ORB, -(N_ORB**2)
    B = np.vstack([np.zeros((3, 3)), np.eye(3) / MASS])
    sys = rta.LinearSystem(A, B, u_min=-1.0, u_max=1.0)
    a_max = 1.0 / MASS - 3 * N_ORB**2 * 1000 - 2 * N_ORB * 2.0

    def norm(v):
        return jnp.sqrt(v @ v + 1e-5)

    def sphere(center, radius):
        c = jnp.asarray(center)

        def h(x, p):
            d = x[:3] - c
            r = norm(d)
            return jnp.sqrt(2 * a_max * jnp.maximum(r - radius, 0.0) + 1e-9) + d @ x[3:] / r

        return h

    cons = [rta.Constraint("chief", sphere([0, 0, 0], 10.0), alpha=(0.01, 0.001))]
    for k, c in enumerate([[200, 0, 0], [0, 200, 0], [0, 0, 200], [-150, -150, 0]]):
        cons.append(rta.Constraint(f"keep_out_{k}", sphere(c, 20.0), alpha=(0.01, 0.001)))
    cons.append(rta.Constraint("speed", lambda x, p: 0.2 + 4 * N_ORB * norm(x[:3]) - norm(x[3:]), alpha=(0.1, 0.1)))
    for k, axis in enumerate("xyz"):
        cons.append(rta.Constraint(f"v{axis}", lambda x, p, k=k: 4.0 - x[3 + k] ** 2, alpha=(0.1, 0.01)))
    # 800 − ‖r‖ alone has relative degree 2 (a filter refuses it at degree 1): the radial
    # velocity, looked 10 s ahead, puts the control into its first derivative
    cons.append(rta.Constraint("altitude", lambda x, p: 800.0 - norm(x[:3]) - 10.0 * (x[:3] @ x[3:]) / norm(x[:3]),
                               alpha=(0.01, 0.001)))
    return rta.ExplicitASIF(sys, cons, backend=backend)


def sample_states(rng, count):
    pos = rng.normal(size=(count, 3))
    pos *= rng.uniform(100, 600, (count, 1)) / np.linalg.norm(pos, axis=1, keepdims=True)
    vel = rng.normal(scale=0.3, size=(count, 3))
    return np.hstack([pos, vel]), rng.uniform(-1, 1, (count, 3))


def percentiles(ts):
    ts = np.asarray(ts) * 1e6
    return {"p50_us": round(float(np.percentile(ts, 50)), 2), "p99_us": round(float(np.percentile(ts, 99)), 2)}


def time_calls(fn, xs, us, repeats):
    fn(xs[0], us[0])
    runs = []
    for _ in range(repeats):
        ts = []
        for x, u in zip(xs, us):
            t0 = time.perf_counter()
            fn(x, u)
            ts.append(time.perf_counter() - t0)
        runs.append(percentiles(ts))
    # the median over repeats of each percentile
    return {k: float(np.median([r[k] for r in runs])) for k in runs[0]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--calls", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    xs, us = sample_states(rng, args.calls)
    out = {"system": "CWH deputy, n=6, m=3, 10 nonlinear constraints", "calls": args.calls, "repeats": args.repeats,
           "jax": jax.__version__, "machine": platform.machine(), "results": {}}
    intervened = {}
    for backend in ("jax", "osqp"):
        f = cwh_deputy_filter(backend)
        out["results"][f"rta.filter[{backend}]"] = time_calls(lambda x, u, f=f: f.filter(x, u, 1.0), xs, us, args.repeats)
        intervened[backend] = float(np.mean([f.filter(x, u, 1.0).intervening for x, u in zip(xs[:300], us[:300])]))

    import quadprog

    f = cwh_deputy_filter("jax")
    rows = jax.jit(lambda x: f.barrier_rows(f.init(), x, None)[:2])
    G = np.eye(3)
    C_bounds = np.hstack([np.eye(3), -np.eye(3)])
    b_bounds = np.concatenate([-np.ones(3), -np.ones(3)])
    cached = [tuple(np.asarray(a) for a in rows(x)) for x in xs]

    def quadprog_solve(A, b, u):
        return quadprog.solve_qp(G, u, np.hstack([A.T, C_bounds]), np.concatenate([b, b_bounds]), 0)[0]

    it = iter(range(10**9))

    def qp_only(x, u):
        A, b = cached[next(it) % len(cached)]
        try:
            quadprog_solve(A, b, u)
        except ValueError:
            pass

    def pipeline(x, u):
        A, b = (np.asarray(a) for a in rows(x))
        try:
            return quadprog_solve(A, b, u)
        except ValueError:
            return None

    out["results"]["quadprog_solve_only"] = time_calls(qp_only, xs, us, args.repeats)
    out["results"]["jitted_rows_plus_quadprog"] = time_calls(pipeline, xs, us, args.repeats)
    out["intervention_rate"] = intervened
    best = min(("rta.filter[jax]", "rta.filter[osqp]"), key=lambda k: out["results"][k]["p50_us"])
    out["best_backend"] = best
    out["target_p50_le_30us"] = out["results"][best]["p50_us"] <= 30.0
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
