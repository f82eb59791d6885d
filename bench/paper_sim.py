"""Benchmark: the paper's 5-deputy inspection (2000 steps, explicit ASIF), scan and loop modes.

Prints JSON: compile time, median time per full simulation (≥ 5 repeats),
per-deputy-step time, for the jitted scan, the Python loop over per-deputy
``rta.filter`` calls (as the service serves them) and the Python loop over one
``TeamFilter`` call per step; plus the scan's scaling to 20 and 100 deputies.
The loop variants are interleaved so machine load hits them alike.

    python bench/paper_sim.py [--repeats 5] [--loop-repeats 3] [--no-scaling]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from rta_service.sim.runner import _stack_states, make_step
from rta_service.zoo import get_scenario


def deputy_program(sc):
    """The first deputy's filter, state and command, and the compiled core its ``rta.filter`` calls with
    the flat ``[state, x, u, dt]`` inputs and device parameters it passes: ``(f, x, u, core, inputs, params)``."""
    agent = sc.agents[0]
    f = sc.make_filter(agent)
    x = sc.initial_state()
    u = sc.primary(agent, x, 0.0)
    f.filter(x, u, 1.0)
    return f, x, u, f._packed_step(), np.concatenate([f._flat, x, u, [1.0]]), f._device_params()


def scan_bench(deputies: int, steps: int, repeats: int) -> dict:
    sc = get_scenario("inspection", deputies=deputies)
    filt = sc.make_filter(sc.agents[0])
    step, _ = make_step(sc, filt, sc.dt)

    def run(x0, fs):
        def body(carry, k):
            x, fs = carry
            x, fs, (_, U, _, info) = step(x, fs, k)
            return (x, fs), (U, info.phi)

        return jax.lax.scan(body, (x0, fs), jnp.arange(steps))

    x0 = jnp.asarray(sc.initial_state())
    fs = _stack_states(filt, deputies)
    t0 = time.perf_counter()
    fn = jax.jit(run).lower(x0, fs).compile()
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(x0, fs))
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {"deputies": deputies, "steps": steps, "compile_s": round(compile_s, 3), "per_sim_s": round(med, 5),
            "per_deputy_step_us": round(med / (steps * deputies) * 1e6, 3), "runs_s": [round(t, 5) for t in times]}


def loop_bench(steps: int, repeats: int) -> dict:
    from rta_service.sim import simulate_loop

    sc = get_scenario("inspection")
    times, compile_s = [], None
    for _ in range(repeats):
        r = simulate_loop(sc, steps=steps)
        compile_s = r.compile_s if compile_s is None else compile_s
        times.append(r.run_s)
    med = statistics.median(times)
    # where one filter call goes: the jitted core alone vs the full rta.filter call
    f, x, u, core, inputs, p = deputy_program(sc)
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        np.asarray(core(inputs, p))
    core_us = (time.perf_counter() - t0) / n * 1e6
    t0 = time.perf_counter()
    for _ in range(n):
        f.filter(x, u, 1.0)
    call_us = (time.perf_counter() - t0) / n * 1e6
    t0 = time.perf_counter()
    for _ in range(n):
        sc.primary_all(x, 0.0)
        sc.plant_step(x, {a: u for a in sc.agents}, 1.0)
    host_us = (time.perf_counter() - t0) / n * 1e6
    return {"deputies": 5, "steps": steps, "compile_s": round(compile_s, 3), "per_sim_s": round(med, 4),
            "per_deputy_step_us": round(med / (steps * 5) * 1e6, 2), "runs_s": [round(t, 4) for t in times],
            "breakdown_us": {"rta.filter call": round(call_us, 1), "jitted core + host transfer": round(core_us, 1),
                             "primary + plant per step (numpy)": round(host_us, 1)}}


def team_loop_bench(steps: int, repeats: int) -> dict:
    from rta_service.sim import simulate_loop

    sc = get_scenario("inspection")
    times, compile_s = [], None
    for _ in range(repeats):
        r = simulate_loop(sc, steps=steps, team=True)
        compile_s = r.compile_s if compile_s is None else compile_s
        times.append(r.run_s)
    med = statistics.median(times)
    return {"deputies": 5, "steps": steps, "compile_s": round(compile_s, 3), "per_sim_s": round(med, 4),
            "per_deputy_step_us": round(med / (steps * 5) * 1e6, 2), "runs_s": [round(t, 4) for t in times]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--loop-repeats", type=int, default=5)
    ap.add_argument("--no-scaling", action="store_true")
    a = ap.parse_args()
    out = {"device": str(jax.devices()[0]), "scan": scan_bench(5, 2000, a.repeats)}
    loops, teams = [], []
    for _ in range(max(1, a.loop_repeats)):  # interleaved, one run of each at a time
        loops.append(loop_bench(2000, 1))
        teams.append(team_loop_bench(2000, 1))
    for name, runs in (("loop", loops), ("loop_team", teams)):
        med = statistics.median(r["per_sim_s"] for r in runs)
        out[name] = {**runs[0], "per_sim_s": med, "per_deputy_step_us": round(med / (2000 * 5) * 1e6, 2),
                     "runs_s": [r["per_sim_s"] for r in runs]}
    out["targets"] = {"scan_le_50ms": out["scan"]["per_sim_s"] <= 0.05, "loop_le_0.5s": out["loop"]["per_sim_s"] <= 0.5,
                      "loop_team_le_0.5s": out["loop_team"]["per_sim_s"] <= 0.5}
    if not a.no_scaling:
        out["scan_scaling"] = [scan_bench(n, 2000, max(3, a.repeats // 2)) for n in (20, 100)]
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
