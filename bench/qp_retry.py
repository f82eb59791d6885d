"""The ``"osqp"`` backend's failure rate and solve time, this checkout against another git revision.

Problems: ``tests/qp_problems.py``'s random feasible QPs (degenerate on purpose: rows tight at a
feasible point, duplicated rows, disabled rows, infinite bounds), ``--per-shape`` per shape for every
shape with 15 or more rows, drawn per ``--seeds`` in the tests' order. Each problem is solved by
``solve_qp(..., backend="osqp")`` on the host (numpy in, numpy out; each side's cached warm-started
OSQP per shape, as a filter's calls are) of both versions in one process, alternately (who goes first
alternates), so both sides see the same machine load. The baseline's package is imported as
``rta_base`` (``bench/filter_ab.py``). Every shape's exact solver is compiled before the timing.

Prints one JSON object: per side, the problems whose status is not ``ok`` (all are feasible), the
statuses, ``ok`` answers that differ from quadprog's by more than 1e-6 relative or, where quadprog
refuses a degenerate problem, lack a KKT certificate (``wrong``), and the
solve time p50/p99/max in µs; the load average before and after.

    python bench/qp_retry.py --baseline 06948fc [--seeds 999 1000 1001] [--per-shape 1000]
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the QP tests' problem generator and references
sys.path.insert(0, str(ROOT / "bench"))

from rta_service.qp import solve_qp  # noqa: E402
from rta_service import status as st  # noqa: E402
from filter_ab import import_baseline  # noqa: E402
from qp_problems import ALL_SHAPES, close, feasible_batch, infeasible_batch, kkt_optimal, reference  # noqa: E402


def summary(statuses, times, wrong):
    ts = np.asarray(times) * 1e6
    bad = sum(1 for s in statuses if s != st.OK)
    return {
        "problems": len(statuses),
        "not_ok": bad,
        "not_ok_percent": round(100.0 * bad / len(statuses), 3),
        "statuses": {st.STATUS_NAMES[k]: v for k, v in sorted(Counter(statuses).items())},
        "wrong": wrong,
        "p50_us": round(float(np.percentile(ts, 50)), 1),
        "p99_us": round(float(np.percentile(ts, 99)), 1),
        "max_us": round(float(ts.max()), 1),
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--baseline", required=True, help="git revision to compare against (e.g. 06948fc)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[999, 1000, 1001])
    ap.add_argument("--per-shape", type=int, default=1000)
    a = ap.parse_args(argv)
    shapes = [s for s in ALL_SHAPES if s[1] >= 15]
    out = {"shapes": shapes, "seeds": a.seeds, "per_shape": a.per_shape, "load_before": os.getloadavg()}
    with tempfile.TemporaryDirectory() as tmp:
        base = import_baseline(a.baseline, Path(tmp))
        sides = {"baseline": importlib.import_module(f"{base.__name__}.qp").solve_qp, "this": solve_qp}
        for solve in sides.values():  # compile every shape's exact solver (an infeasible problem needs it)
            for nz, p in shapes:
                solve(*[x[0] for x in infeasible_batch(np.random.default_rng(0), nz, p, 1)], backend="osqp")
        statuses = {name: [] for name in sides}
        times = {name: [] for name in sides}
        wrong = dict.fromkeys(sides, 0)
        order = list(sides)
        for seed in a.seeds:
            rng = np.random.default_rng(seed)
            for nz, p in ALL_SHAPES:
                data = feasible_batch(rng, nz, p, a.per_shape)
                if (nz, p) not in shapes:
                    continue
                for k in range(a.per_shape):
                    prob = [x[k] for x in data]
                    zr = False  # quadprog's answer once asked (None: it refuses this degenerate problem)
                    for name in order if k % 2 == 0 else order[::-1]:
                        t0 = time.perf_counter()
                        sol = sides[name](*prob, backend="osqp")
                        times[name].append(time.perf_counter() - t0)
                        statuses[name].append(int(sol.status))
                        if int(sol.status) == st.OK:
                            zr = reference(prob) if zr is False else zr
                            right = close(sol.z, zr) if zr is not None else kkt_optimal(sol.z, *prob)
                            wrong[name] += not right
        out["sides"] = {name: summary(statuses[name], times[name], wrong[name]) for name in sides}
    out["load_after"] = os.getloadavg()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
