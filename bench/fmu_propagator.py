"""Benchmark of the FMU propagator on the CWH FMU; prints one JSON object.

    python bench/fmu_propagator.py [--reps N] [--out FILE]

Measurements are functions ``name(ctx) -> dict`` registered in ``MEASUREMENTS``;
add one (e.g. the implicit ASIF with the FMU propagator) by writing a function
and appending it. ``ctx`` holds the built FMU path, the propagator, the backup,
the exact discretisation (Ad, Bd), K and the repetition count.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import numpy as np

import rta_service._x64  # noqa: F401

M, N, DT, H = 12.0, 0.001027, 1.0, 100
X0 = np.array([-726.02371369, 468.57059501, -276.955184, 0.3, -0.2, 0.1])


def _pct(samples_s, scale):
    a = np.asarray(samples_s) * scale
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "n": int(a.size)}


def setup(reps: int) -> dict:
    import jax.numpy as jnp
    import scipy.linalg as sla

    from rta_service.backup import BackupController
    from rta_service.fmu import CWH_INPUTS, CWH_STATE, FMUPropagator, build_fmu

    A = np.zeros((6, 6))
    A[0:3, 3:6] = np.eye(3)
    A[3, 0], A[3, 4], A[4, 3], A[5, 2] = 3 * N * N, 2 * N, -2 * N, -N * N
    B = np.zeros((6, 3))
    B[3:, :] = np.eye(3) / M
    R = 1000.0 * np.eye(3)
    P = sla.solve_continuous_are(A, B, np.eye(6), R)
    K = np.linalg.solve(R, B.T @ P)
    aug = np.zeros((9, 9))
    aug[:6, :6], aug[:6, 6:] = A, B
    E = sla.expm(aug * DT)
    Kj = jnp.asarray(K)
    backup = BackupController.stateless(lambda x, p: jnp.clip(-Kj @ x, -1.0, 1.0), name="stop-lqr")
    path = build_fmu()
    prop = FMUPropagator(path, state=CWH_STATE, inputs=CWH_INPUTS, parameters={"m": M, "n": N})
    return {"path": path, "prop": prop, "backup": backup, "Ad": E[:6, :6], "Bd": E[:6, 6:], "K": K, "reps": reps}


def fmu_step(ctx) -> dict:
    prop, reps = ctx["prop"], ctx["reps"] * 10
    u = np.array([0.1, -0.2, 0.3])
    for _ in range(200):
        prop.step(X0, u, DT, None)
    ts = np.empty(reps)
    for i in range(reps):
        t0 = time.perf_counter()
        prop.step(X0, u, DT, None)
        ts[i] = time.perf_counter() - t0
    return {"fmu_step_us": _pct(ts, 1e6), "mode": prop.mode}


def fmu_rollout(ctx) -> dict:
    prop, backup, reps = ctx["prop"], ctx["backup"], ctx["reps"]
    for _ in range(10):
        tr = prop.rollout(X0, backup, (), H, DT, None)
    assert tr.ok
    ts = np.empty(reps)
    for i in range(reps):
        t0 = time.perf_counter()
        prop.rollout(X0, backup, (), H, DT, None)
        ts[i] = time.perf_counter() - t0
    return {f"fmu_rollout_{H}_ms": _pct(ts, 1e3)}


def numpy_rollout(ctx) -> dict:
    """Baseline: the same closed loop with the exact discretisation in numpy."""
    Ad, Bd, K, reps = ctx["Ad"], ctx["Bd"], ctx["K"], ctx["reps"]

    def run():
        xs = np.empty((H + 1, 6))
        us = np.empty((H, 3))
        xs[0] = X0
        x = X0
        for k in range(H):
            u = np.clip(-K @ x, -1.0, 1.0)
            us[k] = u
            x = Ad @ x + Bd @ u
            xs[k + 1] = x
        return xs, us

    for _ in range(10):
        run()
    ts = np.empty(reps)
    for i in range(reps):
        t0 = time.perf_counter()
        run()
        ts[i] = time.perf_counter() - t0
    return {f"numpy_exact_rollout_{H}_ms": _pct(ts, 1e3)}


def backup_call(ctx) -> dict:
    """The per-step cost of the jitted JAX backup on the host (part of the FMU rollout)."""
    from rta_service.fmu import jitted_backup

    bk, reps = jitted_backup(ctx["backup"]), ctx["reps"] * 10
    for _ in range(200):
        np.asarray(bk(X0, (), None)[0])
    ts = np.empty(reps)
    for i in range(reps):
        t0 = time.perf_counter()
        np.asarray(bk(X0, (), None)[0])
        ts[i] = time.perf_counter() - t0
    return {"jax_backup_call_us": _pct(ts, 1e6)}


MEASUREMENTS = [fmu_step, fmu_rollout, numpy_rollout, backup_call]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=300)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    ctx = setup(args.reps)
    result = {"python": sys.version.split()[0], "machine": platform.machine(), "fmu": str(ctx["path"]), "horizon_steps": H, "dt": DT}
    try:
        for fn in MEASUREMENTS:
            result.update(fn(ctx))
    finally:
        ctx["prop"].close()
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
