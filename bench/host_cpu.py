"""The service host's own CPU per filter request, in one process, no transport: ``ServiceHost.handle_filter``
on encoded requests back to back (hot caches), the median of ``time.thread_time`` per call; one JSON
line per round.

    python bench/host_cpu.py                                     # demo filter, 50 agents, msgpack
    python bench/host_cpu.py --filter-kind explicit_asif --n 4000
    python bench/host_cpu.py --baseline /tmp/base               # same-run A/B: rounds alternate with DIR's rta_service

``--baseline DIR`` runs every other round in a child process importing ``rta_service`` from DIR (e.g.
``git archive <rev> rta_service | tar -x -C DIR``), so both trees are measured under the same load.
Every request is answered OK (asserted): the figure is the cost of the full path (decode and
validation, seq/t rules, the filter, the bound check, counters, latency window, audit hook, encode).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time


def measure(kind: str, encoding: str, agents: int, n: int) -> dict:
    import rta_service
    from rta_service.service import protocol as P
    from rta_service.service.config import ServiceConfig
    from rta_service.service.demo import make_scenario
    from rta_service.service.host import ServiceHost

    sc = make_scenario(agents)
    host = ServiceHost(sc, ServiceConfig(filter_kind=kind))
    host.warmup()
    x0 = sc.initial_state()
    enc = P.MSGPACK if encoding == "msgpack" else P.JSON
    bodies = [P.dumps(P.filter_request(k + 1, 0.01 * (k + 1), x0, [0.5, 0.1], sc.dt), enc) for k in range(n)]
    host.reset()
    cpu, clock = [], time.thread_time
    for body in bodies:
        t0 = clock()
        ok, reply, _ = host.handle_filter("agent1", body, enc)
        cpu.append(clock() - t0)
        if not ok:
            raise SystemExit(f"request refused: {reply!r}")
    return {"tree": os.path.dirname(os.path.dirname(rta_service.__file__)), "filter_kind": kind, "encoding": encoding,
            "agents": agents, "n": n, "median_us": round(statistics.median(cpu) * 1e6, 2),
            "mean_us": round(statistics.fmean(cpu) * 1e6, 2), "loadavg_1min": round(os.getloadavg()[0], 2)}


def main(options) -> int:
    own = ["--filter-kind", options.filter_kind, "--encoding", options.encoding, "--agents", str(options.agents),
           "--n", str(options.n), "--rounds", "1"]
    for _ in range(options.rounds):
        print(json.dumps(measure(options.filter_kind, options.encoding, options.agents, options.n)), flush=True)
        if options.baseline:  # the other tree, in a child that imports it first
            env = dict(os.environ, PYTHONPATH=os.path.abspath(options.baseline))
            subprocess.run([sys.executable, os.path.abspath(__file__), *own], env=env, check=True)
    return 0


def parse_args(argv: list[str] | None = None):
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--filter-kind", default="demo", choices=["demo", "explicit_asif"])
    p.add_argument("--encoding", default="msgpack", choices=["msgpack", "json"])
    p.add_argument("--agents", type=int, default=50, help="agents of the demo scenario (the state's size), default 50")
    p.add_argument("--n", type=int, default=20000, help="requests per round, default 20000")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--baseline", metavar="DIR", help="alternate the rounds with the rta_service in DIR")
    return p.parse_args(argv)


if __name__ == "__main__":
    sys.exit(main(parse_args()))
