"""``rta-service demo mavlink``: the bridge on loopback, flown at a keep-out and out through the fence.

1. A simulated PX4-like vehicle (``rta-service sim-vehicle``, airborne at 5 m) gets
   the pilot's fence uploaded (the mission protocol): an inclusion polygon and an
   exclusion circle.
2. The bridge downloads that fence and writes the service's config from it
   (``--write-service-config``); the RTA service starts with it (``rta-service serve``).
3. The same scripted offboard controller (pymavlink, velocity setpoints at 50 Hz)
   flies twice: straight at the keep-out, then out through the fence: once
   **without** the bridge (pointed at the vehicle) and once **with** it. Each
   run's true path comes from the vehicle's log.

Prints the interventions, the minimum margins to every boundary in both runs, the
latency the bridge added (setpoint in → safe setpoint out, inside the bridge, and
the service's share), and writes ``summary.json`` and ``top_down.png`` (both
paths, the fence, the keep-out) to ``--out``. Exit status 0 when the bridged
run kept every margin ≥ 0 and the unbridged one did not (the demo shows what it
claims), 1 otherwise, 2 on a start-up failure.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

HOME = (47.397742, 8.545594, 488.0)
FENCE_NE = [[-25.0, -25.0], [25.0, -25.0], [25.0, 25.0], [-25.0, 25.0]]  # the inclusion polygon (n, e) m
KEEP_OUT = [12.0, 0.0, 3.0]  # exclusion circle: centre n, e and radius m
BASE_OPTIONS = {"n_vehicles": 1, "alt_min": 1.0, "alt_max": 20.0, "speed_max": 6.0, "margin": 0.3}
SPEED = 4.0
LEGS = [((SPEED, 0.0, 0.0), 6.0), ((0.0, SPEED, 0.0), 9.0)]  # north through the keep-out, then east out


@dataclass(frozen=True)
class DemoOptions:
    out: str = "rta-demo-mavlink-out"
    figure: bool = True


def _margins(path: np.ndarray, opts: dict) -> dict:
    """Per boundary, the least distance inside it along ``path`` (negative: outside)."""
    n, e, alt = path[:, 0], path[:, 1], -path[:, 2]
    poly = np.asarray(opts["fence_polygon"], np.float64)
    fence = np.full(len(path), np.inf)
    for i in range(len(poly)):  # a convex polygon: the distance inside is the least over its edges
        a, b = poly[i], poly[(i + 1) % len(poly)]
        t = (b - a) / np.linalg.norm(b - a)
        normal = np.array([t[1], -t[0]])
        inside = (np.stack([n, e], 1) - a) @ normal
        side = np.sign(np.mean((poly - a) @ normal)) or 1.0
        fence = np.minimum(fence, side * inside)
    out = {"fence": float(fence.min()), "floor": float((alt - opts["alt_min"]).min()),
           "ceiling": float((opts["alt_max"] - alt).min())}
    for k, (cn, ce, r) in enumerate(opts.get("keep_outs") or ()):
        out[f"keep_out_{k}"] = float((np.hypot(n - cn, e - ce) - r).min())
    return out


def _fly(url: str, target_system: int = 1):
    from rta_mavlink.offboard import OffboardScript

    with OffboardScript(url, target_system=target_system) as pilot:
        pilot.wait_vehicle(30)
        if pilot.set_mode_offboard() != 0:
            raise RuntimeError("the vehicle refused OFFBOARD")
        for v, secs in LEGS:
            pilot.fly(lambda t, x, v=v: np.array(v), secs)
        return list(pilot.statustexts)


def _figure(path_without: np.ndarray, path_with: np.ndarray, opts: dict, file: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 6.5))
    poly = np.asarray(opts["fence_polygon"] + [opts["fence_polygon"][0]])
    ax.plot(poly[:, 1], poly[:, 0], "k-", lw=1.5, label="fence (downloaded from the vehicle)")
    for cn, ce, r in opts.get("keep_outs") or ():
        ax.add_patch(plt.Circle((ce, cn), r, color="tab:red", alpha=0.3, label="keep-out"))
    ax.plot(path_without[:, 1], path_without[:, 0], "--", color="tab:gray", label="without the bridge")
    ax.plot(path_with[:, 1], path_with[:, 0], "-", color="tab:blue", lw=2, label="with the bridge")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal")
    ax.set_title("rta-service demo mavlink: top-down view (true paths)")
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(file, dpi=120)
    plt.close(fig)


def main(options: DemoOptions) -> int:
    from rta_mavlink import fence, fence_download, geometry
    from rta_mavlink.bridge import Bridge, BridgeOptions
    from rta_mavlink.decider import ServiceDecider
    from rta_mavlink.loopback import free_udp_port, start_service, start_vehicle
    from rta_mavlink.mavlink_io import Link, LinkSpec
    from rta_mavlink.vehicle_link import read_log

    out = os.path.abspath(options.out)
    os.makedirs(out, exist_ok=True)
    vehicle_args = ("--start-airborne", "5", "--home", ",".join(map(str, HOME)))
    children = []
    try:
        # 1-2: the pilot's fence on the vehicle, downloaded again by the bridge, the service's config from it
        port = free_udp_port()
        children.append(start_vehicle(port, os.path.join(out, "fence_vehicle.csv"), out, *vehicle_args, name="fence"))
        link = Link(LinkSpec("autopilot", f"udpin:127.0.0.1:{port}"))
        try:
            fence_download.upload(link, fence.fence_items(HOME, FENCE_NE, [KEEP_OUT]))
            items, home = fence_download.download(link)
        finally:
            link.close()
        children.pop().stop()
        opts = {**BASE_OPTIONS, **fence.fence_options(items, home)}
        cfg_path = os.path.join(out, "service.toml")
        with open(cfg_path, "w") as fh:
            fh.write(fence_download.service_config_text(opts, header="written by rta-service demo mavlink from "
                                                                     "the vehicle's downloaded fence"))
        print(f"fence: {len(items)} items downloaded from the vehicle -> {geometry.fence_summary(opts)} "
              f"(service config {cfg_path})", flush=True)
        service, endpoint = start_service(cfg_path, out)
        children.append(service)

        # 3a: without the bridge
        port = free_udp_port()
        log_without = os.path.join(out, "path_without_bridge.csv")
        children.append(start_vehicle(port, log_without, out, *vehicle_args, name="vehicle_without"))
        _fly(f"udpin:127.0.0.1:{port}")
        children.pop().stop()

        # 3b: with the bridge
        p_ap, p_off = free_udp_port(), free_udp_port()
        log_with = os.path.join(out, "path_with_bridge.csv")
        children.append(start_vehicle(p_ap, log_with, out, *vehicle_args, name="vehicle_with"))
        bopts = BridgeOptions(offboard=LinkSpec("offboard", f"udpout:127.0.0.1:{p_off}"),
                              autopilot=LinkSpec("autopilot", f"udpin:127.0.0.1:{p_ap}"), agent="uav1",
                              connect=(endpoint,), k_v=float(opts.get("k_v", 2.0)), scenario_options=opts)
        bridge = Bridge(bopts, ServiceDecider("uav1", [endpoint]), geometry.path_checker(opts))
        with bridge:
            texts = _fly(f"udpin:127.0.0.1:{p_off}")
        children.pop().stop()
    except Exception as exc:  # noqa: BLE001 - a start-up failure is said in one line
        print(f"rta-service demo mavlink: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    finally:
        for child in reversed(children):
            child.stop()

    paths = {}
    for name, log in (("without_bridge", log_without), ("with_bridge", log_with)):
        d = read_log(log)
        paths[name] = np.stack([d["n"], d["e"], d["d"]], axis=1)
    margins = {name: _margins(p, opts) for name, p in paths.items()}
    c = bridge.counters
    lat, svc = np.array(c.latency_us) / 1e3, np.array(c.service_us) / 1e3
    summary = {
        "fence": opts, "legs": [list(v) + [s] for v, s in LEGS], "margins_m": margins,
        "bridge": {"setpoints": c.setpoints, "decisions": c.decisions, "interventions": c.interventions,
                   "replaced": c.replaced, "passed": c.passed, "holds": c.holds, "refused": dict(c.refused),
                   "fallbacks": dict(c.fallbacks)},
        "statustexts": [t for _, _, t in texts],
        "added_latency_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                             "service_p50": float(np.percentile(svc, 50)) if len(svc) else None,
                             "note": "inside the bridge: setpoint parsed -> safe setpoint written"},
    }
    with open(os.path.join(out, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=2)
    if options.figure:
        _figure(paths["without_bridge"], paths["with_bridge"], opts, os.path.join(out, "top_down.png"))
    print(f"interventions: {c.interventions} of {c.decisions} decisions ({c.replaced} setpoints replaced); "
          f"STATUSTEXT: {'; '.join(t for _, _, t in texts[:4])}{' ...' if len(texts) > 4 else ''}")
    for name, m in margins.items():
        print(f"minimum margins {name.replace('_', ' ')}: " + ", ".join(f"{k} {v:+.2f} m" for k, v in m.items()))
    print(f"added latency (in -> out, inside the bridge): p50 {summary['added_latency_ms']['p50']:.2f} ms, "
          f"p99 {summary['added_latency_ms']['p99']:.2f} ms (service p50 {summary['added_latency_ms']['service_p50']:.2f} ms)")
    print(f"wrote {os.path.join(out, 'summary.json')}" + (f" and {os.path.join(out, 'top_down.png')}" if options.figure else ""))
    kept = min(margins["with_bridge"].values()) >= 0.0
    shown = min(margins["without_bridge"].values()) < 0.0
    return 0 if kept and shown else 1


def add_parser(subparsers) -> None:
    """``demo mavlink`` (``rta_service/demo.py`` adds it under ``demo``)."""
    m = subparsers.add_parser("mavlink", help="the MAVLink bridge: a simulated vehicle flown at a keep-out and out "
                                              "through its fence, with and without the bridge",
                              description=__doc__.split("\n\n")[0])
    m.add_argument("--out", default=DemoOptions.out, help=f"output folder (default {DemoOptions.out})")
    m.add_argument("--no-figure", dest="no_figure", action="store_true", help="do not write top_down.png")
    m.set_defaults(func=lambda args: main(DemoOptions(args.out, not args.no_figure)))


if __name__ == "__main__":
    sys.exit(main(DemoOptions()))
