"""Episodes per second of ``verify`` (``simulate_batch``) against the number of JAX devices; one JSON object.

Every device count runs the same episodes (``batch`` per device per program call) and must give the
one-device statistics bit for bit (``identical``). On a CPU the devices are XLA's forced host devices
(``--xla_force_host_platform_device_count``, set here before JAX starts when XLA_FLAGS does not set it):
they share the machine's cores, so this measures the sharding's overhead there, not a speed-up; on several
GPUs each device is a GPU.

    python bench/verify_scaling.py [--scenario integrator-1d] [--devices 1,2,4] [--samples 64] [--steps 200]
"""

from __future__ import annotations

import argparse
import json
import os
import platform


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="integrator-1d")
    ap.add_argument("--kind", default="explicit_asif")
    ap.add_argument("--devices", default="1,2,4", help="device counts, comma-separated")
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--batch", type=int, default=8, help="episodes per device per call")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per device count (the best is kept)")
    args = ap.parse_args()
    counts = [int(v) for v in args.devices.split(",")]
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   f" --xla_force_host_platform_device_count={max(counts)}").strip()

    import jax
    import numpy as np

    from rta_service.sim import simulate_batch
    from rta_service.sim.cli import sample_safe
    from rta_service.zoo import get_scenario

    if max(counts) > jax.device_count():
        raise SystemExit(f"asked for {max(counts)} devices, JAX has {jax.device_count()}")
    sc = get_scenario(args.scenario)
    x0s, _ = sample_safe(sc, args.kind, args.samples, 0)
    rows, first = [], None
    for d in counts:
        best = None
        for _ in range(args.repeats):
            st = simulate_batch(sc, x0s, kind=args.kind, steps=args.steps, batch=args.batch, devices=d)
            best = st if best is None or st["run_s"] < best["run_s"] else best
        stats = {k: v for k, v in best.items() if isinstance(v, np.ndarray)}
        first = stats if first is None else first
        rows.append({
            "devices": d, "episodes": args.samples, "run_s": round(best["run_s"], 4),
            "compile_s": round(best["compile_s"], 2), "episodes_per_s": round(args.samples / best["run_s"], 1),
            "identical_to_1": all(np.array_equal(first[k], stats[k]) for k in first),
        })
    print(json.dumps({
        "scenario": args.scenario, "kind": args.kind, "steps": args.steps, "batch_per_device": args.batch,
        "platform": jax.devices()[0].platform, "device_kind": jax.devices()[0].device_kind,
        "host_cpus": os.cpu_count(), "machine": platform.machine(), "results": rows,
    }, indent=2))


if __name__ == "__main__":
    main()
