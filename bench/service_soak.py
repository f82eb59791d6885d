"""Load and soak of ``rta-service serve`` on loopback (issue 15): many agents, each a control loop
sending one filter request per period, for a bounded time; one JSON object out.

    python bench/service_soak.py                                  # 50 agents x 100 Hz x 60 s (the issue's profile)
    python bench/service_soak.py --agents 5 --rate 50 --seconds 10
    python bench/service_soak.py --ramp 20,40,80,160 --seconds 10  # per-agent rates, until requests are late or lost
    python bench/service_soak.py --filter-kind explicit_asif       # the library's JAX filter instead of the numpy demo

It starts its own service (the demo scenario with ``--agents`` agents, ``--filter-kind``, a free
port), warms it, then sends open loop: agent ``a``'s request ``k`` leaves at ``t0 + k/rate + a/(agents
rate)`` whether or not the one before was answered (what a control loop does), each with ``--timeout``.

The sender is lean, as a control loop written in C or Rust would be, so that the client's own CPU
does not hide the service's limit on a small machine: one Zenoh querier per agent (consolidation
NONE, the timeout set once), each agent's request encoded once (:class:`RequestTemplate`: msgpack
by default, ``seq`` and ``t`` patched in place; ``--encoding json`` formats the two numbers into the
fixed text), one reply callback run on Zenoh's receiving thread. Every reply is still checked
(:class:`ReplyCheck`): an OK reply decodes, is version 1, its key names the agent and its ``seq`` a
request of that agent sent and not yet answered, its ``status`` is ``ok``, ``intervening`` a bool,
and ``u`` has ``control_dim`` finite entries within the agent's control bounds (from the status'
``layout``); anything else is a ``bad`` reply, counted by reason. An error reply is ``refused``
when it is the service's typed ``{"error": code}`` (counted by code), else Zenoh's own (``Timeout``).

Reported: requests sent, answered, refused, bad, unanswered (no reply within the timeout, or none
at all), late (round trip over ``--late-ms``, default one period); round-trip percentiles; the
achieved rate; how late the sender itself was (to tell a client limit from a service one); the
service process' RSS over time and its least-squares slope in MB/min, over the whole phase and over
its second half (past the start and any overload's queues, whose high-water mark the allocator
keeps); where the service's time goes (``service_cpu_us_per_request``: each of its
threads' CPU per answered request, from ``/proc``: ``python`` is the Python threads, where the
filter callback runs; ``rx-``, ``tx-``, ``net-``, ``acc-`` Zenoh's own; ``service_latency_us``: the
host's own time per decision, from the status), and this client's CPU per request, whole process
and by thread (it shares the machine). ``--audit`` serves with ``--audit-log``; ``--spin-us`` with
``[service] spin_us``; ``--service-root DIR`` serves another tree's ``rta_service`` (same-run A/B
against a ``git archive`` of the code before a change). ``--ramp`` runs one phase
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
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import orjson

DEMO = "rta_service.service.demo:make_scenario"
SERVICE = "soak"
U_DES = (0.5, 0.1)  # every request's desired command: inside the bounds, so every reply is "ok"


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

    def __init__(self, agents: int, filter_kind: str, audit: bool = False, spin_us: int = 0,
                 service_root: str | None = None, zenoh_extra: dict | None = None):
        self.port = free_port()
        self._dir = tempfile.TemporaryDirectory(prefix="rta-soak-")
        cfg = os.path.join(self._dir.name, "soak.toml")
        with open(cfg, "w") as fh:
            fh.write(f'[scenario]\nfactory = "{DEMO}"\noptions = {{ n_agents = {int(agents)} }}\n'
                     f'[filter]\nkind = "{filter_kind}"\n' + (f"[service]\nspin_us = {int(spin_us)}\n" if spin_us else "")
                     + (f"[zenoh]\nextra = {{ {', '.join(f'{json.dumps(k)} = {json.dumps(v)}' for k, v in zenoh_extra.items())} }}\n"
                        if zenoh_extra else ""))
        self.audit_path = os.path.join(self._dir.name, "audit.log") if audit else None
        self.p = subprocess.Popen([sys.executable, "-m", "rta_service.cli", "serve", "--config", cfg, "--service-name", SERVICE,
                                   "--listen", self.endpoint] + (["--audit-log", self.audit_path] if audit else []), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                                  env=dict(os.environ, PYTHONUNBUFFERED="1",
                                           **({"PYTHONPATH": os.path.abspath(service_root)} if service_root else {})),
                                  # -m puts the working folder first on sys.path: the tree the service imports
                                  cwd=os.path.abspath(service_root) if service_root else None)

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


class RequestTemplate:
    """One agent's filter request, encoded once: only ``seq`` and ``t`` change per request.

    msgpack: ``seq`` as a uint64 (``0xcf`` + 8 bytes) and ``t`` as a float64 (``0xcb`` + 8 bytes) at
    fixed offsets, patched in place (valid msgpack whatever their values); JSON: the two numbers
    formatted between the fixed parts. Either way the body is what ``protocol.filter_request`` would
    send, which :meth:`check` asserts once per template (decoded and compared field by field)."""

    def __init__(self, x, u_des, dt: float, encoding: str):
        import msgpack

        self.encoding = encoding
        self.fields = {"x": [float(v) for v in x], "u_des": [float(v) for v in u_des], "dt": float(dt)}
        if encoding == "msgpack":
            pk = lambda v: msgpack.packb(v, use_bin_type=True)  # noqa: E731
            head = b"\x86" + pk("v") + pk(1) + pk("seq") + b"\xcf"  # a map of 6: v, seq, t, x, u_des, dt
            self.seq_at = len(head)
            head += bytes(8) + pk("t") + b"\xcb"
            self.t_at = len(head)
            self.buf = bytearray(head + bytes(8) + b"".join(pk(k) + pk(v) for k, v in self.fields.items()))
        else:
            tail = orjson.dumps(self.fields)[1:]  # '"x":[...],"u_des":[...],"dt":...}'
            self.json_parts = (b'{"v":1,"seq":', b',"t":', b"," + tail)

    def body(self, seq: int, t: float) -> bytes:
        if self.encoding == "msgpack":
            struct.pack_into(">Q", self.buf, self.seq_at, seq)
            struct.pack_into(">d", self.buf, self.t_at, t)
            return bytes(self.buf)
        a, b, c = self.json_parts
        return b"".join((a, str(seq).encode(), b, repr(float(t)).encode(), c))

    def check(self, seq: int, t: float) -> None:
        """The template's body decodes to the request ``protocol.filter_request`` builds (fail loudly)."""
        from rta_service.service import protocol as P

        codec = P.MSGPACK if self.encoding == "msgpack" else P.JSON
        got = P.loads(self.body(seq, t), codec)
        want = P.filter_request(seq, t, self.fields["x"], self.fields["u_des"], self.fields["dt"])
        if got != want or type(got["seq"]) is not int:
            raise SystemExit(f"request template is wrong: {got!r} != {want!r}")


class ReplyCheck:
    """Per request: when it left and when its OK reply came; every reply checked (the module's doc).

    ``on_reply`` runs on the client's Zenoh receiving thread, one callback for every query: the
    request a reply answers is found from its key (the agent) and its ``seq``, which is itself a
    check (a reply naming a request not sent, or one already answered, is ``bad``)."""

    def __init__(self, n: int, keys: list[str], seq0: int, encoding: str, bounds: list[tuple[list, list]]):
        import msgpack

        self.sent = np.full(n, np.nan)
        self.planned = np.full(n, np.nan)
        self.answered = np.full(n, np.nan)
        self.n_sent = 0  # requests out so far (the sender's; a reply beyond it is bad)
        self.agent_of = {k: a for a, k in enumerate(keys)}
        self.agents, self.seq0, self.bounds = len(keys), seq0, bounds
        self.decode = (lambda b: msgpack.unpackb(b, raw=False)) if encoding == "msgpack" else orjson.loads
        self.ok = self.zenoh_errors = 0
        self.check_cpu_s = 0.0  # the callback's own CPU (decode and checks), to tell it from Zenoh's
        self.refused: dict[str, int] = {}
        self.bad: dict[str, int] = {}

    def outcomes(self) -> int:
        return self.ok + self.zenoh_errors + sum(self.refused.values()) + sum(self.bad.values())

    def _bad(self, why: str) -> None:
        self.bad[why] = self.bad.get(why, 0) + 1

    def on_reply(self, reply) -> None:
        now, cpu = time.perf_counter(), time.thread_time()
        try:
            self._on_reply(reply, now)
        finally:
            self.check_cpu_s += time.thread_time() - cpu

    def _on_reply(self, reply, now: float) -> None:
        try:
            sample = reply.ok
            if sample is None:
                self._on_error(reply.err.payload.to_bytes())
                return
            a = self.agent_of.get(str(sample.key_expr))
            if a is None:
                return self._bad("key")
            msg = self.decode(sample.payload.to_bytes())
            if type(msg) is not dict or msg.get("v") != 1:
                return self._bad("not_v1")
            seq = msg.get("seq")
            j = (seq - self.seq0) * self.agents + a if type(seq) is int else -1
            if not 0 <= j < self.n_sent or self.answered[j] == self.answered[j]:  # not sent, or answered (not NaN)
                return self._bad("seq")
            if msg.get("status") != "ok" or type(msg.get("intervening")) is not bool:
                return self._bad("status")
            u, (lo, hi) = msg.get("u"), self.bounds[a]
            if type(u) is not list or len(u) != len(lo) or not all(
                    type(v) is float and l <= v <= h and math.isfinite(v) for v, l, h in zip(u, lo, hi)):
                return self._bad("u")
            self.answered[j] = now
            self.ok += 1
        except Exception:  # noqa: BLE001 - an undecodable reply is a bad one, never a lost callback
            self._bad("decode")

    def _on_error(self, body: bytes) -> None:
        """The service's typed ``{"v": 1, "error": code, "message": ...}`` (in the request's codec) is
        ``refused``; anything else is Zenoh's own error reply (``Timeout``: nobody answered in time)."""
        try:
            msg = self.decode(body)
        except Exception:  # noqa: BLE001 - not the service's: Zenoh's plain string
            msg = None
        if type(msg) is dict and type(msg.get("error")) is str:
            self.refused[msg["error"]] = self.refused.get(msg["error"], 0) + 1
        else:
            self.zenoh_errors += 1


def _percentiles(ms: np.ndarray) -> dict:
    if not ms.size:
        return {"p50": None, "p90": None, "p99": None, "max": None}
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    return {"p50": round(float(p50), 3), "p90": round(float(p90), 3), "p99": round(float(p99), 3), "max": round(float(ms.max()), 3)}


def phase(queriers: list, zenoh, pid: int, agents: list[str], rate: float, seconds: float, options, seq0: int,
          abort: threading.Event, bounds: list[tuple[list, list]]) -> dict:
    """One open-loop phase at ``rate`` Hz per agent; the report of it. Sending stops at ``seconds`` (or
    at ``abort``) even when the sender fell behind: what it could not send is ``unsent`` (a client limit)."""
    from rta_service.service.demo import make_scenario

    sc = make_scenario(len(agents))
    x0 = sc.initial_state()
    A = len(agents)
    per_agent = max(1, int(round(rate * seconds)))
    n = per_agent * A
    keys = [f"rta/{SERVICE}/{a}/filter" for a in agents]
    out = ReplyCheck(n, keys, seq0, options.encoding, bounds)
    templates = [RequestTemplate(x0, options.u_des, sc.dt, options.encoding) for _ in agents]
    templates[0].check(seq0, 0.01 * seq0)
    enc = zenoh.Encoding("application/msgpack" if options.encoding == "msgpack" else "application/json")
    callback = zenoh.handlers.Callback(out.on_reply, indirect=False)  # on Zenoh's thread: no thread hop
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
    cpu0, client_cpu0, client_threads0 = thread_cpu_s(pid), time.process_time(), thread_cpu_s(os.getpid())
    step = 1.0 / (rate * A)
    t0 = time.perf_counter() + 0.05
    stop_at = t0 + seconds + 0.5
    clock, sleep, sent_at, planned = time.perf_counter, time.sleep, out.sent, out.planned
    for j in range(n):  # request j: agent j % A, its (j // A)-th request
        a = j % A
        due = t0 + j * step
        now = clock()
        if now > stop_at or abort.is_set():
            break
        if due > now:
            sleep(due - now)
        k = seq0 + j // A
        body = templates[a].body(k, 0.01 * k)
        planned[j] = due
        out.n_sent = j + 1
        sent_at[j] = clock()
        queriers[a].get(callback, payload=body, encoding=enc)
    sent = out.n_sent
    send_end = time.perf_counter()
    deadline = time.monotonic() + options.timeout + 2.0  # a query's last word: its reply or Zenoh's Timeout
    while out.outcomes() < sent and time.monotonic() < deadline:
        time.sleep(0.02)
    stop_rss.set()
    sampler.join(5)
    cpu1, client_cpu1, client_threads1 = thread_cpu_s(pid), time.process_time(), thread_cpu_s(os.getpid())
    ok = out.answered[:sent] == out.answered[:sent]  # not NaN: an OK reply that passed every check
    rtt_ms = (out.answered[:sent][ok] - out.sent[:sent][ok]) * 1e3
    late_ms = options.late_ms if options.late_ms is not None else 1e3 / rate
    lag_ms = (out.sent[:sent] - out.planned[:sent]) * 1e3
    refused, bad = sum(out.refused.values()), sum(out.bad.values())
    return {
        "agents": A, "rate_hz_per_agent": rate, "target_rate_hz": rate * A, "seconds": seconds,
        "encoding": options.encoding,
        "planned": int(n), "sent": int(sent), "unsent": int(n - sent), "answered": int(ok.sum()),
        "refused": refused, "errors": refused, "refused_codes": dict(out.refused), "bad": bad, "bad_reasons": dict(out.bad),
        "zenoh_errors": out.zenoh_errors, "unanswered": int(sent - ok.sum() - refused - bad),
        "late_ms": late_ms, "late": int((rtt_ms > late_ms).sum()),
        "round_trip_ms": _percentiles(rtt_ms),
        "achieved_rate_hz": round(float(ok.sum() / max(send_end - t0, 1e-9)), 1),
        "send_lag_ms": _percentiles(lag_ms),
        "rss": rss_report(rss),
        "client_rss_mb": rss_mb(os.getpid()),
        # where the time goes: the service's threads' CPU per answered request, and this client's
        # (it shares the machine): the whole process', and by thread (rx- runs the reply callback)
        "service_cpu_us_per_request": cpu_per_request_us(cpu0, cpu1, int(ok.sum())),
        "client_cpu_us_per_request": round((client_cpu1 - client_cpu0) / max(int(ok.sum()), 1) * 1e6, 1),
        "client_cpu_by_thread": cpu_per_request_us(client_threads0, client_threads1, int(ok.sum())),
        "client_reply_check_us": round(out.check_cpu_s / max(out.outcomes(), 1) * 1e6, 1),  # of rx-: the decode and checks
    }


def control_bounds(agent_layout: dict) -> tuple[list, list]:
    """An agent's control bounds from the status' ``layout`` (``null``: unbounded)."""
    lo, hi = agent_layout["control_lower"], agent_layout["control_upper"]
    return ([-math.inf if v is None else float(v) for v in lo], [math.inf if v is None else float(v) for v in hi])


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
    from rta_service.service.config import ZenohSettings, zenoh_config

    abort = threading.Event()
    load_at_start = [round(v, 2) for v in os.getloadavg()]

    def give_up():  # the run's hard stop: no more sending; if even the wind-down hangs, end it all
        abort.set()
        time.sleep(options.timeout + 30.0)
        svc.p.kill()
        os._exit(3)

    guard = threading.Timer(options.max_seconds, give_up)
    guard.daemon = True
    svc = Service(options.agents, options.filter_kind, options.audit, options.spin_us, options.service_root,
                  options.zenoh_extra)
    agents = [f"agent{i + 1}" for i in range(options.agents)]
    try:
        guard.start()
        svc.wait_ready()
        # the client's session: the service's own Zenoh settings (the same --zenoh-extra: some, e.g.
        # lowlatency, must match on both ends), listening on nothing
        # (listen/endpoints []: an empty ``listen`` is Zenoh's default, a random port the service would link back to)
        settings = ZenohSettings(mode="peer", listen=[], connect=[svc.endpoint],
                                 extra={"listen/endpoints": [], **(options.zenoh_extra or {})})
        session = zenoh.open(zenoh_config(settings))
        with RTAClient(session=session, service=SERVICE, timeout=options.timeout) as c:
            c.wait_ready(60.0)
            from rta_service.service.demo import make_scenario

            x0 = make_scenario(options.agents).initial_state()
            for a in agents:  # warm: every agent's path once, answered
                c.filter(a, x0, U_DES, 0.05, t=0.0, seq=0)
            # one querier per agent for every phase, declared before any is measured: each costs the
            # service ~0.2 MB once (Zenoh's interest state), which would otherwise look like growth
            queriers = [session.declare_querier(f"rta/{SERVICE}/{a}/filter", consolidation=zenoh.ConsolidationMode.NONE,
                                                timeout=options.timeout) for a in agents]
            layout = c.status()["layout"]["agents"]  # each agent's control bounds: what every reply is checked against
            bounds = [control_bounds(layout[a]) for a in agents]
            time.sleep(1.0)  # the declarations settle in the service
            rates = [float(r) for r in options.ramp.split(",")] if options.ramp else [options.rate]
            phases, seq0, limit = [], 1, None
            for rate in rates:
                p = phase(queriers, zenoh, svc.p.pid, agents, rate, options.seconds, options, seq0, abort, bounds)
                st = c.status()  # the host's own time per decision (handle_filter), and the audit's state
                p["service_latency_us"] = st["counters"][agents[0]]["latency_us"]
                p["audit"] = {k: st["audit"].get(k) for k in ("enabled", "records_written", "dropped", "pending")}
                seq0 += p["sent"] // len(agents) + 1
                phases.append(p)
                overloaded = (p["unanswered"] > 0 or p["refused"] > 0 or p["bad"] > 0 or p["unsent"] > 0
                              or p["late"] > options.late_limit * p["sent"])
                p["overloaded"] = bool(overloaded)
                if overloaded:
                    break
                limit = p["target_rate_hz"]
            alive = svc.p.poll() is None
        session.close()
    finally:
        svc.stop()
        guard.cancel()
    return {
        "bench": "service_soak", "filter_kind": options.filter_kind, "timeout_s": options.timeout,
        "spin_us": options.spin_us, "service_root": options.service_root, "zenoh_extra": options.zenoh_extra,
        "machine": {"cpus": os.cpu_count(), "loadavg": [round(v, 2) for v in os.getloadavg()],
                    "loadavg_at_start": load_at_start},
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
    p.add_argument("--encoding", default="msgpack", choices=["msgpack", "json"], help="the requests' codec, default msgpack")
    p.add_argument("--spin-us", type=int, default=0, help="serve with [service] spin_us = N (the low-latency option), default 0")
    p.add_argument("--zenoh-extra", type=json.loads, metavar="JSON", help="raw Zenoh keys for the service ([zenoh] extra) "
                   "and the client alike, e.g. '{\"transport/unicast/lowlatency\": true, \"transport/unicast/qos/enabled\": false}'")
    p.add_argument("--service-root", metavar="DIR", help="serve the rta_service found in DIR (PYTHONPATH), e.g. a git archive "
                                                          "of the code before a change: a same-run A/B")
    p.add_argument("--u-des", type=lambda s: tuple(float(v) for v in s.split(",")), default=U_DES, metavar="UX,UY",
                   help=f"every request's desired command, default {U_DES[0]},{U_DES[1]} (the fault trigger 1234.5,0 "
                        "makes every reply a fail-safe: each counted bad, the checks' own test)")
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
