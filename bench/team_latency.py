"""Team requests over Zenoh (loopback): one query for several agents against one query each.

Starts two ``rta-service serve`` processes: the 5-deputy inspection scenario and a 64-deputy one
(the real inspection filter: explicit ASIF, 69 constraint rows per deputy), then measures from
this process, in interleaved blocks (the same machine conditions for both sides):

* a 5-deputy step: one team request (``RTAClient.filter_team``) against 5 single requests
  (``RTAClient.filter``), same inputs, p50/p90/p99 of the step's round trip; target: the team
  step's p50 <= 1 ms;
* 64 deputies: agent decisions per second, one team request of the 64 per step, closed loop,
  against 64 single requests per step; target >= 20,000 decisions/s on 2 cores.

* 64 deputies pipelined: the same team requests with ``--depth`` of them in flight
  (``RTAClient.filter_team_send``: the next request is sent before the last reply is read, so
  the client's encoding and decoding overlap the service's work), reported apart from the
  closed loop (key ``pipelined_median``);
* the low-latency option: a third 5-deputy service with ``[service] spin_us = --spin-us``, its
  team step in the same blocks (key ``step_5_deputies_team_spin``), and each 5-deputy service's
  process CPU (cores) while its steps ran (``service_cpu_cores``).

Each side's figure is the median over the blocks. Prints one JSON object. The machine's load
average is in it: on a loaded machine the figures are what they are, say so.

``--baseline DIR``: a source tree of an earlier version (``git archive <commit> rta_service | tar -x
-C DIR``) served beside this one (services ``base5``/``base64``, run from ``DIR``), its team steps
interleaved with this tree's in the same blocks: a same-run A/B of a change (key ``baseline``).

    python bench/team_latency.py [--steps 300] [--blocks 5] [--many 64] [--depth 2] [--spin-us 1500]
                                 [--encoding msgpack] [--baseline DIR]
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
from collections import deque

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
    with open(f.name + ".log", "w") as log:  # its stderr, shown if it ends before the bench stops it
        p = subprocess.Popen([sys.executable, "-m", "rta_service.cli", "serve", "--config", f.name,
                              "--listen", f"tcp/127.0.0.1:{port}"], stdout=subprocess.DEVNULL, stderr=log,
                             env=env, cwd=root)
    return p, f.name


def pct(a) -> dict:
    a = np.asarray(a) * 1e3
    return {"p50_ms": round(float(np.percentile(a, 50)), 4), "p90_ms": round(float(np.percentile(a, 90)), 4),
            "p99_ms": round(float(np.percentile(a, 99)), 4), "n": int(a.size)}


def cpu_s(pid: int) -> float:
    """The process' CPU time so far (user + system, /proc/<pid>/stat), seconds."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def wait_team_program(c, u: dict, x, dt: float, timeout: float = 600.0) -> float:
    """Team requests until the service's team program decides all of them (it compiles on a thread at
    the first one); returns the seconds it took."""
    from rta_service.service.client import RTATimeout, RTAUnavailable

    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            c.reset()
            r = c.filter_team(u, x, dt, t=0.0, seq=0, timeout=30.0)
        except (RTATimeout, RTAUnavailable):  # e.g. the link dropped while the machine was overloaded: again
            time.sleep(1.0)
            continue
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
    ap.add_argument("--depth", type=int, default=2, help="team requests in flight in the pipelined measurement")
    ap.add_argument("--spin-us", dest="spin_us", type=int, default=1500,
                    help="[service] spin_us of the third 5-deputy service (0: none)")
    ap.add_argument("--encoding", default="msgpack", choices=("json", "msgpack"))
    ap.add_argument("--baseline", metavar="DIR", help="a source tree of an earlier version, measured in the same run")
    a = ap.parse_args(argv)

    from rta_service.service.client import RTAClient
    from rta_service.service.scenario import load_scenario

    five_cfg = "[scenario]\nname = 'inspection'\n"
    many_cfg = f"[scenario]\nname = 'inspection'\noptions = {{ deputies = {a.many} }}\n"
    ports = [free_port(), free_port()]
    procs = [serve(five_cfg, ports[0]), serve(many_cfg + "[service]\nname = 'many'\n", ports[1])]
    if a.spin_us:
        ports.append(free_port())
        procs.append(serve(five_cfg + f"[service]\nname = 'spin5'\nspin_us = {a.spin_us}\n", ports[-1]))
    pid = {"five": procs[0][0].pid, "five_spin": procs[-1][0].pid if a.spin_us else None}
    if a.baseline:
        ports += [free_port(), free_port()]
        procs += [serve(five_cfg + "[service]\nname = 'base5'\n", ports[-2], a.baseline),
                  serve(many_cfg + f"[service]\nname = 'base{a.many}'\n", ports[-1], a.baseline)]
        pid["base_five"] = procs[-2][0].pid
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
        if a.spin_us:
            cl = RTAClient(session=c.session, service="spin5", timeout=30.0, encoding=a.encoding)
            clients.insert(0, cl)
            cl.wait_ready(900)
            sides.append(("five_spin", cl, 5))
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

        def checked(name, r):
            n = len(results[name][2])
            assert not r.errors and r.vmapped == n and len(r.replies) == n, (r.errors, r.vmapped)
            return r

        def team_step(name):
            cl, x, u, dt = results[name]
            seq[name] += 1
            t0 = time.perf_counter()
            r = cl.filter_team(u, x, dt, t=seq[name] * dt, seq=seq[name])
            el = time.perf_counter() - t0
            return el, checked(name, r).latency_us

        def pipelined(name, steps):
            """``steps`` team requests, ``a.depth`` in flight; (decisions/s, service-side latencies)."""
            cl, x, u, dt = results[name]
            pending, lat = deque(), []
            t0 = time.perf_counter()
            for _ in range(steps):
                seq[name] += 1
                pending.append(cl.filter_team_send(u, x, dt, t=seq[name] * dt, seq=seq[name]))
                if len(pending) >= a.depth:
                    lat.append(checked(name, pending.popleft().result()).latency_us)
            while pending:
                lat.append(checked(name, pending.popleft().result()).latency_us)
            return len(u) * steps / (time.perf_counter() - t0), lat

        def single_step(name):
            cl, x, u, dt = results[name]
            seq[name] += 1
            t0 = time.perf_counter()
            for ag, ua in u.items():
                cl.filter(ag, x, ua, dt, t=seq[name] * dt, seq=seq[name])
            return time.perf_counter() - t0

        for name in results:
            results[name][0].reset()
            for _ in range(20):  # warm every path
                team_step(name)
                if name in ("five", "many"):
                    single_step(name)
            if name.endswith("many"):
                pipelined(name, 10)
        five_sides = [s for s in ("five", "five_spin", "base_five") if s in results]
        many_sides = [s for s in ("many", "base_many") if s in results]
        step = {s: [] for s in five_sides}
        service = {s: [] for s in five_sides + many_sides}
        cpu = {s: [] for s in five_sides}
        closed = {s: [] for s in many_sides}
        piped = {s: [] for s in many_sides}
        piped_service = {s: [] for s in many_sides}
        five_single, many_single_rate = [], []
        per_block = max(1, a.steps // a.blocks)
        many_per_block = max(1, a.many_steps // a.blocks)
        for b in range(a.blocks):
            turn = b % len(five_sides)  # rotate which side goes first
            for s in five_sides[turn:] + five_sides[:turn]:
                c0, t0 = cpu_s(pid[s]), time.perf_counter()
                lat = [team_step(s) for _ in range(per_block)]
                cpu[s].append((cpu_s(pid[s]) - c0) / (time.perf_counter() - t0))
                step[s] += [e for e, _ in lat]
                service[s] += [v for _, v in lat]
            five_single += [single_step("five") for _ in range(per_block)]
            order = many_sides if b % 2 == 0 else many_sides[::-1]
            for s in order:
                t0 = time.perf_counter()
                lat = [team_step(s) for _ in range(many_per_block)]
                closed[s].append(len(results[s][2]) * many_per_block / (time.perf_counter() - t0))
                service[s] += [v for _, v in lat]
            for s in order[::-1]:
                rate, lat = pipelined(s, many_per_block)
                piped[s].append(rate)
                piped_service[s] += lat
            k = max(1, many_per_block // 10)  # 64 round trips a step: fewer steps
            t0 = time.perf_counter()
            for _ in range(k):
                single_step("many")
            many_single_rate.append(a.many * k / (time.perf_counter() - t0))

        def five(s):
            return dict(pct(step[s]), service_side_p50_us=round(float(np.median(service[s])), 1),
                        service_cpu_cores=round(float(np.median(cpu[s])), 3))

        def many_out(s):
            return {
                "team_median": round(float(np.median(closed[s])), 1),  # closed loop: one request in flight
                "team_blocks": [round(v, 1) for v in closed[s]],
                "team_service_side_p50_us": round(float(np.median(service[s])), 1),
                "pipelined_median": round(float(np.median(piped[s])), 1),  # a.depth requests in flight
                "pipelined_blocks": [round(v, 1) for v in piped[s]],
                "pipelined_service_side_p50_us": round(float(np.median(piped_service[s])), 1),
                "pipelined_depth": a.depth,
            }

        out["step_5_deputies_team"] = five("five")
        out["step_5_deputies_single"] = pct(five_single)
        out["team_vs_single_p50"] = round(out["step_5_deputies_team"]["p50_ms"] / out["step_5_deputies_single"]["p50_ms"], 3)
        if "five_spin" in step:
            out["step_5_deputies_team_spin"] = dict(five("five_spin"), spin_us=a.spin_us)
        out[f"decisions_per_s_{a.many}_deputies"] = dict(
            many_out("many"), single_median=round(float(np.median(many_single_rate)), 1),
            single_blocks=[round(v, 1) for v in many_single_rate], filter="inspection explicit_asif (real)")
        if a.baseline:
            out["baseline"] = {"tree": os.path.abspath(a.baseline), "step_5_deputies_team": five("base_five"),
                               f"decisions_per_s_{a.many}_deputies": many_out("base_many")}
        out["load_average_end"] = os.getloadavg()
        rates = out[f"decisions_per_s_{a.many}_deputies"]
        out["targets_met"] = {
            "team_step_p50_le_1ms": out["step_5_deputies_team"]["p50_ms"] <= 1.0,
            "team_step_p50_le_1ms_with_spin": (out["step_5_deputies_team_spin"]["p50_ms"] <= 1.0
                                               if "five_spin" in step else None),
            "decisions_per_s_ge_20000_closed_loop": rates["team_median"] >= 20000,
            f"decisions_per_s_ge_20000_pipelined_depth_{a.depth}": rates["pipelined_median"] >= 20000,
        }
    finally:
        for cl in clients:
            cl.close()
        for p, cfg in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
            else:  # it ended on its own: say how
                with open(cfg + ".log") as log:
                    print(f"service {cfg} ended early, rc {p.returncode}:\n{log.read()[-3000:]}", file=sys.stderr)
        for p, cfg in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
            os.unlink(cfg)
            os.unlink(cfg + ".log")
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
