"""Same-run A/B of any benchmark in ``bench/``: this checkout against the code at another git revision.

The baseline's ``rta_service/`` and its own ``bench/<name>.py`` are taken
from git (``git archive``) into a temporary folder with every ``rta_service``
renamed ``rta_base``, so the baseline runs its own benchmark on its own
package (subprocesses it starts, e.g. ``-m rta_base.cli serve``, too), not
the editable install. The two sides run alternately, ``--rounds`` times each,
in one invocation: on a VM whose speed drifts within minutes, only
interleaved runs can be compared. Prints one JSON object: for every number
the benchmark prints (nested keys joined by ``.``), the median over the
rounds per side and the ratio this / baseline.

    python bench/ab.py --baseline 300e3f2 --rounds 3 paper_sim -- --repeats 3 --no-scaling
    python bench/ab.py --baseline 300e3f2 --rounds 2 service_latency
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def baseline_tree(rev: str, into: Path, bench: str) -> Path:
    """``into`` holding ``rta_base/`` and ``bench/`` of ``rev`` (benchmarks import each other), imports renamed;
    returns the bench file."""
    proc = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "rta_service", "bench"], capture_output=True)
    if proc.returncode != 0:
        raise SystemExit(f"git archive {rev}: {proc.stderr.decode(errors='replace').strip()}")
    blob = proc.stdout
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        tar.extractall(into, filter="data")
    (into / "rta_service").rename(into / "rta_base")
    for path in [*(into / "rta_base").rglob("*.py"), *(into / "bench").glob("*.py")]:
        path.write_text(path.read_text().replace("rta_service", "rta_base"))
    script = into / "bench" / f"{bench}.py"
    if not script.exists():
        raise SystemExit(f"{rev} has no bench/{bench}.py")
    return script


def run_side(script: Path, args: list[str], env: dict) -> dict:
    """One run of a benchmark script: its JSON output (the last line that parses as a JSON object)."""
    proc = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, env=env, cwd=ROOT)
    if proc.returncode != 0:
        raise RuntimeError(f"{script} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    for line in reversed(proc.stdout.strip().splitlines()):
        try:
            out = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(out, dict):
            return out
    try:
        return json.loads(proc.stdout)
    except json.JSONDecodeError:
        raise RuntimeError(f"{script} printed no JSON object:\n{proc.stdout[-2000:]}") from None


def numbers(obj, prefix: str = "") -> dict[str, float]:
    """Every number in a JSON value, keyed by its path (``a.b.0.c``); booleans are not numbers."""
    if isinstance(obj, bool):
        return {}
    if isinstance(obj, (int, float)):
        return {prefix: float(obj)}
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    out: dict[str, float] = {}
    for k, v in items:
        out.update(numbers(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", required=True, help="git revision to compare against")
    ap.add_argument("--rounds", type=int, default=3, help="runs per side, alternating who goes first")
    ap.add_argument("bench", help="benchmark name in bench/ (e.g. paper_sim)")
    ap.add_argument("args", nargs=argparse.REMAINDER, help="arguments after -- go to the benchmark")
    a = ap.parse_args()
    args = a.args[1:] if a.args[:1] == ["--"] else a.args
    this_script = ROOT / "bench" / f"{a.bench}.py"
    with tempfile.TemporaryDirectory() as tmp:
        base_script = baseline_tree(a.baseline, Path(tmp), a.bench)
        base_env = dict(os.environ, PYTHONPATH=os.pathsep.join([tmp, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        sides = {"baseline": (base_script, base_env), "this": (this_script, dict(os.environ))}
        runs: dict[str, list[dict]] = {"baseline": [], "this": []}
        for r in range(a.rounds):
            for name in ("baseline", "this") if r % 2 == 0 else ("this", "baseline"):
                script, env = sides[name]
                runs[name].append(numbers(run_side(script, args, env)))
                print(f"round {r + 1}/{a.rounds}: {name} done", file=sys.stderr, flush=True)
    keys = [k for k in runs["this"][0] if all(k in run for side in runs.values() for run in side)]
    report = {}
    for k in keys:
        b = statistics.median(run[k] for run in runs["baseline"])
        t = statistics.median(run[k] for run in runs["this"])
        report[k] = {"baseline": b, "this": t, "ratio": (t / b) if b else None}
    print(json.dumps({"bench": a.bench, "baseline": a.baseline, "rounds": a.rounds, "args": args, "median": report}))


if __name__ == "__main__":
    main()
