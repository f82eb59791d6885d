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
    ("  of which the put call itself", "s.put0", "s.put1"),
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


def _warm_spin_offboard_loop(lead: float):
    """Experiment: Bridge._offboard_loop that, ``lead`` s before the next setpoint is expected (the last
    one's arrival + the mean of the last intervals), runs the decision's pure steps on the last setpoint
    (parse, desired acceleration, the desired's JSON) and then busy-polls its socket up to 2 leads."""
    from rta_mavlink import setpoints as S

    def loop(self):  # Bridge._offboard_loop with the warm-up; each message goes through Bridge._dispatch
        next_tick = time.monotonic() + self.period
        last_at, interval, warm_at, last_raw = None, None, None, None
        while not self._stop.is_set():
            now = time.monotonic()
            msg = None
            if warm_at is not None and now >= warm_at and last_raw is not None:
                warm_at = None
                try:
                    x = self.state.fresh_state()
                    if x is not None:
                        sp = S.parse(S.addressed(last_raw, self.state.system, self.state.foreign > 0), x[:3],
                                     self.state.fresh_yaw(), self.state.home, self.options.limits)
                        u, _ = self._desired(sp, x)
                        self.decider._dumps({"v": 1, "seq": 0, "t": 0.0, "u_des": [float(e) for e in u], "dt": 0.02})
                except Exception:  # noqa: BLE001
                    pass
                end = time.monotonic() + 2 * lead
                while msg is None and time.monotonic() < end:
                    msg = self.offboard.conn.recv_msg()
                    if msg is not None and msg.get_type() == "BAD_DATA":
                        msg = None
            if msg is None:
                until = next_tick if warm_at is None else min(next_tick, warm_at)
                msg = self.offboard.recv(max(0.0, until - time.monotonic()))
            if msg is not None:
                setpoint = self.options.filter_setpoints and msg.get_type() in S.FILTERED_TYPES
                if setpoint:
                    t = time.monotonic()
                    if last_at is not None:
                        d = t - last_at
                        interval = d if interval is None else 0.9 * interval + 0.1 * d
                    last_at, last_raw = t, msg
                self._dispatch(msg)  # the bridge's own dispatch: setpoints decided, policed commands checked
                if setpoint and interval is not None and 4 * lead < interval < 1.0:
                    warm_at = last_at + interval - lead
            now = time.monotonic()
            if now >= next_tick:
                self._tick(now)
                next_tick = now + self.period

    return loop


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) the process ``pid`` has used (Linux /proc)."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--count", type=int, default=300)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--hot-streams-us", type=int, default=0,
                    help="experiment: the service's stream samples on one thread that busy-polls this long (µs)")
    ap.add_argument("--prewarm-us", type=int, default=0,
                    help="experiment: the service warms the filter this long before each expected desired (µs)")
    ap.add_argument("--warm-spin-us", type=int, default=0,
                    help="experiment: the hot stream thread warms the filter this long before each expected desired "
                         "and busy-polls for it (µs)")
    ap.add_argument("--bridge-warm-us", type=int, default=0,
                    help="experiment: the bridge's offboard thread warms its decision path this long before each "
                         "expected setpoint and busy-polls its socket (µs)")
    ap.add_argument("--safe-express", action="store_true",
                    help="experiment: the service's safe publishers are express (each put sent at once)")
    ap.add_argument("--unix", action="store_true", help="the service listens on a unix socket (unixsock-stream)")
    args = ap.parse_args(argv)
    Bridge._decide = _stamped_bridge_decide
    if args.bridge_warm_us:
        Bridge._offboard_loop = _warm_spin_offboard_loop(args.bridge_warm_us * 1e-6)
    with tempfile.TemporaryDirectory(prefix="rta-bridge-profile-") as tmp:
        cfg, out = os.path.join(tmp, "svc.toml"), os.path.join(tmp, "service_stamps.json")
        with open(cfg, "w") as fh:
            fh.write(BL.SERVICE_CONFIG)
        endpoint = (f"unixsock-stream/{os.path.join(tmp, 'svc.sock')}" if args.unix
                    else f"tcp/127.0.0.1:{free_tcp_port()}")
        cmd = [sys.executable, os.path.join(HERE, "bridge_profile_service.py"), out,
               "serve", "--config", cfg, "--listen", endpoint]
        extra = {"RTA_PROFILE_HOT_STREAMS": str(args.hot_streams_us)} if args.hot_streams_us else {}
        if args.safe_express:
            extra["RTA_PROFILE_SAFE_EXPRESS"] = "1"
        if args.warm_spin_us:
            extra["RTA_PROFILE_WARM_SPIN_US"] = str(args.warm_spin_us)
        if args.prewarm_us:
            extra["RTA_PROFILE_PREWARM_US"] = str(args.prewarm_us)
        service = ChildProcess(cmd, err_path=os.path.join(tmp, "service.err"), env=python_env(extra))
        bridge_stamps: dict[int, dict] = {}
        e2e = []
        try:
            service.wait_ready("READY", 300)
            cpu0, wall0 = _cpu_s(service.pid), time.monotonic()
            for r in range(args.rounds):
                res = BL.run_round(True, endpoint, args.count, args.rate, r * args.count, make_decider=StampedDecider)
                bridge_stamps.update({(r, k): v for k, v in res["decider"].stamps.items()})
                e2e.append(res["lat_ms"])
            service_cores = (_cpu_s(service.pid) - cpu0) / (time.monotonic() - wall0)
        finally:
            service.stop()
        with open(out) as fh:
            service_stamps = {int(k): v for k, v in json.load(fh).items()}
        prewarm = service_stamps.pop(-1, None)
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
              "service_cpu_cores": round(service_cores, 3),  # rounds included the bridge's start-up and the 0.5 s settle
              "bridge_warm_us": args.bridge_warm_us, "warm_spin_us": args.warm_spin_us,
              "prewarm": None if prewarm is None else {k: prewarm[k] for k in ("lead", "warmed", "skipped", "failed")},
              "inside_service_latency_us_p50": float(np.percentile([row["s.latency_us"] for row in rows], 50)),
              "loadavg": list(os.getloadavg()), "cpus": os.cpu_count()}
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
