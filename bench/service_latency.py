"""Round-trip latency and throughput of the RTA service over Zenoh (loopback).

Starts, in subprocesses: ``rta-service serve`` (the scenario under test) and
a bare Zenoh echo queryable (same payload sizes), then measures from this
process: one deputy filter request at 1 kHz, 5 deputies per step (one
request each), the same with the echo queryable (overhead ratio), and
throughput with many agents (pipelined requests to a many-agent service).
Prints one JSON object. Targets: p50 <= 0.4 ms, p99 <= 1.5 ms, overhead <= 2x.

    python bench/service_latency.py [--scenario inspection] [--n 3000]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def echo_main(port: int, reply_size: int) -> None:
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    s = zenoh.open(c)
    body = b"x" * reply_size
    enc = zenoh.Encoding.APPLICATION_JSON
    q = s.declare_queryable("bench/echo", lambda query: query.reply(query.key_expr, body, encoding=enc))
    tok = s.liveliness().declare_token("bench/echo/alive")
    print("READY", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    stop.wait()
    tok.undeclare()
    q.undeclare()
    s.close()


def start(args: list[str]) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, *args], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                         env=dict(os.environ, PYTHONUNBUFFERED="1"))
    return p


def wait_ready(p: subprocess.Popen, timeout=180.0):
    end = time.monotonic() + timeout
    for line in p.stdout:
        if line.startswith("READY"):
            return
        if time.monotonic() > end:
            break
    raise RuntimeError(f"process {p.args} did not become ready")


def pct(a) -> dict:
    a = np.asarray(a) * 1e3
    return {"p50_ms": round(float(np.percentile(a, 50)), 4), "p99_ms": round(float(np.percentile(a, 99)), 4),
            "mean_ms": round(float(a.mean()), 4), "n": int(a.size)}


def paced(fn, n: int, period: float) -> list[float]:
    lat = []
    nxt = time.perf_counter()
    for k in range(n):
        nxt += period
        t0 = time.perf_counter()
        fn(k)
        lat.append(time.perf_counter() - t0)
        while True:
            left = nxt - time.perf_counter()
            if left <= 0:
                break
            if left > 0.0003:
                time.sleep(left - 0.0002)
    return lat


def load_scenario(name):
    from rta_service.service.scenario import load_scenario as load

    try:
        return name, load(name)
    except Exception:  # noqa: BLE001 - zoo not available: fall back to the demo scenario
        name = "rta_service.service.demo:make_scenario"
        return name, load(name, {"n_agents": 5})


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="inspection")
    ap.add_argument("--n", type=int, default=3000, help="requests at 1 kHz (single deputy)")
    ap.add_argument("--steps", type=int, default=600, help="steps of 5 deputies")
    ap.add_argument("--many", type=int, default=64, help="agents in the throughput test")
    ap.add_argument("--inflight", type=int, default=16)
    ap.add_argument("--echo", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--echo-size", type=int, default=300, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.echo:
        echo_main(a.echo, a.echo_size)
        return 0

    from rta_service.service.client import RTAClient
    from rta_service.service import protocol as P
    from rta_service.service.keyexpr import ServiceKeys

    spec, sc = load_scenario(a.scenario)
    agents = list(sc.agents)[:5]
    x = np.asarray(sc.initial_state(), dtype=np.float64)
    dt = float(sc.dt)
    u_des = {ag: np.asarray(sc.primary(ag, x, 0.0), dtype=np.float64) if hasattr(sc, "primary")
             else np.zeros(sc.control_dim) for ag in agents}
    sample_req = P.dumps(P.filter_request(0, 0.0, x, u_des[agents[0]], dt))

    import tempfile

    def cfg_file(text):
        f = tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False)
        f.write(text)
        f.close()
        return f.name

    if ":" in spec:  # the demo fallback: 5 agents
        main_cfg = cfg_file(f"[scenario]\nfactory = '{spec}'\noptions = {{ n_agents = 5 }}\n")
    else:
        main_cfg = cfg_file(f"[scenario]\nname = '{spec}'\n")
    many_cfg = cfg_file(f"[scenario]\nfactory = 'rta_service.service.demo:make_scenario'\noptions = {{ n_agents = {a.many} }}\n"
                        f"[filter]\nkind = 'demo'\n[service]\nname = 'many'\n")
    sport, eport, mport = free_port(), free_port(), free_port()
    procs = [start(["-m", "rta_service.cli", "serve", "--config", main_cfg, "--listen", f"tcp/127.0.0.1:{sport}"]),
             start([__file__, "--echo", str(eport), "--echo-size", "300"]),
             start(["-m", "rta_service.cli", "serve", "--config", many_cfg, "--listen", f"tcp/127.0.0.1:{mport}"])]
    clients = []
    out: dict = {"scenario": getattr(sc, "name", spec), "scenario_spec": spec, "state_dim": int(sc.state_dim),
                 "request_bytes": len(sample_req), "cpu_count": os.cpu_count()}
    try:
        for p in procs:
            wait_ready(p)
        import zenoh

        c = RTAClient(connect=[f"tcp/127.0.0.1:{sport}", f"tcp/127.0.0.1:{eport}", f"tcp/127.0.0.1:{mport}"],
                      timeout=2.0)
        clients.append(c)
        c.wait_ready(60)
        many = RTAClient(session=c.session, service="many", timeout=2.0)
        clients.insert(0, many)
        many.wait_ready(60)
        ev = threading.Event()
        live = c.session.liveliness().declare_subscriber("bench/echo/alive", lambda s: ev.set(), history=True)
        ev.wait(30)
        time.sleep(0.3)

        def echo(k):
            r = list(c.session.get("bench/echo", payload=sample_req, encoding=zenoh.Encoding.APPLICATION_JSON, timeout=2.0))
            assert r and r[0].ok is not None

        one = agents[0]
        seq = {ag: 0 for ag in agents}

        def filt(k, ag=one):
            seq[ag] += 1
            c.filter(ag, x, u_des[ag], dt, t=seq[ag] * dt, seq=seq[ag])

        def step(k):
            for ag in agents:
                filt(k, ag)

        for f in (echo, filt):  # warm the paths
            paced(f, 200, 0.001)
        # interleave blocks so both see the same machine conditions
        e_lat, f_lat, s_lat, srv_lat = [], [], [], []
        blocks = 5
        for b in range(blocks):
            e_lat += paced(echo, a.n // blocks, 0.001)
            f_lat += paced(filt, a.n // blocks, 0.001)
            s_lat += paced(step, a.steps // blocks, 0.005)
        st = c.status()
        out["echo_1khz"] = pct(e_lat)
        out["filter_1khz_one_deputy"] = pct(f_lat)
        out["step_5_deputies"] = pct(s_lat)
        out["step_5_deputies"]["per_request_ms"] = round(out["step_5_deputies"]["p50_ms"] / len(agents), 4)
        out["service_side_latency_us"] = st["counters"][one]["latency_us"]
        out["overhead_ratio_p50"] = round(out["filter_1khz_one_deputy"]["p50_ms"] / out["echo_1khz"]["p50_ms"], 3)
        out["overhead_ratio_p99"] = round(out["filter_1khz_one_deputy"]["p99_ms"] / out["echo_1khz"]["p99_ms"], 3)

        # throughput: many agents, requests pipelined (callback replies, a window in flight)
        from rta_service.service.demo import make_scenario

        msc = make_scenario(n_agents=a.many)
        mx = msc.initial_state()
        total = 4000
        sem = threading.Semaphore(a.inflight)
        done = threading.Event()
        counts = {"ok": 0, "err": 0, "n": 0}
        lock = threading.Lock()

        def on_reply(reply):
            with lock:
                counts["ok" if reply.ok is not None else "err"] += 1

        def on_done():
            sem.release()
            with lock:
                counts["n"] += 1
                if counts["n"] == total:
                    done.set()

        mseq = [0] * a.many
        bodies = []
        t0 = time.perf_counter()
        for k in range(total):
            i = k % a.many
            mseq[i] += 1
            body = P.dumps(P.filter_request(mseq[i], mseq[i] * 0.05, mx, [0.5, 0.0], 0.05))
            sem.acquire()
            c.session.get(ServiceKeys("many").filter(f"agent{i + 1}"), zenoh.handlers.Callback(on_reply, on_done),
                          payload=body, encoding=zenoh.Encoding.APPLICATION_JSON, timeout=5.0)
        done.wait(60)
        el = time.perf_counter() - t0
        out["throughput_many_agents"] = {"agents": a.many, "in_flight": a.inflight, "requests": total,
                                         "ok": counts["ok"], "errors": counts["err"],
                                         "requests_per_s": round(total / el, 1), "filter": "demo (numpy)"}
        tg = {"p50_le_0.4ms": out["filter_1khz_one_deputy"]["p50_ms"] <= 0.4,
              "p99_le_1.5ms": out["filter_1khz_one_deputy"]["p99_ms"] <= 1.5,
              "overhead_le_2x": out["overhead_ratio_p50"] <= 2.0}
        out["targets_met"] = tg
        live.undeclare()
    finally:
        for cl in clients:
            cl.close()
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in (main_cfg, many_cfg):
            os.unlink(f)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
