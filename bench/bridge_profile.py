"""Where the bridge's added latency goes: each filtered setpoint stamped at every step, bridge and service.

    python bench/bridge_profile.py --rounds 2 --count 300

The rig of ``bench/bridge_latency.py`` (one vehicle, velocity setpoints at 50 Hz, a hovering
autopilot), filtered rounds only, with the service started as ``bench/bridge_profile_service.py``
(the stream path stamped in the service process) and the bridge's decider stamped here. Both stamp
with ``time.perf_counter()`` (CLOCK_MONOTONIC, one clock for every process on the host), so the
spans between processes (the two Zenoh hops) are measured, not inferred. Prints one JSON object: the
p50 (and p90) of each span in ms, in order along the path, their p50 sum, and the end-to-end p50.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import sys
import tempfile
import time

import numpy as np

import bridge_latency as BL
from rta_mavlink.bridge import Bridge
from rta_mavlink.decider import ServiceDecider
from rta_mavlink.loopback import free_tcp_port
from rta_service_testing.child_process import ChildProcess, python_env

clock = time.perf_counter
HERE = os.path.dirname(os.path.abspath(__file__))
# (name, from, to): the path of one setpoint; "b." stamps are the bridge's, "s." the service's
SPANS = (
    ("bridge: setpoint read -> desired put (parse, checks, desired, JSON)", "b.t_in", "b.put0"),
    ("bridge: the desired put call", "b.put0", "b.put1"),
    ("zenoh hop 1: put -> service's receiving thread", "b.put0", "s.rx"),
    ("service: receiving thread -> stream worker (queue, wake-up)", "s.rx", "s.worker"),
    ("service: worker -> filter call (decode, assembly, freshness)", "s.worker", "s.filter0"),
    ("service: the filter (rta.filter + reply dict + bounds check)", "s.filter0", "s.filter1"),
    ("service: filter -> safe put (seq/t, counters, audit row)", "s.filter1", "s.pub0"),
    ("service: encode + the safe put call", "s.pub0", "s.pub1"),
    ("zenoh hop 2: safe put -> bridge's receiving thread", "s.pub0", "b.rx"),
    ("bridge: reply parsed (FilterReply.from_message)", "b.rx", "b.parsed"),
    ("bridge: queue -> the waiting bridge thread (wake-up)", "b.parsed", "b.woken"),
    ("bridge: checks -> the original/safe setpoint written", "b.woken", "b.out"),
)


class _Pub:
    def __init__(self, pub, stamps: dict):
        self._pub, self._stamps = pub, stamps

    def put(self, payload):
        self._stamps["put0"] = clock()
        self._pub.put(payload)
        self._stamps["put1"] = clock()

    def undeclare(self):
        self._pub.undeclare()


class StampedDecider(ServiceDecider):
    """The decider with each decision's steps stamped (``stamps``: seq -> {name: perf_counter})."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.stamps: dict[int, dict] = {}
        self.cur: dict = {}
        self._desired_pub = _Pub(self._desired_pub, self.cur)
        cur = self.cur

        class Replies(queue.SimpleQueue):  # stamps when the waiting thread has the reply
            def get(self, *a, **k):
                r = super().get(*a, **k)
                cur["woken"] = clock()
                return r

        self._replies = Replies()

    def _on_sample(self, sample):
        self.cur["rx"] = clock()
        super()._on_sample(sample)

    def _on_safe(self, reply):
        if reply.seq == self._waiting:
            self.cur["parsed"] = clock()
        super()._on_safe(reply)

    def decide(self, u_des, dt, wait):
        reply = super().decide(u_des, dt, wait)
        self.stamps[reply.seq] = dict(self.cur)
        self.last_seq = reply.seq
        return reply


_bridge_decide = Bridge._decide


def _stamped_bridge_decide(self, sp, t_in):
    d = self.decider
    if isinstance(d, StampedDecider):
        d.last_seq = None
        d.cur.clear()
        d.cur["t_in"] = t_in
    _bridge_decide(self, sp, t_in)
    if isinstance(d, StampedDecider) and d.last_seq is not None:
        d.stamps[d.last_seq]["out"] = clock()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--count", type=int, default=300)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--hot-streams-us", type=int, default=0,
                    help="experiment: the service's stream samples on one thread that busy-polls this long (µs)")
    ap.add_argument("--unix", action="store_true", help="the service listens on a unix socket (unixsock-stream)")
    args = ap.parse_args(argv)
    Bridge._decide = _stamped_bridge_decide
    with tempfile.TemporaryDirectory(prefix="rta-bridge-profile-") as tmp:
        cfg, out = os.path.join(tmp, "svc.toml"), os.path.join(tmp, "service_stamps.json")
        with open(cfg, "w") as fh:
            fh.write(BL.SERVICE_CONFIG)
        endpoint = (f"unixsock-stream/{os.path.join(tmp, 'svc.sock')}" if args.unix
                    else f"tcp/127.0.0.1:{free_tcp_port()}")
        cmd = [sys.executable, os.path.join(HERE, "bridge_profile_service.py"), out,
               "serve", "--config", cfg, "--listen", endpoint]
        extra = {"RTA_PROFILE_HOT_STREAMS": str(args.hot_streams_us)} if args.hot_streams_us else {}
        service = ChildProcess(cmd, err_path=os.path.join(tmp, "service.err"), env=python_env(extra))
        bridge_stamps: dict[int, dict] = {}
        e2e = []
        try:
            service.wait_ready("READY", 300)
            for r in range(args.rounds):
                res = BL.run_round(True, endpoint, args.count, args.rate, r * args.count, make_decider=StampedDecider)
                bridge_stamps.update({(r, k): v for k, v in res["decider"].stamps.items()})
                e2e.append(res["lat_ms"])
        finally:
            service.stop()
        with open(out) as fh:
            service_stamps = {int(k): v for k, v in json.load(fh).items()}
    # a bridge's seq restarts each round (a reset); the service's records of one seq are the last round's
    last_round = args.rounds - 1
    rows = []
    for (r, seq), b in bridge_stamps.items():
        s = service_stamps.get(seq)
        if r != last_round or s is None:
            continue
        stamp = {**{f"b.{k}": v for k, v in b.items()}, **{f"s.{k}": v for k, v in s.items()}}
        if all(a in stamp and z in stamp for _, a, z in SPANS):
            rows.append(stamp)
    spans = {}
    for name, a, z in SPANS:
        d = np.array([(row[z] - row[a]) * 1e3 for row in rows])
        spans[name] = {"p50_ms": round(float(np.percentile(d, 50)), 4), "p90_ms": round(float(np.percentile(d, 90)), 4)}
    total = np.array([(row["b.out"] - row["b.t_in"]) * 1e3 for row in rows])
    sequential = ("b.t_in", "b.put0", "s.rx", "s.worker", "s.filter0", "s.filter1", "s.pub0", "b.rx", "b.parsed",
                  "b.woken", "b.out")
    result = {"benchmark": "bridge_profile", "n": len(rows), "spans": spans,
              "bridge_in_to_out_p50_ms": float(np.percentile(total, 50)),
              "sum_of_sequential_p50s_ms": float(sum(np.percentile([(row[z] - row[a]) * 1e3 for row in rows], 50)
                                                     for a, z in zip(sequential, sequential[1:]))),
              "end_to_end_p50_ms": float(np.percentile(np.concatenate(e2e), 50)),
              "inside_service_latency_us_p50": float(np.percentile([row["s.latency_us"] for row in rows], 50)),
              "loadavg": list(os.getloadavg()), "cpus": os.cpu_count()}
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
