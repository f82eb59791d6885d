"""What a failover between two replicas costs a 100 Hz client (loopback), the figures in docs/operations.md.

For each topology (``--mode``: ``peer``, two peers on loopback, the client connected to both;
``router``, two replicas in client mode behind ``rta-service router``) and each ``--signal``
(KILL: kill -9; STOP: SIGSTOP) it starts a fresh fleet and:

1. starts one replica and measures the client's latency at ``--rate`` Hz for ``--baseline`` s
   (``one_replica``), then starts the second, waits until it stands by, and measures again
   (``two_replicas``): the same-run baseline, p50/p99 in ms;
2. sends the signal to the leader after ``--before`` s of the loop and runs ``--after`` s more.

The loop has one slot per period; a slot whose request did not come back OK (a timeout, no
answer, or no time left to send it) is lost. Each line of output is one JSON object:
``lost`` (slots after the signal without an OK answer), ``longest_gap_s`` (between two OK
answers, over the whole loop), ``first_new_leader_s`` (from the signal to the first OK answer
from another replica, by the reply's attachment), ``outcomes`` after the signal.

    python bench/replica_failover.py                      # both modes, both signals, lease 1000 ms
    python bench/replica_failover.py --mode router --signal STOP --lease-ms 300

Self-stopping: every process started here is SIGKILLed (resumed first) before it exits.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import sys
import time

from fleet import DEMO, Fleet, ep, free_port


def _roles(c) -> dict[int, str]:
    from rta_service.service.client import RTAError

    try:
        return {st["instance"]["pid"]: st["replica"]["role"] for st in c.status_all(timeout=0.5)}
    except RTAError:
        return {}


def _wait_roles(c, want: int, timeout: float = 30.0) -> dict[int, str]:
    """Until ``want`` replicas answer status and exactly one of them leads."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        roles = _roles(c)
        if len(roles) == want and list(roles.values()).count("leader") == 1:
            return roles
        time.sleep(0.05)
    raise SystemExit(f"no {want} replicas with one leader within {timeout} s: {_roles(c)}")


class Loop:
    """The client's request loop: one slot per period, seq and t from the slot."""

    def __init__(self, c, x, dt, rate, timeout):
        self.c, self.x, self.dt = c, x, dt
        self.period, self.timeout = 1.0 / rate, timeout
        self.k = 0

    def run(self, seconds: float, at=None, action=None) -> list[dict]:
        """Slots for ``seconds``; ``action()`` once at ``at`` s. Each record: slot time, outcome,
        replica, latency."""
        from rta_service.service.client import RTAError

        out, t0, fired = [], time.monotonic(), action is None
        base = self.k
        while (now := time.monotonic()) - t0 < seconds:
            if not fired and now - t0 >= at:
                action()
                fired = True
                out.append({"t": time.monotonic() - t0, "outcome": "signal"})
            slot = t0 + (self.k - base) * self.period
            if now < slot:
                time.sleep(slot - now)
            elif now >= slot + self.period:  # no time left for this slot: it is lost
                out.append({"t": now - t0, "outcome": "skipped"})
                self.k += 1
                continue
            a = time.monotonic()
            rec = {"t": a - t0}
            try:
                r = self.c.filter("agent1", self.x, [0.1, 0.0], self.dt, t=self.k * self.period, seq=self.k,
                                  timeout=self.timeout)
                rec.update(outcome="ok" if r.status == "ok" else r.status, replica=r.replica)
            except RTAError as exc:
                rec.update(outcome=type(exc).__name__)
            rec["done"] = time.monotonic() - t0
            rec["ms"] = (time.monotonic() - a) * 1000
            out.append(rec)
            self.k += 1
        return out


def _latency(recs: list[dict]) -> dict:
    ms = sorted(r["ms"] for r in recs if r["outcome"] == "ok")
    if not ms:
        return {"n": 0}
    return {"n": len(ms), "p50_ms": round(statistics.median(ms), 3), "p99_ms": round(ms[int(0.99 * (len(ms) - 1))], 3),
            "lost": sum(r["outcome"] != "ok" for r in recs)}


def _failover(recs: list[dict], old: str | None) -> dict:
    i = next(i for i, r in enumerate(recs) if r["outcome"] == "signal")
    t_sig, after = recs[i]["t"], [r for r in recs[i + 1:]]
    done = [r["done"] for r in recs if r["outcome"] == "ok"]
    gaps = [b - a for a, b in zip(done, done[1:])]
    first_new = next((r["done"] - t_sig for r in after if r["outcome"] == "ok" and r.get("replica") != old), None)
    outcomes: dict[str, int] = {}
    for r in after:
        outcomes[r["outcome"]] = outcomes.get(r["outcome"], 0) + 1
    return {"slots_after_signal": len(after), "lost": sum(r["outcome"] != "ok" for r in after),
            "longest_gap_s": round(max(gaps), 3) if gaps else None,
            "first_new_leader_s": None if first_new is None else round(first_new, 3), "outcomes": outcomes,
            "ok_from_old_leader_after_signal": sum(r["outcome"] == "ok" and r.get("replica") == old for r in after)}


def measure(mode: str, sig: str, args) -> dict:
    from rta_service.service.client import RTAClient
    from rta_service.service.demo import make_scenario

    sc = make_scenario()
    lease = ["--lease-ms", str(args.lease_ms)]
    serve = ["serve", "--scenario", DEMO, "--filter-kind", "demo", "--no-warmup", *lease]
    with Fleet() as fleet:
        if mode == "router":
            rport = free_port()
            fleet.start("router", "--listen", ep(rport), *lease)
            where = [ep(rport)]
            reps = [lambda: fleet.start(*serve, "--zenoh-mode", "client", "--connect", ep(rport))] * 2
            client = RTAClient(connect=where, mode="client", timeout=args.timeout, lease_ms=args.lease_ms)
        else:
            p1, p2 = free_port(), free_port()
            reps = [lambda: fleet.start(*serve, "--listen", ep(p1)),
                    lambda: fleet.start(*serve, "--listen", ep(p2), "--connect", ep(p1))]
            first = reps[0]()
            client = RTAClient(connect=[ep(p1), ep(p2)], timeout=args.timeout, lease_ms=args.lease_ms)
        with client as c:
            if mode == "router":
                first = reps[0]()
            c.wait_ready(30)
            _wait_roles(c, 1)
            loop = Loop(c, sc.initial_state(), sc.dt, args.rate, args.timeout)
            one = _latency(loop.run(args.baseline))
            reps[1]()
            roles = _wait_roles(c, 2)
            assert roles[first.pid] == "leader", roles  # the running leader was not preempted
            two = _latency(loop.run(args.baseline))
            old = next(st["replica"]["zid"] for st in c.status_all(timeout=0.5) if st["instance"]["pid"] == first.pid)
            recs = loop.run(args.before + args.after, at=args.before,
                            action=lambda: os.kill(first.pid, getattr(signal, "SIG" + sig)))
            return {"bench": "replica_failover", "mode": mode, "signal": sig, "lease_ms": args.lease_ms,
                    "rate_hz": args.rate, "timeout_s": args.timeout,
                    "baseline": {"one_replica": one, "two_replicas": two}, **_failover(recs, old)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mode", choices=("peer", "router", "both"), default="both")
    ap.add_argument("--signal", choices=("KILL", "STOP", "both"), default="both")
    ap.add_argument("--lease-ms", dest="lease_ms", type=int, default=1000, help="every process's Zenoh lease")
    ap.add_argument("--rate", type=float, default=100.0, help="the client's request rate, Hz")
    ap.add_argument("--timeout", type=float, default=0.05, help="per-request timeout, s")
    ap.add_argument("--baseline", type=float, default=2.0, help="s of the loop with one, then two replicas")
    ap.add_argument("--before", type=float, default=1.0, help="s of the loop before the signal")
    ap.add_argument("--after", type=float, default=3.0, help="s of the loop after it")
    args = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # a stopped bench still ends its fleet
    for mode in ("peer", "router") if args.mode == "both" else (args.mode,):
        for sig in ("KILL", "STOP") if args.signal == "both" else (args.signal,):
            print(json.dumps(measure(mode, sig, args)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
