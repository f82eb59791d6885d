"""Same-process A/B of ``rta.filter``: this checkout against the package at another git revision.

The baseline's ``rta_service/`` is taken from git (``git archive``) into a
temporary folder and imported under another name, so both versions run in
one process, on the same states, in interleaved blocks: on a VM whose speed
drifts by 2× within minutes, separate runs cannot show a 5 % change. The
filter is ``bench/filter_latency.py``'s (this checkout's definition, built
with each package). Prints one JSON object: p50/p90 per side, their
difference, and the largest difference of the returned actions (0: both
versions decide the same).

    python bench/filter_ab.py --baseline eadc25b [--calls 2000] [--blocks 40]
"""

from __future__ import annotations

import argparse
import importlib.util
import io
import json
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

import rta_service as rta

ROOT = Path(__file__).resolve().parents[1]


def import_baseline(rev: str, into: Path):
    """The package at ``rev``, importable as ``rta_base`` (its own imports renamed)."""
    blob = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "rta_service"], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        tar.extractall(into, filter="data")
    pkg = into / "rta_base"
    (into / "rta_service").rename(pkg)
    for path in pkg.rglob("*.py"):
        path.write_text(path.read_text().replace("rta_service", "rta_base"))
    sys.path.insert(0, str(into))
    import rta_base

    return rta_base


def latency_module():
    spec = importlib.util.spec_from_file_location("filter_latency", ROOT / "bench" / "filter_latency.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--baseline", required=True, help="git revision to compare against (e.g. a commit or main~3)")
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--blocks", type=int, default=40, help="interleaved blocks per side")
    args = ap.parse_args()
    fl = latency_module()
    with tempfile.TemporaryDirectory() as tmp:
        base_pkg = import_baseline(args.baseline, Path(tmp))
        new = fl.cwh_deputy_filter("jax")
        fl.rta = base_pkg
        old = fl.cwh_deputy_filter("jax")
        fl.rta = rta
        xs, us = fl.sample_states(np.random.default_rng(0), args.calls)
        for f in (old, new):
            f.filter(xs[0], us[0], 1.0)
        du = max(float(np.max(np.abs(old.filter(x, u, 1.0).u - new.filter(x, u, 1.0).u))) for x, u in zip(xs[:300], us[:300]))
        per_block = max(1, args.calls // args.blocks)
        times = {"baseline": [], "this": []}
        for block in range(args.blocks):
            sides = [("baseline", old), ("this", new)]
            for name, f in sides if block % 2 == 0 else sides[::-1]:  # alternate who goes first
                lo = block * per_block % args.calls
                for x, u in zip(xs[lo : lo + per_block], us[lo : lo + per_block]):
                    t0 = time.perf_counter()
                    f.filter(x, u, 1.0)
                    times[name].append(time.perf_counter() - t0)
    stats = {k: {"p50_us": round(float(np.median(v)) * 1e6, 2), "p90_us": round(float(np.percentile(v, 90)) * 1e6, 2),
                 "calls": len(v)} for k, v in times.items()}
    print(json.dumps({
        "baseline": args.baseline, "results": stats,
        "p50_difference_us": round(stats["this"]["p50_us"] - stats["baseline"]["p50_us"], 2),
        "max_abs_u_difference": du,
    }, indent=2))


if __name__ == "__main__":
    main()
