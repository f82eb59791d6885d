"""The low-latency option's same-run A/B (``[service] spin_us``, docs/configuration.md).

Two services of one scenario, one with ``spin_us = 0`` (the default) and one with ``spin_us = N``,
one client pacing a single agent at 1 kHz against each in alternating rounds (the order swapped
every round, so both see the same machine). Per round and service: the round trip p50/p99 in this
process, the service's own time per request (the replies' ``latency_us``), the service process's
CPU over the round (``/proc/<pid>/stat``, all its threads, as a fraction of one core), and its
CPU over 1 s of idle that starts once the spin window has run out. Medians over the rounds.

    python bench/service_latency.py --spin-ab [--spin-us 1500] [--rounds 10] [--n 1000]
    python bench/low_latency_ab.py [same flags]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np

from service_latency import stop_all, wait_ready as _wait_ready  # bench/, beside this script

_TICK = os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_seconds(pid: int) -> float:
    """A process's user + system CPU time (every thread), from /proc/<pid>/stat."""
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()  # after the command name, which may hold spaces
    return (int(fields[11]) + int(fields[12])) / _TICK  # utime, stime (fields 14, 15 of stat(5))


def paced_1khz(call, n: int, period: float = 0.001) -> list[float]:
    """``call(k)`` every ``period`` s (the client's own sleep, then a short wait); round trip of each."""
    lat, nxt = [], time.perf_counter()
    for k in range(n):
        nxt += period
        t0 = time.perf_counter()
        call(k)
        lat.append(time.perf_counter() - t0)
        left = nxt - time.perf_counter()
        if left > 0.0003:
            time.sleep(left - 0.0002)
        while time.perf_counter() < nxt:
            pass
    return lat


def _serve(spec: str, cfg_text: str, port: int, name: str, tmp: str) -> tuple[subprocess.Popen, str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    path = os.path.join(tmp, f"{name}.toml")
    with open(path, "w") as fh:
        fh.write(cfg_text)
    p = subprocess.Popen([sys.executable, "-m", "rta_service.cli", "serve", "--config", path, "--service-name", name,
                          "--listen", f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                         text=True, env=env)
    return p, path


def low_latency_ab(spec: str, scenario_toml: str, n: int, rounds: int, spin_us: int) -> dict:
    """The A/B (module docstring): ``scenario_toml`` is the [scenario]/[filter] part of both configs;
    each service has a client session of its own."""
    import zenoh

    from rta_service.service.client import RTAClient
    from rta_service.service.config import ZenohSettings, zenoh_config
    from rta_service.service.scenario import load_scenario

    sc = load_scenario(spec, {"n_agents": 5} if ":" in spec else {})
    agent = list(sc.agents)[0]
    x = np.asarray(sc.initial_state(), dtype=np.float64)
    u = np.asarray(sc.primary(agent, x, 0.0), dtype=np.float64) if hasattr(sc, "primary") else np.zeros(sc.control_dim)
    dt = float(sc.dt)
    spins = {"off": 0, "on": spin_us}
    ports = {m: free_port() for m in spins}
    with tempfile.TemporaryDirectory() as tmp:
        procs = {m: _serve(spec, f"[service]\nspin_us = {s}\n{scenario_toml}", ports[m], f"spin{m}", tmp)[0]
                 for m, s in spins.items()}
        sessions = []
        try:
            for p in procs.values():
                _wait_ready(p)
            for m in spins:
                sessions.append(zenoh.open(zenoh_config(ZenohSettings(listen=[], connect=[f"tcp/127.0.0.1:{ports[m]}"]))))
            clients = {m: RTAClient(session=sess, service=f"spin{m}", timeout=2.0) for m, sess in zip(spins, sessions)}
            for c in clients.values():
                c.wait_ready(60)
            seq = {m: 0 for m in spins}
            service_us: dict[str, list[float]] = {m: [] for m in spins}
            us: dict[str, list[float]] = {m: [] for m in spins}

            def make(mode):
                def one(k):
                    seq[mode] += 1
                    r = clients[mode].filter(agent, x, u, dt, t=seq[mode] * dt, seq=seq[mode])
                    service_us[mode].append(r.latency_us)
                    us[mode].append(r.u)
                return one

            calls = {m: make(m) for m in spins}
            for m in spins:  # warm both paths (and the client's)
                paced_1khz(calls[m], 300)
            res = {k: {m: [] for m in spins} for k in ("p50", "p99", "service_p50", "cpu", "idle_cpu")}
            for r in range(rounds):
                for mode in (("off", "on") if r % 2 == 0 else ("on", "off")):
                    pid, start = procs[mode].pid, len(service_us[mode])
                    c0, w0 = cpu_seconds(pid), time.perf_counter()
                    lat = np.asarray(paced_1khz(calls[mode], n)) * 1e6
                    res["cpu"][mode].append((cpu_seconds(pid) - c0) / (time.perf_counter() - w0))
                    res["p50"][mode].append(float(np.percentile(lat, 50)))
                    res["p99"][mode].append(float(np.percentile(lat, 99)))
                    res["service_p50"][mode].append(float(np.percentile(service_us[mode][start:], 50)))
                    time.sleep(spin_us * 1e-6 + 0.05)  # past the spin window: the worker blocks again
                    c0, w0 = cpu_seconds(pid), time.perf_counter()
                    time.sleep(1.0)
                    res["idle_cpu"][mode].append((cpu_seconds(pid) - c0) / (time.perf_counter() - w0))
            same = all(np.array_equal(a, b) for a, b in zip(us["off"], us["on"]))
        finally:
            for sess in sessions:
                sess.close()
            stop_all(procs.values())
    med = {k: {m: round(float(np.median(v[m])), 3 if k.endswith("cpu") else 1) for m in spins} for k, v in res.items()}
    return {"spin_us": spin_us, "rounds": rounds, "requests_per_round": n, "rate_hz": 1000, "agent": agent,
            "load_average": os.getloadavg(), "cpu_count": os.cpu_count(),
            "rtt_p50_us": med["p50"], "rtt_p99_us": med["p99"], "service_side_p50_us": med["service_p50"],
            "service_cpu_cores": med["cpu"], "service_idle_cpu_cores": med["idle_cpu"],
            "rtt_p50_change_fraction": round((med["p50"]["on"] - med["p50"]["off"]) / med["p50"]["off"], 4),
            "same_commands": same,
            "rounds_us": {k: {m: [round(v, 1) for v in res[k][m]] for m in spins} for k in ("p50", "service_p50")},
            "rounds_cpu_cores": {m: [round(v, 3) for v in res["cpu"][m]] for m in spins}}


def scenario_toml(spec: str) -> str:
    return (f"[scenario]\nfactory = '{spec}'\noptions = {{ n_agents = 5 }}\n" if ":" in spec
            else f"[scenario]\nname = '{spec}'\n")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="inspection")
    ap.add_argument("--spin-us", dest="spin_us", type=int, default=1500)
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--n", type=int, default=1000, help="requests per round at 1 kHz")
    a = ap.parse_args()
    print(json.dumps(low_latency_ab(a.scenario, scenario_toml(a.scenario), a.n, a.rounds, a.spin_us), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
