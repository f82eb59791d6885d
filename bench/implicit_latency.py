"""Per-call latency of implicit ASIF and implicit Simplex: 6 states (CWH docking-3d), 100-point backup trajectory.

Prints one JSON object: p50/p99 of ``rta.filter`` (numpy in/out) per filter,
and, as the baseline in the same run, explicit ASIF on the same system.
Medians over repeats.

    python bench/implicit_latency.py [--calls 1000] [--repeats 5] [--window 100]
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

from rta_service.zoo import get_scenario


def measure(f, xs, us, repeats):
    import time

    f.filter(xs[0], us[0], 1.0)
    p50s, p99s, inter = [], [], []
    for _ in range(repeats):
        f.reset()
        ts = []
        for x, u in zip(xs, us):
            t0 = time.perf_counter()
            r = f.filter(x, u, 1.0)
            ts.append(time.perf_counter() - t0)
            inter.append(r.intervening)
        ts = np.asarray(ts) * 1e6
        p50s.append(np.percentile(ts, 50))
        p99s.append(np.percentile(ts, 99))
    return {"p50_us": round(float(np.median(p50s)), 1), "p99_us": round(float(np.median(p99s)), 1),
            "intervention_rate": round(float(np.mean(inter)), 3)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--calls", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--window", type=int, default=100)
    args = ap.parse_args()
    sc = get_scenario("docking-3d")
    rng = np.random.default_rng(0)
    # states along a real closed-loop run (near the constraints, where the filter works hardest)
    from rta_service.sim import simulate_scan

    run = simulate_scan(sc, kind="explicit_asif", steps=args.calls)
    xs = np.asarray(run.xs)[:, 0, :] if np.asarray(run.xs).ndim == 3 else np.asarray(run.xs)
    xs = xs[: args.calls]
    us = np.clip(rng.normal(scale=0.7, size=(len(xs), 3)), -1, 1)
    out = {"system": "CWH docking-3d (n=6, m=3)", "backup_window": args.window, "calls": len(xs),
           "repeats": args.repeats, "jax": jax.__version__, "results": {}}
    for kind in ("implicit_asif", "implicit_simplex"):
        f = sc.make_filter(sc.agents[0], kind, backup_window=args.window)
        out["results"][kind] = measure(f, xs, us, args.repeats)
    out["results"]["explicit_asif (baseline)"] = measure(sc.make_filter(sc.agents[0], "explicit_asif"), xs, us,
                                                         args.repeats)
    out["target_implicit_asif_p50_le_1ms"] = out["results"]["implicit_asif"]["p50_us"] <= 1000.0
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
