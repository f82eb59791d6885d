"""Team requests over Zenoh (loopback): one query for several agents against one query each.

Starts two ``rta-service serve`` processes: the 5-deputy inspection scenario and a 64-deputy one
(the real inspection filter: explicit ASIF, 69 constraint rows per deputy), then measures from
this process, in interleaved blocks (the same machine conditions for both sides):

* a 5-deputy step: one team request (``RTAClient.filter_team``) against 5 single requests
  (``RTAClient.filter``), same inputs, p50/p90/p99 of the step's round trip; target: the team
  step's p50 <= 1 ms;
* 64 deputies: agent decisions per second, one team request of the 64 per step, closed loop,
  against 64 single requests per step; target >= 20,000 decisions/s on 2 cores.

Each side's figure is the median over the blocks. Prints one JSON object. The machine's load
average is in it: on a loaded machine the figures are what they are, say so.

``--baseline DIR``: a source tree of an earlier version (``git archive <commit> rta_service | tar -x
-C DIR``) served beside this one (services ``base5``/``base64``, run from ``DIR``), its team steps
interleaved with this tree's in the same blocks: a same-run A/B of a change (key ``baseline``).

    python bench/team_latency.py [--steps 300] [--blocks 5] [--many 64] [--encoding msgpack] [--baseline DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(cfg_text: str, port: int, root: str | None = None) -> tuple[subprocess.Popen, str]:
    """``rta-service serve`` of this tree, or (``root``) of the source tree there (its ``rta_service``
    first on the path, the working directory there so this tree's is not found first)."""
    f = tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False)
    f.write(cfg_text)
    f.close()
    env = dict(os.environ, PYTHONUNBUFFERED="1", JAX_PLATFORMS="cpu")
    if root is not None:
        env["PYTHONPATH"] = os.path.abspath(root)
    p = subprocess.Popen([sys.executable, "-m", "rta_service.cli", "serve", "--config", f.name,
                          "--listen", f"tcp/127.0.0.1:{port}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         env=env, cwd=root)
    return p, f.name


def pct(a) -> dict:
    a = np.asarray(a) * 1e3
    return {"p50_ms": round(float(np.percentile(a, 50)), 4), "p90_ms": round(float(np.percentile(a, 90)), 4),
            "p99_ms": round(float(np.percentile(a, 99)), 4), "n": int(a.size)}


def wait_team_program(c, u: dict, x, dt: float, timeout: float = 600.0) -> float:
    """Team requests until the service's team program decides all of them (it compiles on a thread at
    the first one); returns the seconds it took."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        c.reset()
        r = c.filter_team(u, x, dt, t=0.0, seq=0, timeout=30.0)
        if r.vmapped == len(u):
            return time.monotonic() - t0
        time.sleep(1.0)
    raise RuntimeError("the team program did not become ready")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=300, help="5-deputy steps per side (over all blocks)")
    ap.add_argument("--blocks", type=int, default=5, help="interleaved blocks")
    ap.add_argument("--many", type=int, default=64, help="deputies in the throughput test")
    ap.add_argument("--many-steps", type=int, default=100, help="team steps of the many deputies (over all blocks)")
    ap.add_argument("--encoding", default="msgpack", choices=("json", "msgpack"))
    ap.add_argument("--baseline", metavar="DIR", help="a source tree of an earlier version, measured in the same run")
    a = ap.parse_args(argv)

    from rta_service.service.client import RTAClient
    from rta_service.service.scenario import load_scenario

    five_cfg = "[scenario]\nname = 'inspection'\n"
    many_cfg = f"[scenario]\nname = 'inspection'\noptions = {{ deputies = {a.many} }}\n"
    ports = [free_port(), free_port()]
    procs = [serve(five_cfg, ports[0]), serve(many_cfg + "[service]\nname = 'many'\n", ports[1])]
    if a.baseline:
        ports += [free_port(), free_port()]
        procs += [serve(five_cfg + "[service]\nname = 'base5'\n", ports[2], a.baseline),
                  serve(many_cfg + f"[service]\nname = 'base{a.many}'\n", ports[3], a.baseline)]
    out: dict = {"cpu_count": os.cpu_count(), "load_average_start": os.getloadavg(), "encoding": a.encoding}
    clients = []
    try:
        c = RTAClient(connect=[f"tcp/127.0.0.1:{p}" for p in ports], timeout=5.0, encoding=a.encoding)
        clients.append(c)
        many = RTAClient(session=c.session, service="many", timeout=30.0, encoding=a.encoding)
        clients.insert(0, many)
        c.wait_ready(600)
        many.wait_ready(900)
        sides = [("five", c, 5), ("many", many, a.many)]
        if a.baseline:
            for name, svc, n in (("base_five", "base5", 5), ("base_many", f"base{a.many}", a.many)):
                cl = RTAClient(session=c.session, service=svc, timeout=30.0, encoding=a.encoding)
                clients.insert(0, cl)
                cl.wait_ready(900)
                sides.append((name, cl, n))
        results = {}
        for name, cl, n in sides:
            sc = load_scenario("inspection", {"deputies": n})
            x = np.asarray(sc.initial_state(), dtype=np.float64)
            u = {ag: np.asarray(sc.primary(ag, x, 0.0), dtype=np.float64) for ag in sc.agents}
            results[name] = (cl, x, u, float(sc.dt))
            out[f"team_program_ready_s_{name}"] = round(wait_team_program(cl, u, x, float(sc.dt)), 1)

        seq = {name: 0 for name, _, _ in sides}

        def team_step(name):
            cl, x, u, dt = results[name]
            seq[name] += 1
            t0 = time.perf_counter()
            r = cl.filter_team(u, x, dt, t=seq[name] * dt, seq=seq[name])
            el = time.perf_counter() - t0
            assert not r.errors and r.vmapped == len(u), (r.errors, r.vmapped)
            return el, r.latency_us

        def single_step(name):
            cl, x, u, dt = results[name]
            seq[name] += 1
            t0 = time.perf_counter()
            for ag, ua in u.items():
                cl.filter(ag, x, ua, dt, t=seq[name] * dt, seq=seq[name])
            return time.perf_counter() - t0

        for name in results:
            results[name][0].reset()
            for _ in range(20):  # warm both paths
                team_step(name)
                if not name.startswith("base"):
                    single_step(name)
        base: dict = {"five_team": [], "five_service": [], "many_rate": [], "many_service": []}
        five_team, five_single, five_service = [], [], []
        many_team_rate, many_single_rate, many_service = [], [], []
        per_block = max(1, a.steps // a.blocks)
        many_per_block = max(1, a.many_steps // a.blocks)
        for b in range(a.blocks):
            order = (0, 1) if b % 2 == 0 else (1, 0)  # alternate which side goes first
            for side in order:
                if side == 0:
                    lat = [team_step("five") for _ in range(per_block)]
                    five_team += [e for e, _ in lat]
                    five_service += [s for _, s in lat]
                else:
                    five_single += [single_step("five") for _ in range(per_block)]
                if a.baseline and side == order[0]:  # the baseline's team step between (or before) them
                    lat = [team_step("base_five") for _ in range(per_block)]
                    base["five_team"] += [e for e, _ in lat]
                    base["five_service"] += [s for _, s in lat]
            for side in order:
                if side == 0:
                    t0 = time.perf_counter()
                    lat = [team_step("many") for _ in range(many_per_block)]
                    many_team_rate.append(a.many * many_per_block / (time.perf_counter() - t0))
                    many_service += [s for _, s in lat]
                else:
                    k = max(1, many_per_block // 10)  # 64 round trips a step: fewer steps
                    t0 = time.perf_counter()
                    for _ in range(k):
                        single_step("many")
                    many_single_rate.append(a.many * k / (time.perf_counter() - t0))
                if a.baseline and side == order[0]:
                    t0 = time.perf_counter()
                    lat = [team_step("base_many") for _ in range(many_per_block)]
                    base["many_rate"].append(a.many * many_per_block / (time.perf_counter() - t0))
                    base["many_service"] += [s for _, s in lat]
        out["step_5_deputies_team"] = pct(five_team)
        out["step_5_deputies_single"] = pct(five_single)
        out["step_5_deputies_team"]["service_side_p50_us"] = round(float(np.median(five_service)), 1)
        out["team_vs_single_p50"] = round(out["step_5_deputies_team"]["p50_ms"] / out["step_5_deputies_single"]["p50_ms"], 3)
        out[f"decisions_per_s_{a.many}_deputies"] = {
            "team_median": round(float(np.median(many_team_rate)), 1),
            "single_median": round(float(np.median(many_single_rate)), 1),
            "team_blocks": [round(v, 1) for v in many_team_rate],
            "single_blocks": [round(v, 1) for v in many_single_rate],
            "team_service_side_p50_us": round(float(np.median(many_service)), 1),
            "filter": "inspection explicit_asif (real)",
        }
        if a.baseline:
            out["baseline"] = {
                "tree": os.path.abspath(a.baseline),
                "step_5_deputies_team": dict(pct(base["five_team"]),
                                             service_side_p50_us=round(float(np.median(base["five_service"])), 1)),
                f"decisions_per_s_{a.many}_deputies_team_median": round(float(np.median(base["many_rate"])), 1),
                "team_blocks": [round(v, 1) for v in base["many_rate"]],
                "team_service_side_p50_us": round(float(np.median(base["many_service"])), 1),
            }
        out["load_average_end"] = os.getloadavg()
        out["targets_met"] = {
            "team_step_p50_le_1ms": out["step_5_deputies_team"]["p50_ms"] <= 1.0,
            "decisions_per_s_ge_20000": out[f"decisions_per_s_{a.many}_deputies"]["team_median"] >= 20000,
        }
    finally:
        for cl in clients:
            cl.close()
        for p, cfg in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p, cfg in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
            os.unlink(cfg)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
