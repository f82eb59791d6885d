"""Round-trip latency and throughput of the RTA service over Zenoh (loopback).

Starts, in subprocesses: ``rta-service serve`` (the scenario under test) and
a bare Zenoh echo queryable (same payload sizes), then measures from this
process: one deputy filter request at 1 kHz, 5 deputies per step (one
request each), the same with the echo queryable (overhead ratio), and
throughput with many agents (pipelined requests to a many-agent service).
Prints one JSON object. Targets: p50 <= 0.4 ms, p99 <= 1.5 ms, overhead <= 2x.

Audit A/B (docs/audit.md): the same scenario served twice, with and without ``--audit-log``,
measured in interleaved rounds (the order alternating), medians over the rounds: over Zenoh the
round trip and each service process' CPU per request (all its threads, from /proc, summed over its
rounds: the service's whole time per request, transport included) and, in this process, a
``ServiceHost``'s own time per request (``handle_filter`` alone, the bare decision, with the
writer thread running beside it). Target: the audit costs <= 10 % of the service's time per request.

    python bench/service_latency.py [--scenario inspection] [--n 3000]
    python bench/service_latency.py --audit-only [--rounds 10] [--n 3000] [--no-zenoh] [--baseline DIR] [--audit-team]

Low-latency A/B (``[service] spin_us``, docs/configuration.md; bench/low_latency_ab.py): one agent
at 1 kHz against services with and without the option, alternating rounds, p50/p99 and the
service process's CPU during the loop and over 1 s idle after the spin window.

    python bench/service_latency.py --spin-ab [--spin-us 1500] [--rounds 10] [--n 1000]

Team requests (docs/protocol.md, "Team requests"; bench/team_latency.py): in one run a 5-deputy
team step's round trip p50 (target <= 1 ms) and agent decisions/s for ``--many`` deputies with the
real inspection filter (target >= 20,000/s), each against single requests; ``--baseline DIR``: an
earlier source tree's service measured in the same blocks (same-run A/B).

    python bench/service_latency.py --team [--many 64] [--baseline DIR]
"""

from __future__ import annotations

import argparse
import gc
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


def stop_all(procs) -> None:
    """SIGTERM every process, then wait for each (killed after 30 s)."""
    procs = list(procs)
    for p in procs:
        p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()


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


def audit_ab_inprocess(spec: str, options: dict, n: int, rounds: int, tmpdir: str, flush_records: int | None = None) -> dict:
    """A ServiceHost's time per request with the audit log on and off (same process, interleaved)."""
    from rta_service.service import protocol as P
    from rta_service.service.config import ServiceConfig
    from rta_service.service.host import ServiceHost
    from rta_service.service.scenario import load_scenario as load

    sc = load(spec, options)
    hosts = {}
    for mode in ("off", "on"):
        cfg = ServiceConfig(scenario=spec, scenario_options=dict(options), agents=[list(sc.agents)[0]])  # one agent: one build
        if mode == "on":
            cfg.audit.path = os.path.join(tmpdir, "inprocess-audit.log")
            if flush_records:
                cfg.audit.flush_records = flush_records
        hosts[mode] = h = ServiceHost(sc, cfg)
        h.warmup()
        h.start()
    agent = list(sc.agents)[0]
    x = np.asarray(sc.initial_state(), dtype=np.float64)
    u = np.asarray(sc.primary(agent, x, 0.0), dtype=np.float64) if hasattr(sc, "primary") else np.zeros(sc.control_dim)
    dt = float(sc.dt)
    seq = {"off": 0, "on": 0}
    wall = {"off": [], "on": []}
    cpu = {"off": [], "on": []}  # the process's CPU time (every thread: the writer's encoding and writes too)
    # where the CPU goes (perf counters): the deciding (this) thread, the audit writer thread, the cyclic GC
    main_cpu, gc_cpu = {"off": [], "on": []}, {"off": [], "on": []}
    writer_cpu: list[float] = []
    writer_clock = time.pthread_getcpuclockid(hosts["on"].audit._thread.ident)
    gc_spent = [0.0, 0.0]  # [CPU seconds in collections, start of the current one]

    def on_gc(phase, info):
        if phase == "start":
            gc_spent[1] = time.process_time()
        else:
            gc_spent[0] += time.process_time() - gc_spent[1]

    gc.callbacks.append(on_gc)
    for r in range(rounds):
        for mode in (("off", "on") if r % 2 == 0 else ("on", "off")):
            h = hosts[mode]
            bodies = []
            for _ in range(n):
                seq[mode] += 1
                bodies.append(P.encode_filter_request(seq[mode], seq[mode] * dt, x, u, dt))
            w0, g0 = time.clock_gettime(writer_clock), gc_spent[0]
            c0, m0, t0 = time.process_time(), time.thread_time(), time.perf_counter()
            for b in bodies:
                ok, _, _ = h.handle_filter(agent, b, None)
                assert ok
            t1 = time.perf_counter()
            m1 = time.thread_time()
            if mode == "on":  # the round's records written before the round ends: their CPU is this round's
                # drain now rather than at the flush_ms timer: a wait of up to flush_ms would widen only the
                # "on" round's process-CPU window, charging it other threads' CPU (the "off" host's, JAX's)
                h.audit.drain_soon()
                end = time.monotonic() + 10
                while h.audit.written < seq["on"] and time.monotonic() < end:  # (not status(): it costs CPU itself)
                    time.sleep(0.002)
                writer_cpu.append((time.clock_gettime(writer_clock) - w0) / n * 1e6)
            cpu[mode].append((time.process_time() - c0) / n * 1e6)
            wall[mode].append((t1 - t0) / n * 1e6)
            main_cpu[mode].append((m1 - m0) / n * 1e6)
            gc_cpu[mode].append((gc_spent[0] - g0) / n * 1e6)
    gc.callbacks.remove(on_gc)
    written = hosts["on"].status()["audit"]
    for h in hosts.values():
        h.stop()
    # the two threads that do the work (the deciding thread and, audit on, the writer): not charged
    # with the rest of the process (the other host's threads, JAX's pools)
    threads = {"off": main_cpu["off"], "on": [a + b for a, b in zip(main_cpu["on"], writer_cpu)]}
    med = {k: {m: float(np.median(v[m])) for m in v} for k, v in (("wall", wall), ("cpu", cpu), ("threads", threads))}
    frac = {k: (med[k]["on"] - med[k]["off"]) / med[k]["off"] for k in med}
    return {"rounds": rounds, "requests_per_round": n,
            "cpu_off_us_per_request": round(med["cpu"]["off"], 2), "cpu_on_us_per_request": round(med["cpu"]["on"], 2),
            "cpu_overhead_fraction": round(frac["cpu"], 4),
            "threads_off_us_per_request": round(med["threads"]["off"], 2),
            "threads_on_us_per_request": round(med["threads"]["on"], 2),
            "threads_overhead_fraction": round(frac["threads"], 4),
            "wall_off_us_per_request": round(med["wall"]["off"], 2), "wall_on_us_per_request": round(med["wall"]["on"], 2),
            "wall_overhead_fraction": round(frac["wall"], 4),
            "cpu_spread_us": {m: [round(float(np.percentile(cpu[m], q)), 1) for q in (25, 75)] for m in cpu},
            "rounds_cpu_off_us": [round(v, 1) for v in cpu["off"]], "rounds_cpu_on_us": [round(v, 1) for v in cpu["on"]],
            "where_us_per_request": {"deciding_thread": {m: round(float(np.median(main_cpu[m])), 2) for m in main_cpu},
                                     "writer_thread_on": round(float(np.median(writer_cpu)), 2),
                                     "gc": {m: round(float(np.median(gc_cpu[m])), 2) for m in gc_cpu}},
            "records_written": written["records_written"], "dropped": written["dropped"],
            "record_costs": record_costs(hosts["on"], agent, x, u, dt, tmpdir),
            "target_le_10pct": frac["cpu"] <= 0.10}


def audit_ab_baseline(spec: str, options: dict, n: int, rounds: int, tmpdir: str, base_dir: str) -> dict:
    """Same-run A/B of the audit's hot path against an earlier tree's (``base_dir``, e.g. ``git archive
    06948fc rta_service | tar -x -C DIR``): three ServiceHosts in this process, audit off, audit on
    with ``base_dir``'s ``audit.py`` + ``audit_rows.py`` (loaded beside this tree's, the rest of the
    service shared), audit on with this tree's; interleaved rounds (the order alternating), medians of
    the process's CPU per request, the deciding thread's and the writer thread's."""
    import importlib.util

    from rta_service.service import protocol as P
    from rta_service.service.config import ServiceConfig
    from rta_service.service.host import ServiceHost, header_for
    from rta_service.service.scenario import load_scenario as load

    def module(name: str, path: str, **globals_):
        spec_ = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec_)
        spec_.loader.exec_module(mod)
        mod.__dict__.update(globals_)  # its imports of its sibling replaced by the baseline's
        return mod

    base = os.path.join(base_dir, "rta_service", "service")
    base_rows = module("baseline_audit_rows", os.path.join(base, "audit_rows.py"))
    base_audit = module("baseline_audit", os.path.join(base, "audit.py"), R=base_rows)
    sc = load(spec, options)
    agent = list(sc.agents)[0]
    hosts = {}
    for mode in ("off", "baseline", "this"):
        cfg = ServiceConfig(scenario=spec, scenario_options=dict(options), agents=[agent])
        if mode != "off":
            cfg.audit.path = os.path.join(tmpdir, f"ab-{mode}.log")
        h = ServiceHost(sc, cfg)
        if mode == "baseline":
            h.audit = base_audit.AuditLog(cfg.audit, header_for(cfg, sc, h.agent_names, "baseline"))
        h.warmup()
        h.start()
        hosts[mode] = h
    x = np.asarray(sc.initial_state(), dtype=np.float64)
    u = np.asarray(sc.primary(agent, x, 0.0), dtype=np.float64) if hasattr(sc, "primary") else np.zeros(sc.control_dim)
    dt = float(sc.dt)
    seq = dict.fromkeys(hosts, 0)
    cpu, deciding, writer = ({m: [] for m in hosts} for _ in range(3))
    clocks = {m: time.pthread_getcpuclockid(h.audit._thread.ident) for m, h in hosts.items() if m != "off"}
    modes = list(hosts)
    for r in range(rounds):
        for mode in (modes if r % 2 == 0 else modes[::-1]):
            h = hosts[mode]
            bodies = []
            for _ in range(n):
                seq[mode] += 1
                bodies.append(P.encode_filter_request(seq[mode], seq[mode] * dt, x, u, dt))
            w0 = time.clock_gettime(clocks[mode]) if mode in clocks else 0.0
            c0, m0 = time.process_time(), time.thread_time()
            for b in bodies:
                ok, _, _ = h.handle_filter(agent, b, None)
                assert ok
            m1 = time.thread_time()
            if mode != "off":  # the round's records written within the round (as audit_ab_inprocess)
                h.audit.drain_soon()
                end = time.monotonic() + 10
                while h.audit.written < seq[mode] and time.monotonic() < end:
                    time.sleep(0.002)
                writer[mode].append((time.clock_gettime(clocks[mode]) - w0) / n * 1e6)
            cpu[mode].append((time.process_time() - c0) / n * 1e6)
            deciding[mode].append((m1 - m0) / n * 1e6)
    written = {m: h.audit.status().get("records_written") for m, h in hosts.items()}
    for h in hosts.values():
        h.stop()
    med = {k: {m: float(np.median(v[m])) if v[m] else 0.0 for m in v} for k, v in
           (("cpu", cpu), ("deciding", deciding), ("writer", writer))}
    off = med["cpu"]["off"]
    return {"rounds": rounds, "requests_per_round": n, "baseline_dir": base_dir,
            "cpu_us_per_request": {m: round(v, 2) for m, v in med["cpu"].items()},
            "cpu_overhead_fraction": {m: round((med["cpu"][m] - off) / off, 4) for m in ("baseline", "this")},
            "deciding_thread_us_per_request": {m: round(v, 2) for m, v in med["deciding"].items()},
            "writer_thread_us_per_record": {m: round(med["writer"][m], 2) for m in ("baseline", "this")},
            "records_written": written, "target_le_10pct": (med["cpu"]["this"] - off) / off <= 0.10}


def audit_ab_team(n: int, rounds: int, tmpdir: str) -> dict:
    """Team requests in process (the inspection's 5 deputies, msgpack, the vmapped team program
    compiled first) with the audit log off and on, interleaved rounds: the process's and the deciding
    thread's CPU per team request, the writer's per team record, and the log replayed. Run it with
    ``PYTHONPATH=DIR`` to measure an earlier tree the same way (it uses the host's API only)."""
    from rta_service.service import protocol as P
    from rta_service.service import replay as RP
    from rta_service.service.config import AuditSettings, ServiceConfig
    from rta_service.service.host import ServiceHost
    from rta_service.service.scenario import load_scenario as load

    sc = load("inspection")
    hosts = {}
    for mode in ("off", "on"):
        cfg = ServiceConfig(scenario="inspection", warmup=False)
        if mode == "on":
            cfg.audit = AuditSettings(path=os.path.join(tmpdir, "team-audit.log"))
        h = ServiceHost(sc, cfg)
        h.start()
        h.handle_team_filter(b"{}", None)  # builds its team requests (a refusal), then the program compiles
        h.team_requests.warmup(sc.initial_state(), float(sc.dt))
        hosts[mode] = h
    x, agents = sc.initial_state().tolist(), list(sc.agents)
    seq = dict.fromkeys(hosts, 0)
    cpu, deciding, writer = {m: [] for m in hosts}, {m: [] for m in hosts}, []
    clock = time.pthread_getcpuclockid(hosts["on"].audit._thread.ident)
    for r in range(rounds):
        for mode in (("off", "on") if r % 2 == 0 else ("on", "off")):
            h = hosts[mode]
            bodies = []
            for _ in range(n):
                seq[mode] += 1
                bodies.append(P.dumps({"v": 1, "seq": seq[mode], "t": float(seq[mode]), "dt": float(sc.dt), "x": x,
                                       "agents": {a: {"u_des": [0.01, -0.02, 0.0]} for a in agents}}, P.MSGPACK))
            w0, c0, m0 = time.clock_gettime(clock), time.process_time(), time.thread_time()
            for b in bodies:
                ok, _, _ = h.handle_team_filter(b, P.MSGPACK)
                assert ok
            m1 = time.thread_time()
            if mode == "on":
                h.audit.drain_soon()
                end = time.monotonic() + 10
                while h.audit.status()["pending"] and time.monotonic() < end:
                    time.sleep(0.002)
                writer.append((time.clock_gettime(clock) - w0) / n * 1e6)
            cpu[mode].append((time.process_time() - c0) / n * 1e6)
            deciding[mode].append((m1 - m0) / n * 1e6)
    for h in hosts.values():
        h.stop()
    status, report = RP.replay([os.path.join(tmpdir, "team-audit.log")])
    med = {k: {m: float(np.median(v[m])) for m in v} for k, v in (("cpu", cpu), ("deciding", deciding))}
    return {"rounds": rounds, "team_requests_per_round": n, "agents": len(agents),
            "cpu_us_per_team_request": {m: round(v, 1) for m, v in med["cpu"].items()},
            "cpu_overhead_fraction": round(med["cpu"]["on"] / med["cpu"]["off"] - 1, 4),
            "deciding_thread_us_per_team_request": {m: round(v, 1) for m, v in med["deciding"].items()},
            "writer_us_per_team_request": round(float(np.median(writer)), 1),
            "replay": {"exit": status, "records": report["records"], "kinds": report["kinds"],
                       "compared": report["compared"], "identical": report["identical"]}}


def record_costs(host, agent, x, u, dt, tmpdir: str, n: int = 5000) -> dict:
    """The audit's own CPU cost per record, apart: the deciding thread's put, and the writer's encode + write."""
    from rta_service.service import audit_format as AF
    from rta_service.service.audit import AuditLog
    from rta_service.service.config import AuditSettings

    reply = host.decide(host.agents[agent], 1, x, u, dt)
    log = AuditLog(AuditSettings(path=os.path.join(tmpdir, "costs.log"), flush_records=10**4), {"bench": True})
    puts, writes = [], []
    for _ in range(5):
        recs = [(AF.DECIDE, AF.OP_FILTER, agent, i, i * dt, x.copy(), u.copy(), dt, reply, None, None, time.time())
                for i in range(n)]
        t0 = time.process_time()  # CPU time: what the audit takes from the deciding threads' share
        for rec in recs:
            log.put(rec)
        t1 = time.process_time()
        log._write_pending()  # what the writer thread does with them (not started here)
        t2 = time.process_time()
        puts.append((t1 - t0) / n * 1e9)
        writes.append((t2 - t1) / n * 1e6)
    size = os.path.getsize(log.path)
    log.close()
    return {"put_ns_per_record": round(float(np.median(puts)), 1),
            "writer_us_per_record": round(float(np.median(writes)), 2),
            "bytes_per_record": round(size / (5 * n), 1)}


def audit_ab_zenoh(c, spec: str, cfg_path: str, n: int, rounds: int, tmpdir: str) -> dict:
    """Round trips to two services of the same scenario, audit on and off, interleaved rounds."""
    from rta_service.service.client import RTAClient
    from rta_service.service.scenario import load_scenario as load

    sc = load(spec, {"n_agents": 5} if ":" in spec else {})
    ports = {"off": free_port(), "on": free_port()}
    log_path = os.path.join(tmpdir, "zenoh-audit.log")
    procs = {m: start(["-m", "rta_service.cli", "serve", "--config", cfg_path, "--service-name", f"audit{m}",
                       "--listen", f"tcp/127.0.0.1:{ports[m]}"] + (["--audit-log", log_path] if m == "on" else []))
             for m in ("off", "on")}
    try:
        for p in procs.values():
            wait_ready(p)
        session_client = RTAClient(connect=[f"tcp/127.0.0.1:{ports['off']}", f"tcp/127.0.0.1:{ports['on']}"], timeout=2.0) \
            if c is None else c
        clients = {m: RTAClient(session=session_client.session, service=f"audit{m}", timeout=2.0) for m in procs}
        for cl in clients.values():
            cl.wait_ready(60)
        agent = list(sc.agents)[0]
        x = np.asarray(sc.initial_state(), dtype=np.float64)
        u = np.asarray(sc.primary(agent, x, 0.0), dtype=np.float64) if hasattr(sc, "primary") else np.zeros(sc.control_dim)
        dt = float(sc.dt)
        seq = {"off": 0, "on": 0}

        def make(mode):
            def one(k):
                seq[mode] += 1
                clients[mode].filter(agent, x, u, dt, t=seq[mode] * dt, seq=seq[mode])
            return one

        calls = {m: make(m) for m in procs}
        for m in procs:
            paced(calls[m], 200, 0.001)
        p50 = {"off": [], "on": []}
        cpu_s = {"off": 0.0, "on": 0.0}  # each service process' CPU (every thread) during its own rounds
        for r in range(rounds):
            for mode in (("off", "on") if r % 2 == 0 else ("on", "off")):
                c0 = process_cpu_s(procs[mode].pid)
                p50[mode].append(float(np.percentile(paced(calls[mode], n, 0.001), 50)) * 1e6)
                # both modes alike: a pause past flush_ms (the round's last records written within the
                # round), and no status query (it costs the service CPU itself)
                time.sleep(0.12)
                cpu_s[mode] += process_cpu_s(procs[mode].pid) - c0
        service = {m: clients[m].status()["counters"][agent]["latency_us"]["p50"] for m in procs}
        audit = clients["on"].status()["audit"]
        if c is None:
            session_client.close()
    finally:
        stop_all(procs.values())
    off, on = float(np.median(p50["off"])), float(np.median(p50["on"]))
    cpu = {m: cpu_s[m] / (rounds * n) * 1e6 for m in cpu_s}
    return {"rounds": rounds, "requests_per_round": n, "rate_hz": 1000,
            "service_process_cpu_off_us_per_request": round(cpu["off"], 1),
            "service_process_cpu_on_us_per_request": round(cpu["on"], 1),
            "service_process_cpu_overhead_fraction": round((cpu["on"] - cpu["off"]) / cpu["off"], 4),
            "rtt_p50_off_us": round(off, 1),
            "rtt_p50_on_us": round(on, 1), "rtt_overhead_us": round(on - off, 1),
            "rtt_overhead_fraction": round((on - off) / off, 4),
            "service_side_p50_off_us": service["off"], "service_side_p50_on_us": service["on"],
            "rounds_off_us": [round(v, 1) for v in p50["off"]], "rounds_on_us": [round(v, 1) for v in p50["on"]],
            "records_written": audit["records_written"], "dropped": audit["dropped"]}


def process_cpu_s(pid: int) -> float:
    """CPU seconds (user + system, every thread) of process ``pid`` so far, from /proc."""
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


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
    ap.add_argument("--rounds", type=int, default=10, help="interleaved rounds of the audit A/B")
    ap.add_argument("--audit-only", dest="audit_only", action="store_true", help="run only the audit A/B")
    ap.add_argument("--audit-team", dest="audit_team", action="store_true",
                    help="with --audit-only: also team requests in process, audit off and on (5 deputies)")
    ap.add_argument("--no-zenoh", dest="no_zenoh", action="store_true",
                    help="with --audit-only: the in-process A/B only (no served processes)")
    ap.add_argument("--spin-ab", dest="spin_ab", action="store_true",
                    help="run only the low-latency A/B ([service] spin_us; --n: requests per round)")
    ap.add_argument("--spin-us", dest="spin_us", type=int, default=1500, help="with --spin-ab: the window in µs")
    ap.add_argument("--team", action="store_true", help="run only the team-request measurement (bench/team_latency.py)")
    ap.add_argument("--baseline", metavar="DIR", help="with --team or --audit-only: an earlier source tree, measured in "
                                                      "the same run (--audit-only: its audit.py + audit_rows.py in process)")
    ap.add_argument("--echo", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--echo-size", type=int, default=300, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.echo:
        echo_main(a.echo, a.echo_size)
        return 0
    if a.team:
        from team_latency import main as team_main  # bench/, beside this script

        return team_main(["--many", str(a.many)] + (["--baseline", a.baseline] if a.baseline else []))
    if a.spin_ab:
        from low_latency_ab import low_latency_ab, scenario_toml  # bench/, beside this script

        print(json.dumps(low_latency_ab(a.scenario, scenario_toml(a.scenario), a.n, a.rounds, a.spin_us), indent=2))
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
    if a.audit_only:
        with tempfile.TemporaryDirectory() as tmpdir:
            out = {"scenario": getattr(sc, "name", spec), "scenario_spec": spec, "cpu_count": os.cpu_count(),
                   "load_average": os.getloadavg(),
                   "audit_ab_inprocess": audit_ab_inprocess(spec, {"n_agents": 5} if ":" in spec else {}, a.n // a.rounds,
                                                            a.rounds, tmpdir),
                   "audit_ab_team": audit_ab_team(100, a.rounds, tmpdir) if a.audit_team else None,
                   "audit_ab_baseline": None if not a.baseline else audit_ab_baseline(
                       spec, {"n_agents": 5} if ":" in spec else {}, a.n // a.rounds, a.rounds, tmpdir, a.baseline),
                   "audit_ab_zenoh": None if a.no_zenoh else audit_ab_zenoh(None, spec, main_cfg, a.n // a.rounds,
                                                                             a.rounds, tmpdir)}
        os.unlink(main_cfg)
        print(json.dumps(out, indent=2))
        return 0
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
        with tempfile.TemporaryDirectory() as tmpdir:
            out["audit_ab_inprocess"] = audit_ab_inprocess(spec, {"n_agents": 5} if ":" in spec else {}, a.n // a.rounds,
                                                           a.rounds, tmpdir)
            out["audit_ab_zenoh"] = audit_ab_zenoh(c, spec, main_cfg, a.n // a.rounds, a.rounds, tmpdir)
        tg["audit_le_10pct"] = out["audit_ab_inprocess"]["target_le_10pct"]
        live.undeclare()
    finally:
        for cl in clients:
            cl.close()
        stop_all(procs)
        for f in (main_cfg, many_cfg):
            os.unlink(f)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
