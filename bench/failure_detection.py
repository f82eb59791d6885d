"""What a stopped or killed service costs its clients (loopback), the figures in docs/operations.md.

Two measurements, each printing one JSON object per line:

* ``peer``: one ``rta-service serve`` (peer mode, ``--lease-ms``), a client sending
  requests back to back (``--timeout`` each); the service is sent ``--signal`` (STOP or
  KILL). Reports when the client first got ``RTAUnavailable`` and what it got before.
* ``router``: ``rta-service router`` and two replicas behind it (client mode); a client at
  ``--rate`` Hz; one replica is sent ``--signal`` after ``--before`` s. Reports the answered
  and failed requests per 1 s window and the worst latency, before and after.

    python bench/failure_detection.py peer --signal STOP --lease-ms 1000
    python bench/failure_detection.py router --signal STOP --rate 100

Every process started here is ended (SIGKILL) before it exits.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time

from fleet import DEMO, Fleet, ep, free_port


def _request(c, x, dt, k):
    return c.filter("agent1", x, [0.1, 0.0], dt, t=float(k), seq=k)


def peer(args) -> dict:
    from rta_service.service.client import RTAClient, RTAError, RTAUnavailable
    from rta_service.service.demo import make_scenario

    sc = make_scenario()
    x = sc.initial_state()
    port = free_port()
    with Fleet() as fleet:
        svc = fleet.start("serve", "--scenario", DEMO, "--filter-kind", "demo", "--listen", ep(port),
                          "--lease-ms", str(args.lease_ms))
        with RTAClient(connect=[ep(port)], timeout=args.timeout) as c:
            c.wait_ready(30)
            _request(c, x, sc.dt, 0)
            os.kill(svc.pid, getattr(signal, "SIG" + args.signal))
            t0 = time.monotonic()
            seen: dict[str, int] = {}
            detected = None
            k = 1
            while time.monotonic() - t0 < args.lease_ms / 1000 + 15:
                try:
                    _request(c, x, sc.dt, k)
                    seen["ok"] = seen.get("ok", 0) + 1
                except RTAUnavailable:
                    detected = time.monotonic() - t0
                    break
                except RTAError as exc:
                    seen[type(exc).__name__] = seen.get(type(exc).__name__, 0) + 1
                k += 1
            return {"measure": "peer", "signal": args.signal, "lease_ms": args.lease_ms, "timeout_s": args.timeout,
                    "unavailable_after_s": None if detected is None else round(detected, 3), "before_that": seen}


def router(args) -> dict:
    from rta_service.service.client import RTAClient, RTAError
    from rta_service.service.demo import make_scenario

    sc = make_scenario()
    x = sc.initial_state()
    rport = free_port()
    with Fleet() as fleet:
        fleet.start("router", "--listen", ep(rport))
        extra = ["--lease-ms", str(args.lease_ms)]
        reps = [fleet.start("serve", "--scenario", DEMO, "--filter-kind", "demo", "--zenoh-mode", "client",
                            "--connect", ep(rport), *extra, ready=False) for _ in range(2)]
        for p in reps:  # both start up at once
            p.wait_line("READY")
        with RTAClient(connect=[ep(rport)], mode="client", timeout=args.timeout) as c:
            c.wait_ready(30)
            end = time.monotonic() + 10
            standby_pid = None
            while time.monotonic() < end and standby_pid is None:
                try:
                    sts = c.status_all(timeout=1.0)
                except RTAError:
                    continue
                # the survivor must be the leader: signal the standby (only the leader decides)
                roles = {st["instance"]["pid"]: (st.get("replica") or {}).get("role") for st in sts}
                if len(sts) == 2 and sorted(map(str, roles.values())) == ["leader", "standby"]:
                    standby_pid = next(pid for pid, role in roles.items() if role == "standby")
            if standby_pid is None:
                raise SystemExit("failure_detection: the two replicas did not settle on a leader and a standby")
            period = 1.0 / args.rate
            windows: dict[int, dict] = {}
            t0 = time.monotonic()
            hit = False
            k = 0
            while (now := time.monotonic() - t0) < args.before + args.after:
                if not hit and now >= args.before:
                    os.kill(standby_pid, getattr(signal, "SIG" + args.signal))
                    hit = True
                a = time.monotonic()
                try:
                    ok = _request(c, x, sc.dt, k).status == "ok"
                except RTAError:
                    ok = False
                took = time.monotonic() - a
                w = windows.setdefault(math.floor(now - args.before), {"answered": 0, "failed": 0, "worst_ms": 0.0})
                w["answered" if ok else "failed"] += 1
                w["worst_ms"] = round(max(w["worst_ms"], took * 1000), 1)
                k += 1
                time.sleep(max(0.0, period - took))
            return {"measure": "router", "signal": args.signal, "rate_hz": args.rate, "lease_ms": args.lease_ms,
                    "timeout_s": args.timeout, "windows_s_from_signal": {f"[{i},{i + 1})": w for i, w in sorted(windows.items())}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("measure", choices=("peer", "router"))
    ap.add_argument("--signal", choices=("STOP", "KILL"), default="STOP")
    ap.add_argument("--lease-ms", dest="lease_ms", type=int, default=1000)
    ap.add_argument("--timeout", type=float, default=None, help="per-request timeout, s (default: peer 0.3, router 0.5)")
    ap.add_argument("--rate", type=float, default=100.0, help="router: the client's request rate, Hz")
    ap.add_argument("--before", type=float, default=3.0, help="router: seconds before the signal")
    ap.add_argument("--after", type=float, default=5.0, help="router: seconds after it")
    args = ap.parse_args(argv)
    if args.timeout is None:
        args.timeout = 0.3 if args.measure == "peer" else 0.5
    print(json.dumps(peer(args) if args.measure == "peer" else router(args)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
