"""How much `margin` a bridged multirotor needs for its loop's latency: the fence overshoot vs the delay.

The multirotor scenario's CBFs are exact for the sampled point mass (``docs/zoo.md``); its ``margin``
option is for what they do not model: tracking error, noise and **latency**. Through the MAVLink bridge
the state the filter sees is old by the telemetry path (vehicle → bridge → service) and its command
is applied late by the command path (bridge → vehicle); the velocity conversion
``v_sp = v + a_safe/k_v`` then brakes less than decided (``v`` is the old, faster velocity). This
benchmark flies the bridge's loop in process, without sockets: the simulated vehicle
(``rta_mavlink.sim_vehicle``, 100 Hz physics, velocity tracking), its telemetry at 50 Hz, the
scenario's filter deciding at ``--rate`` on the telemetry it has, the safe velocity setpoint applied
after the other half of the delay. The desired command flies east at ``--speed`` into the fence at
e = 20 m for 7 s, then the bridge's hold; the figure is the smallest distance to the fence of the TRUE
path (negative: it left the safe set).

    python bench/latency_margin.py                       # margins 0, 0.1, 0.3 against 0–400 ms
    python bench/latency_margin.py --margins 0.3 --delays-ms 0 100 200 300

Prints one JSON object: ``{"rows": [{"margin_m", "delay_ms", "min_fence_distance_m"}...], ...}``.
Measured here (2-core VM, default speed 4 m/s; the same figures on any machine, it is simulated time):
margin 0 leaves the fence by 0.018 m at 100 ms of round-trip delay and by 0.113 m at 200 ms (what a loaded
CI machine showed with the real processes: 0.11 m); margin 0.3 keeps it to about 300 ms (+0.024 m). The
bridge holds when its state is older than ``--state-timeout`` (0.2 s) or the service is later than
``--deadline`` (0.1 s), so a margin of 0.3 m covers the delays it accepts at this speed.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bridges"))

from rta_mavlink.sim_vehicle import SimVehicle, VehicleConfig, setpoint_from_local_ned  # noqa: E402

import rta_service.zoo.multirotor as multirotor  # noqa: E402

VELOCITY_MASK = 0b110111000111
FENCE = 20.0
PHYSICS_DT = 0.01
TELEMETRY_HZ = 50.0
NAN3 = [math.nan] * 3


def _setpoint(v, pos):
    return setpoint_from_local_ned(VELOCITY_MASK, 1, NAN3, list(map(float, v)), NAN3, math.nan, math.nan, 0.0, pos)


def fly(margin: float, delay: float, speed: float, rate: float, leg_s: float = 7.0) -> float:
    """The smallest distance to the fence of the true path, with ``delay`` s of round trip (half each way)."""
    start = (0.0, 5.0, -5.0)
    scenario = multirotor.make(n_vehicles=1, fence_box=[-FENCE, FENCE, -FENCE, FENCE], alt_min=1.0, alt_max=15.0,
                               speed_max=5.0, margin=margin, x0=[*start, 0.0, 0.0, 0.0])
    params = scenario.agent_params[0]
    filt = scenario.filter_factory("explicit_asif", params)
    step = jax.jit(lambda s, x, u: filt.step(s, x, u, scenario.dt, params))
    lo, hi = np.asarray(filt.system.u_min), np.asarray(filt.system.u_max)
    state = filt.init()
    vehicle = SimVehicle(VehicleConfig(start_position=start, start_airborne=True))
    vehicle.setpoint(_setpoint(np.zeros(3), np.asarray(start)))
    if vehicle.set_mode("OFFBOARD") != 0:
        raise RuntimeError("the simulated vehicle refused OFFBOARD")
    telemetry, commands = collections.deque(), collections.deque()  # (arrival time, payload)
    seen, t, next_telemetry, next_decision, worst = None, 0.0, 0.0, 0.0, math.inf
    k_v = scenario.options["k_v"]
    while t < leg_s + 3.0:
        s = vehicle.state
        if t >= next_telemetry:
            telemetry.append((t + delay / 2, np.concatenate([s.pos, s.vel])))
            next_telemetry += 1.0 / TELEMETRY_HZ
        while telemetry and telemetry[0][0] <= t:
            seen = telemetry.popleft()[1]
        if t >= next_decision and seen is not None:
            if t < leg_s:
                u_des = np.clip(k_v * (np.array([0.0, speed, 0.0]) - seen[3:]), lo, hi)
                u, state, _ = step(state, seen, u_des)
                commands.append((t + delay / 2, seen[3:] + np.asarray(u) / k_v))
            else:
                commands.append((t + delay / 2, np.zeros(3)))  # the bridge's hold
            next_decision += 1.0 / rate
        while commands and commands[0][0] <= t:
            vehicle.setpoint(_setpoint(commands.popleft()[1], s.pos))
        vehicle.step(PHYSICS_DT)
        t += PHYSICS_DT
        worst = min(worst, FENCE - max(abs(vehicle.state.pos[0]), abs(vehicle.state.pos[1])))
    return float(worst)


def main(margins, delays_ms, speed: float, rate: float) -> dict:
    rows = [{"margin_m": m, "delay_ms": d, "min_fence_distance_m": round(fly(m, d / 1e3, speed, rate), 4)}
            for m in margins for d in delays_ms]
    return {"benchmark": "latency_margin", "speed_m_s": speed, "rate_hz": rate, "telemetry_hz": TELEMETRY_HZ,
            "rows": rows}


def _args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--margins", type=float, nargs="+", default=[0.0, 0.1, 0.3])
    p.add_argument("--delays-ms", type=float, nargs="+", default=[0, 50, 100, 200, 300, 400])
    p.add_argument("--speed", type=float, default=4.0, help="the desired speed into the fence [m/s]")
    p.add_argument("--rate", type=float, default=50.0, help="decisions per second (the bridge's --rate)")
    return p.parse_args(argv)


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    a = _args()
    print(json.dumps(main(a.margins, a.delays_ms, a.speed, a.rate), indent=1))
