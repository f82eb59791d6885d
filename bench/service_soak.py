"""Load and soak of ``rta-service serve`` on loopback (issue 15): many agents, each a control loop
sending one filter request per period, for a bounded time; one JSON object out.

    python bench/service_soak.py                                  # 50 agents x 100 Hz x 60 s (the issue's profile)
    python bench/service_soak.py --agents 5 --rate 50 --seconds 10
    python bench/service_soak.py --ramp 20,40,80,160 --seconds 10  # per-agent rates, until requests are late or lost
    python bench/service_soak.py --filter-kind explicit_asif       # the library's JAX filter instead of the numpy demo

It starts its own service (the demo scenario with ``--agents`` agents, ``--filter-kind``, a free
port), warms it, then sends open loop: agent ``a``'s request ``k`` leaves at ``t0 + k/rate + a/(agents
rate)`` whether or not the one before was answered (what a control loop does), each with ``--timeout``.
Reported: requests sent, answered, refused (an error reply), unanswered (no reply within the timeout,
or none at all), late (round trip over ``--late-ms``, default one period); round-trip percentiles;
the achieved rate; how late the sender itself was (to tell a client limit from a service one); the
service process' RSS over time and its least-squares slope in MB/min, over the whole phase and over
its second half (the status' latency window, 8192 requests per agent, fills first: up to ~0.3 MB
per agent, bounded); where the service's time goes (``service_cpu_us_per_request``: each of its
threads' CPU per answered request, from ``/proc``, the filter queries' Python callback being on
Zenoh's threads; ``service_latency_us``: the host's own time per decision, from the status), and
this client's CPU per request (it shares the machine). ``--audit`` serves with ``--audit-log``.
``--ramp`` runs one phase
per rate on the same service and stops at the first overloaded one: the ``limit`` is the highest
total rate with nothing lost and at most ``--late-limit`` late.

Self-stopping: every phase stops sending after ``--seconds`` (what the sender could not send by
then is ``unsent``: the client's own limit) and waits at most the timeout for the last replies; a
guard stops sending after ``--max-seconds`` and ends the run (and the service) if even that hangs.
The service is stopped before exit, on SIGTERM too.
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
import threading
import time

import numpy as np

DEMO = "rta_service.service.demo:make_scenario"
SERVICE = "soak"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds (user + system) of each of ``pid``'s threads so far, summed by thread name with its
    digits dropped (``rx-0``, ``rx-1`` -> ``rx-``): where the service's time goes, without touching it."""
    out: dict[str, float] = {}
    tick = os.sysconf("SC_CLK_TCK")
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as fh:
                stat = fh.read()
        except OSError:
            continue
        name = stat[stat.index("(") + 1:stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2:].split()
        key = "".join(ch for ch in name if not ch.isdigit())
        out[key] = out.get(key, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def cpu_per_request_us(before: dict, after: dict, n: int) -> dict:
    """Each thread group's CPU per answered request (µs), the busiest first, and the whole process'."""
    per = {k: (after.get(k, 0.0) - before.get(k, 0.0)) / max(n, 1) * 1e6 for k in after}
    per = {k: round(v, 1) for k, v in sorted(per.items(), key=lambda kv: -kv[1]) if v > 0}
    return {"total": round(sum(per.values()), 1), "by_thread": per}


def rss_mb(pid: int) -> float | None:
    """The resident set size of ``pid`` in MB (None when it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class Service:
    """``rta-service serve`` with ``agents`` demo agents on a free loopback port; stopped on exit."""

    def __init__(self, agents: int, filter_kind: str, audit: bool = False):
        self.port = free_port()
        self._dir = tempfile.TemporaryDirectory(prefix="rta-soak-")
        cfg = os.path.join(self._dir.name, "soak.toml")
        with open(cfg, "w") as fh:
            fh.write(f'[scenario]\nfactory = "{DEMO}"\noptions = {{ n_agents = {int(agents)} }}\n'
                     f'[filter]\nkind = "{filter_kind}"\n')
        self.audit_path = os.path.join(self._dir.name, "audit.log") if audit else None
        self.p = subprocess.Popen([sys.executable, "-m", "rta_service.cli", "serve", "--config", cfg, "--service-name", SERVICE,
                                   "--listen", self.endpoint] + (["--audit-log", self.audit_path] if audit else []), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                                  env=dict(os.environ, PYTHONUNBUFFERED="1"))

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def wait_ready(self) -> None:
        for line in self.p.stdout:
            if line.startswith("READY"):
                threading.Thread(target=self.p.stdout.read, daemon=True).start()  # keep its pipe drained
                return
        raise SystemExit(f"the service exited before READY (rc={self.p.wait()})")

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(20)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(10)
        self._dir.cleanup()


class Outcomes:
    """Per request: when it left, when its first reply came, and what it was."""

    def __init__(self, n: int):
        self.sent = np.full(n, np.nan)
        self.planned = np.full(n, np.nan)
        self.answered = np.full(n, np.nan)
        self.kind = np.zeros(n, dtype=np.int8)  # 0 none yet, 1 OK, 2 service error, 3 Zenoh error (timeout)
        self.done = threading.Semaphore(0)

    def handler(self, zenoh, j: int):
        def on_reply(reply):
            if self.kind[j]:
                return
            self.answered[j] = time.perf_counter()
            if reply.ok is not None:
                self.kind[j] = 1
            else:
                body = reply.err.payload.to_bytes()
                self.kind[j] = 2 if body.startswith(b"{") else 3  # the service's {"error": ...}, or Zenoh's "Timeout"

        return zenoh.handlers.Callback(on_reply, self.done.release)


def _percentiles(ms: np.ndarray) -> dict:
    if not ms.size:
        return {"p50": None, "p90": None, "p99": None, "max": None}
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    return {"p50": round(float(p50), 3), "p90": round(float(p90), 3), "p99": round(float(p99), 3), "max": round(float(ms.max()), 3)}


def phase(session, zenoh, pid: int, agents: list[str], rate: float, seconds: float, options, seq0: int,
          abort: threading.Event) -> dict:
    """One open-loop phase at ``rate`` Hz per agent; the report of it. Sending stops at ``seconds`` (or
    at ``abort``) even when the sender fell behind: what it could not send is ``unsent`` (a client limit)."""
    from rta_service.service import protocol as P
    from rta_service.service.demo import make_scenario

    sc = make_scenario(len(agents))
    x0 = sc.initial_state()
    per_agent = max(1, int(round(rate * seconds)))
    n = per_agent * len(agents)
    out = Outcomes(n)
    keys = [f"rta/{SERVICE}/{a}/filter" for a in agents]
    enc = zenoh.Encoding("application/json")
    rss, stop_rss = [], threading.Event()

    def sample_rss():
        t0 = time.perf_counter()
        while not stop_rss.is_set():
            mb = rss_mb(pid)
            if mb is not None:
                rss.append((round(time.perf_counter() - t0, 3), round(mb, 2)))
            stop_rss.wait(options.rss_period)

    sampler = threading.Thread(target=sample_rss, daemon=True)
    sampler.start()
    cpu0, client_cpu0 = thread_cpu_s(pid), time.process_time()
    step = 1.0 / (rate * len(agents))
    t0 = time.perf_counter() + 0.05
    stop_at = t0 + seconds + 0.5
    sent = 0
    for j in range(n):  # request j: agent j % N, its (j // N)-th request
        a = j % len(agents)
        due = t0 + j * step
        now = time.perf_counter()
        if now > stop_at or abort.is_set():
            break
        if due > now:
            time.sleep(due - now)
        k = seq0 + j // len(agents)
        body = P.encode_filter_request(k, 0.01 * k, x0, [0.5, 0.1], sc.dt)
        out.planned[j] = due
        out.sent[j] = time.perf_counter()
        session.get(keys[a], out.handler(zenoh, j), payload=body, encoding=enc, timeout=options.timeout)
        sent += 1
    send_end = time.perf_counter()
    finished = 0
    deadline = time.monotonic() + options.timeout + 5.0
    while finished < sent and time.monotonic() < deadline:
        if out.done.acquire(timeout=0.1):
            finished += 1
    stop_rss.set()
    sampler.join(5)
    cpu1, client_cpu1 = thread_cpu_s(pid), time.process_time()
    ok = out.kind == 1
    rtt_ms = (out.answered[ok] - out.sent[ok]) * 1e3
    late_ms = options.late_ms if options.late_ms is not None else 1e3 / rate
    lag_ms = (out.sent[:sent] - out.planned[:sent]) * 1e3
    report = {
        "agents": len(agents), "rate_hz_per_agent": rate, "target_rate_hz": rate * len(agents), "seconds": seconds,
        "planned": int(n), "sent": int(sent), "unsent": int(n - sent), "answered": int(ok.sum()),
        "errors": int((out.kind == 2).sum()), "unanswered": int(sent - ok.sum() - (out.kind == 2).sum()),
        "late_ms": late_ms, "late": int((rtt_ms > late_ms).sum()),
        "round_trip_ms": _percentiles(rtt_ms),
        "achieved_rate_hz": round(float(ok.sum() / max(send_end - t0, 1e-9)), 1),
        "send_lag_ms": _percentiles(lag_ms),
        "rss": rss_report(rss),
        "client_rss_mb": rss_mb(os.getpid()),
        # where the time goes: the service's threads' CPU per answered request (the filter queries'
        # Python callback runs on Zenoh's threads), and this client's (it shares the machine)
        "service_cpu_us_per_request": cpu_per_request_us(cpu0, cpu1, int(ok.sum())),
        "client_cpu_us_per_request": round((client_cpu1 - client_cpu0) / max(int(ok.sum()), 1) * 1e6, 1),
    }
    return report


def rss_report(samples: list[tuple[float, float]]) -> dict:
    """The RSS samples, their growth (last − first) and least-squares slope in MB per minute."""
    out = {"samples": samples, "start_mb": None, "end_mb": None, "growth_mb": None, "slope_mb_per_min": None}
    if samples:
        t, mb = np.array(samples).T
        out.update(start_mb=float(mb[0]), end_mb=float(mb[-1]), growth_mb=round(float(mb[-1] - mb[0]), 3))
        if len(samples) >= 3 and t[-1] > t[0]:
            out["slope_mb_per_min"] = round(float(np.polyfit(t / 60.0, mb, 1)[0]), 4)
        late = t >= t[-1] / 2  # the second half: past the warm-up and the status' latency windows filling
        if late.sum() >= 3:
            out["slope_second_half_mb_per_min"] = round(float(np.polyfit(t[late] / 60.0, mb[late], 1)[0]), 4)
    return out


def run(options) -> dict:
    """Start the service, warm it, run every phase, stop the service; the report."""
    import zenoh

    from rta_service.service.client import RTAClient

    abort = threading.Event()

    def give_up():  # the run's hard stop: no more sending; if even the wind-down hangs, end it all
        abort.set()
        time.sleep(options.timeout + 30.0)
        svc.p.kill()
        os._exit(3)

    guard = threading.Timer(options.max_seconds, give_up)
    guard.daemon = True
    svc = Service(options.agents, options.filter_kind, options.audit)
    agents = [f"agent{i + 1}" for i in range(options.agents)]
    try:
        guard.start()
        svc.wait_ready()
        with RTAClient(connect=[svc.endpoint], service=SERVICE, timeout=options.timeout) as c:
            c.wait_ready(60.0)
            from rta_service.service.demo import make_scenario

            x0 = make_scenario(options.agents).initial_state()
            for a in agents:  # warm: every agent's path once, answered
                c.filter(a, x0, [0.5, 0.1], 0.05, t=0.0, seq=0)
            rates = [float(r) for r in options.ramp.split(",")] if options.ramp else [options.rate]
            phases, seq0, limit = [], 1, None
            for rate in rates:
                p = phase(c.session, zenoh, svc.p.pid, agents, rate, options.seconds, options, seq0, abort)
                st = c.status()  # the host's own time per decision (handle_filter), and the audit's state
                p["service_latency_us"] = st["counters"][agents[0]]["latency_us"]
                p["audit"] = {k: st["audit"].get(k) for k in ("enabled", "records_written", "dropped", "pending")}
                seq0 += p["sent"] // len(agents) + 1
                phases.append(p)
                overloaded = (p["unanswered"] > 0 or p["errors"] > 0 or p["unsent"] > 0
                              or p["late"] > options.late_limit * p["sent"])
                p["overloaded"] = bool(overloaded)
                if overloaded:
                    break
                limit = p["target_rate_hz"]
            alive = svc.p.poll() is None
    finally:
        svc.stop()
        guard.cancel()
    return {
        "bench": "service_soak", "filter_kind": options.filter_kind, "timeout_s": options.timeout,
        "machine": {"cpus": os.cpu_count(), "loadavg_1min": round(os.getloadavg()[0], 2)},
        "service_alive_at_end": alive, "phases": phases,
        "limit_rate_hz": limit if options.ramp else None,
        "first_overloaded_rate_hz": next((p["target_rate_hz"] for p in phases if p["overloaded"]), None),
        **({k: v for k, v in phases[0].items()} if not options.ramp else {}),
    }


def parse_args(argv: list[str] | None = None):
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--agents", type=int, default=50, help="agents (each its own control loop), default 50")
    p.add_argument("--rate", type=float, default=100.0, help="requests per second per agent, default 100")
    p.add_argument("--seconds", type=float, default=60.0, help="length of a phase, default 60")
    p.add_argument("--ramp", help="comma-separated per-agent rates, one phase each, stopping at the first overloaded one")
    p.add_argument("--timeout", type=float, default=1.0, help="per-request timeout in s, default 1.0")
    p.add_argument("--late-ms", type=float, default=None, help="a round trip over this is late (default: one period)")
    p.add_argument("--late-limit", type=float, default=0.01, help="ramp: the fraction of late requests that overloads, default 0.01")
    p.add_argument("--filter-kind", default="demo", choices=["demo", "explicit_asif"])
    p.add_argument("--audit", action="store_true", help="serve with --audit-log (in the run's temporary folder)")
    p.add_argument("--rss-period", type=float, default=1.0, help="s between RSS samples, default 1")
    p.add_argument("--max-seconds", type=float, default=None, help="hard stop for the whole run (default: phases + 120 s)")
    p.add_argument("--out", help="also write the JSON report to this file")
    o = p.parse_args(argv)
    if o.agents < 1 or o.rate <= 0 or o.seconds <= 0 or o.timeout <= 0:
        p.error("--agents, --rate, --seconds and --timeout must be positive")
    if o.max_seconds is None:
        o.max_seconds = o.seconds * (len(o.ramp.split(",")) if o.ramp else 1) + 120.0
    return o


def main(options) -> int:
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # a SIGTERM still stops the service (run's finally)
    report = run(options)
    text = json.dumps(report)
    print(text)
    if options.out:
        with open(options.out, "w") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(parse_args()))
