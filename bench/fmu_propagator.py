"""Benchmark of the FMU propagator on the CWH FMU; prints one JSON object.

    python bench/fmu_propagator.py [--reps N] [--out FILE]

Measurements are functions ``name(ctx) -> dict`` registered in ``MEASUREMENTS``;
add one by writing a function and appending it. ``implicit_asif_per_call``
times docking-3d's implicit ASIF (100-step backup trajectory) per call with the
JAX propagator and with FMU trajectories (``propagator=FMUPropagator``). ``ctx`` holds the built FMU path, the propagator, the backup,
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


def _docking_filters(ctx):
    """Implicit ASIF on the docking-3d agent, backup window H: the JAX propagator vs FMU trajectories (one argument)."""
    from rta_service.fmu import CWH_INPUTS, CWH_STATE, FMUPropagator
    from rta_service.zoo import get_scenario

    if "docking" not in ctx:
        sc = get_scenario("docking-3d")
        prop = FMUPropagator(ctx["path"], state=CWH_STATE, inputs=CWH_INPUTS, parameters={"m": M, "n": N})
        ctx["docking"] = (sc, prop)
        ctx.setdefault("close", []).append(prop.close)
    return ctx["docking"]


def _time_filter(f, reps, states):
    u_des = np.array([-1.0, -1.0, -1.0])
    for x in states[:20]:
        f.filter(x, u_des, DT)
    ts = np.empty(reps)
    src = set()
    for i in range(reps):
        x = states[i % len(states)]
        t0 = time.perf_counter()
        r = f.filter(x, u_des, DT)
        ts[i] = time.perf_counter() - t0
        src.add(r.trajectory)
    return ts, sorted(src)


def implicit_asif_per_call(ctx) -> dict:
    """Per filter call (object form, host in/out) of docking-3d's implicit ASIF, 100-step backup trajectory.

    Same states, same filter options; only ``propagator=`` differs. States are
    taken along a docking approach so the QP is active on most calls.
    """
    sc, prop = _docking_filters(ctx)
    rng = np.random.default_rng(0)
    states = [np.concatenate([rng.uniform(100, 800, 3) * rng.choice([-1, 1], 3), rng.uniform(-1.0, 1.0, 3)])
              for _ in range(50)]
    reps = ctx["reps"]
    out = {"implicit_asif_backup_window": H, "implicit_asif_scenario": "docking-3d"}
    f_jax = sc.make_filter("deputy", "implicit_asif", backup_window=H)
    f_fmu = sc.make_filter("deputy", "implicit_asif", backup_window=H, propagator=prop)
    # interleave the two so load changes on the machine hit both alike
    tj, tf = [], []
    srcj, srcf = set(), set()
    for _ in range(5):
        a, sa = _time_filter(f_jax, max(1, reps // 5), states)
        b, sb = _time_filter(f_fmu, max(1, reps // 5), states)
        tj.append(a), tf.append(b), srcj.update(sa), srcf.update(sb)
    out["implicit_asif_jax_ms"] = {**_pct(np.concatenate(tj), 1e3), "trajectory": sorted(srcj)}
    out["implicit_asif_fmu_ms"] = {**_pct(np.concatenate(tf), 1e3), "trajectory": sorted(srcf)}
    out["implicit_asif_fmu_target_p50_ms"] = 2.0
    out["implicit_asif_fmu_meets_target"] = out["implicit_asif_fmu_ms"]["p50"] <= 2.0
    return out


MEASUREMENTS = [fmu_step, fmu_rollout, numpy_rollout, backup_call, implicit_asif_per_call]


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
        for close in ctx.get("close", []):
            close()
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
