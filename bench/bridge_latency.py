"""The MAVLink bridge's added latency: setpoint in → safe setpoint out, beside a pass-through-only run.

One process holds an offboard sender, a recording autopilot (both pymavlink on
loopback UDP) and two bridges (``rta_mavlink.bridge.Bridge``): one that filters
every setpoint through an RTA service (``rta-service serve``, the multirotor
scenario, started here as a subprocess) and one that only forwards
(``filter_setpoints=False``, the baseline). Velocity setpoints go out at
``--rate`` Hz (default 50: one vehicle's stream), each tagged with its index in
``time_boot_ms``; the autopilot side notes when each arrives. Rounds alternate
(baseline, filtered, baseline, …) so both see the same machine load.

    python bench/bridge_latency.py --rounds 4 --count 500 > bridge_latency.json

Prints one JSON object: p50/p99/max (ms) of each run, the added p50/p99
(filtered − baseline), the target (p50 ≤ 1 ms added) and whether it was met,
the bridge-internal in→out times, of which the decider's round trip (desired put →
reply in hand: both Zenoh hops and the service) and inside the service (its
``latency_us``), and the machine's load average. ``--spin-us N``: the decider
busy-waits up to N µs for each reply before it blocks (``ServiceDecider(spin_s=)``).
Where the time goes, step by step across both processes: ``bench/bridge_profile.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time

import numpy as np

from rta_mavlink.bridge import Bridge, BridgeOptions
from rta_mavlink.decider import ServiceDecider
from rta_mavlink.loopback import free_udp_port, start_service
from rta_mavlink.mavlink_io import LinkSpec, mavlink, mavutil

SERVICE_CONFIG = """[scenario]
name = "multirotor"

[scenario.options]
n_vehicles = 1
fence_box = [-100.0, 100.0, -100.0, 100.0]
alt_min = 1.0
alt_max = 50.0
speed_max = 8.0
"""
VELOCITY_MASK = 0b110111000111
TARGET_ADDED_P50_MS = 1.0


class Autopilot:
    """Streams LOCAL_POSITION_NED/ATTITUDE/HEARTBEAT at 50 Hz (a hovering vehicle) and stamps each setpoint."""

    def __init__(self, port: int):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.arrivals: dict[int, float] = {}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        n, t0 = 0, time.monotonic()
        next_telemetry = t0
        while not self._stop.is_set():
            m = self.conn.recv_msg()
            if m is not None:
                if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                    self.arrivals.setdefault(int(m.time_boot_ms), time.perf_counter())
                continue
            now = time.monotonic()
            if now >= next_telemetry:
                ms = int((now - t0) * 1e3)
                if n % 50 == 0:
                    self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 129, 6 << 16, 4)
                self.conn.mav.local_position_ned_send(ms, 0.0, 0.0, -10.0, 0.0, 0.0, 0.0)
                self.conn.mav.attitude_send(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                n += 1
                next_telemetry = t0 + n * 0.02
            self.conn.select(max(0.0, next_telemetry - time.monotonic()))  # wakes on a setpoint or for telemetry

    def close(self):
        self._stop.set()
        self._t.join(2)
        self.conn.close()


def run_round(filtered: bool, endpoint: str | None, count: int, rate: float, first_id: int, spin_s: float = 0.0,
              make_decider=ServiceDecider) -> dict:
    p_off, p_ap = free_udp_port(), free_udp_port()
    autopilot = Autopilot(p_ap)
    sender = mavutil.mavlink_connection(f"udpin:127.0.0.1:{p_off}", source_system=245, source_component=190)
    opts = BridgeOptions(offboard=LinkSpec("offboard", f"udpout:127.0.0.1:{p_off}"),
                         autopilot=LinkSpec("autopilot", f"udpin:127.0.0.1:{p_ap}"), agent="uav1",
                         connect=(endpoint,) if endpoint else (), filter_setpoints=filtered, rate=rate)
    decider = make_decider("uav1", [endpoint], spin_s=spin_s) if filtered else None
    bridge = Bridge(opts, decider).start()
    sent: dict[int, float] = {}
    try:
        end = time.monotonic() + 10
        while sender.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5) is None:  # the vehicle, through it
            if time.monotonic() > end:
                raise RuntimeError("no heartbeat through the bridge")
        time.sleep(0.5)  # the bridge has the vehicle's state
        t0 = time.monotonic()
        for k in range(count):
            i = first_id + k
            msg = mavlink.MAVLink_set_position_target_local_ned_message(i, 1, 1, 1, VELOCITY_MASK, 0, 0, 0,
                                                                        0.5, 0.0, 0.0, 0, 0, 0, 0, 0)
            sent[i] = time.perf_counter()
            sender.mav.send(msg)
            while sender.recv_msg() is not None:  # keep the ground side's socket drained
                pass
            time.sleep(max(0.0, t0 + (k + 1) / rate - time.monotonic()))
        time.sleep(0.3)
    finally:
        bridge.stop()
        sender.close()
        autopilot.close()
    lat = np.array([(autopilot.arrivals[i] - t) * 1e3 for i, t in sent.items() if i in autopilot.arrivals])
    internal = np.array(bridge.counters.latency_us) / 1e3
    return {"lat_ms": lat, "lost": len(sent) - len(lat), "internal_ms": internal,
            "service_ms": np.array(bridge.counters.service_us) / 1e3,
            "round_trip_ms": np.array(decider.round_trip_us if decider else []) / 1e3,
            "interventions": bridge.counters.interventions, "holds": bridge.counters.holds, "decider": decider,
            "bridge": bridge}


def stats(a: np.ndarray) -> dict:
    if len(a) == 0:
        return {"n": 0}
    return {"n": int(len(a)), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(np.max(a))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=4, help="rounds of each kind, alternated (default 4)")
    ap.add_argument("--count", type=int, default=500, help="setpoints per round (default 500)")
    ap.add_argument("--rate", type=float, default=50.0, help="setpoints per second (default 50)")
    ap.add_argument("--spin-us", type=int, default=0,
                    help="the decider's busy wait for each reply before it blocks, µs (default 0: it blocks at once)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="rta-bridge-bench-") as tmp:
        cfg = os.path.join(tmp, "svc.toml")
        with open(cfg, "w") as fh:
            fh.write(SERVICE_CONFIG)
        service, endpoint = start_service(cfg, tmp)
        try:
            runs = {"pass_through": [], "filtered": []}
            internal, service_ms, round_trip, lost, holds = [], [], [], 0, 0
            for r in range(args.rounds):
                for kind in ("pass_through", "filtered"):
                    out = run_round(kind == "filtered", endpoint, args.count, args.rate,
                                    (2 * r + (kind == "filtered")) * args.count, args.spin_us * 1e-6)
                    runs[kind].append(out["lat_ms"])
                    lost += out["lost"]
                    if kind == "filtered":
                        internal.append(out["internal_ms"])
                        service_ms.append(out["service_ms"])
                        round_trip.append(out["round_trip_ms"])
                        holds += out["holds"]
        finally:
            service.stop()
    base, filt = np.concatenate(runs["pass_through"]), np.concatenate(runs["filtered"])
    added_p50 = float(np.percentile(filt, 50) - np.percentile(base, 50))
    result = {
        "benchmark": "bridge_latency", "rate_hz": args.rate, "rounds": args.rounds, "count": args.count,
        "pass_through": stats(base), "filtered": stats(filt),
        "added_p50_ms": added_p50, "added_p99_ms": float(np.percentile(filt, 99) - np.percentile(base, 99)),
        "target_added_p50_ms": TARGET_ADDED_P50_MS, "meets_target": added_p50 <= TARGET_ADDED_P50_MS,
        "bridge_internal": stats(np.concatenate(internal)) if internal else {"n": 0},
        "inside_service": stats(np.concatenate(service_ms)) if service_ms else {"n": 0},
        "decider_round_trip": stats(np.concatenate(round_trip)) if round_trip else {"n": 0},
        "spin_us": args.spin_us,
        "lost": lost, "holds": holds, "loadavg": list(os.getloadavg()), "cpus": os.cpu_count(),
    }
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
