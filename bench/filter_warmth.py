"""The bridge's filter after a 50 Hz pause: what keeps it warm (docs/mavlink.md, "Latency").

In one process, the multirotor scenario's filter (``rta.filter``, the same inputs each time), timed
after each kind of 20 ms pause, interleaved:

* ``back_to_back``: no pause;
* ``sleep``: ``time.sleep(0.02)`` (what a blocking thread does between 50 Hz setpoints);
* ``spin``: 20 ms of busy-polling (a thread kept awake, as a hot thread is);
* ``warm_then_spin``: sleep 18 ms, the same filter once off the record (``RTAFilter.warmup``: the
  filter state is restored), then 2 ms of busy-polling;
* ``warm_then_sleep``: the same, sleeping those 2 ms instead;
* ``twin_then_spin``: as ``warm_then_spin`` with a second filter of the same kind warmed instead.

    python bench/filter_warmth.py [--calls 100] [--repeats 2]

Prints one JSON object: the p50 per kind in µs per repeat, and the machine's load average.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from rta_service import registry

DT = 0.02
clock = time.perf_counter


def _spin(seconds: float) -> None:
    end = clock() + seconds
    while clock() < end:
        pass


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=100, help="timed calls per kind and repeat (default 100)")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args(argv)
    sc = registry.make_scenario("multirotor", n_vehicles=1, fence_box=[-100.0, 100.0, -100.0, 100.0],
                                alt_min=1.0, alt_max=50.0, speed_max=8.0)
    rta, twin = sc.make_filter("uav1", kind="explicit_asif"), sc.make_filter("uav1", kind="explicit_asif")
    x, u = np.array([0.0, 0.0, -10.0, 0.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])
    for f in (rta, twin):
        for _ in range(50):
            f.filter(x, u, DT)
    pauses = {
        "back_to_back": lambda: None,
        "sleep": lambda: time.sleep(DT),
        "spin": lambda: _spin(DT),
        "warm_then_spin": lambda: (time.sleep(DT - 0.002), rta.warmup(x, u, DT), _spin(0.002)),
        "warm_then_sleep": lambda: (time.sleep(DT - 0.002), rta.warmup(x, u, DT), time.sleep(0.002)),
        "twin_then_spin": lambda: (time.sleep(DT - 0.002), twin.filter(x, u, DT), _spin(0.002)),
    }
    out: dict[str, list[float]] = {k: [] for k in pauses}
    for _ in range(args.repeats):
        for kind, pause in pauses.items():
            times = []
            for _ in range(args.calls):
                pause()
                t = clock()
                rta.filter(x, u, DT)
                times.append((clock() - t) * 1e6)
            out[kind].append(round(float(np.percentile(times, 50)), 1))
    print(json.dumps({"benchmark": "filter_warmth", "p50_us": out, "calls": args.calls,
                      "loadavg": list(os.getloadavg()), "cpus": os.cpu_count()}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
