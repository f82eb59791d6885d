"""Closed-loop simulation: plant, primary controller and one RTA filter per agent.

Two execution modes with the same results:

- :func:`simulate_scan`: the whole run is one jitted ``lax.scan`` (optionally
  in chunks, for a progress bar); the agents' filters are ONE filter
  ``vmap``-ped over the agents' parameter pytrees (each agent's constraints
  read its own block through its parameters).
- :func:`simulate_loop`: a Python loop through the standard ``rta.filter``
  interface, numpy in and out: what a service or a foreign simulator does.

:func:`simulate_batch` runs many episodes at once (``vmap`` over initial
states) and keeps only per-episode statistics.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

import rta_service as rta  # noqa: F401  (float64)
from rta_service.filters.fail_safe import is_intervening


@dataclass
class SimResult:
    """A recorded closed-loop run (numpy arrays).

    ``xs``: (T+1, n) states; ``us``/``u_des``: (T, N, m) safe and desired
    controls; ``intervening``: (T, N); ``h``/``phi``: (T+1, N, nc) constraint
    values at every state (the last row at the final state); ``status``: (T, N).
    """

    scenario: str
    agents: list[str]
    names: tuple[str, ...]
    dt: float
    xs: np.ndarray
    us: np.ndarray
    u_des: np.ndarray
    intervening: np.ndarray
    h: np.ndarray
    phi: np.ndarray
    status: np.ndarray
    compile_s: float = 0.0
    run_s: float = 0.0
    mode: str = "scan"
    kind: str = "explicit_asif"
    extra: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return self.us.shape[0]

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.xs.shape[0]) * self.dt

    def summary(self) -> dict:
        """The run's figures of merit (JSON-ready)."""
        return {
            "scenario": self.scenario,
            "kind": self.kind,
            "mode": self.mode,
            "deputies": len(self.agents),
            "agents": list(self.agents),
            "steps": int(self.steps),
            "dt": self.dt,
            "min_phi": {n: float(self.phi[..., k].min()) for k, n in enumerate(self.names)},
            "min_h": {n: float(self.h[..., k].min()) for k, n in enumerate(self.names)},
            "interventions": int(self.intervening.sum()),
            "agent_steps": int(self.intervening.size),
            "violations": int(np.any(self.phi < 0, axis=(1, 2)).sum()),
            "fallbacks": int((self.status != 0).sum()),
            "compile_s": self.compile_s,
            "run_s": self.run_s,
            **self.extra,
        }


def _agent_filter(scenario, kind, opts):
    """The one filter shared by all agents (built for the first agent; agents differ by params)."""
    return scenario.make_filter(scenario.agents[0], kind, **opts)


def _stack_states(filt, N):
    s0 = filt.init()
    return jax.tree_util.tree_map(lambda a: jnp.stack([jnp.asarray(a)] * N), s0)


# Failed agents whose backup the scan evaluates together (see make_step's with_fallback). Not 1:
# a batch of one compiles to the unbatched program, which rounds differently from a batched one.
FALLBACK_BATCH = 8


def make_step(scenario, filt, dt):
    """One closed-loop step for all agents, ``(x, fstate, k) -> (x⁺, fstate⁺, record)``."""
    P = scenario.stacked_params()

    N = len(scenario.agents)
    defer = getattr(filt, "supports_deferred_fallback", False)

    def agent_step(s, x, u_des, p):
        return filt.step(s, x, u_des, dt, p, defer_fallback=defer) if defer else filt.step(s, x, u_des, dt, p)

    vstep = jax.vmap(agent_step, in_axes=(0, None, 0, 0), axis_size=N)
    K = min(N, FALLBACK_BATCH)
    vfallback = jax.vmap(filt.fallback_action, in_axes=(0, None, 0), axis_size=K)
    tree_map = jax.tree_util.tree_map

    def with_fallback(x, U, U_des, fstate, info):
        """Replace failed agents' fail-safe by their backup action, evaluated for those agents only.

        The backup may be a whole second QP (the inspection's has a slack per deputy row, so
        ~N variables), and vmapped over all N agents it costs N solves, each iterating as long
        as the slowest, on every step where any agent fails. So the failing agents are gathered
        into batches of ``K = min(N, FALLBACK_BATCH)`` (padded with an out-of-range index whose
        results are dropped), one vmapped backup per batch; none when no agent fails.
        """
        need = info.fallback
        count = jnp.sum(need, dtype=jnp.int32)

        def apply(carry):
            order = jnp.nonzero(need, size=-(-N // K) * K, fill_value=N)[0].astype(jnp.int32)  # failing agents first

            def one(c, carry):
                U, fs, mode = carry
                idx = jax.lax.dynamic_slice_in_dim(order, c * K, K)
                take = lambda a: a[jnp.minimum(idx, N - 1)]  # noqa: E731
                Ub, fb_state, mode_b = vfallback(tree_map(take, fs), x, tree_map(take, P))
                put = lambda a, v: a.at[idx].set(jnp.asarray(v, a.dtype), mode="drop")  # noqa: E731
                return put(U, Ub), tree_map(put, fs, fb_state), put(mode, mode_b)

            return jax.lax.fori_loop(0, (count + K - 1) // K, one, carry)

        # the cond keeps the gather and the loop out of steps where no agent fails (most of them)
        U, fstate, mode = jax.lax.cond(count > 0, apply, lambda carry: carry, (U, fstate, info.mode))
        intervening = jax.vmap(is_intervening)(U, U_des) | info.fallback
        return U, fstate, info._replace(mode=mode, intervening=intervening)

    def step(x, fstate, k):
        U_des = scenario.primary_jax(x, k * dt)
        U, fstate, info = vstep(fstate, x, U_des, P)
        if defer:
            U, fstate, info = with_fallback(x, U, U_des, fstate, info)
        x_next = scenario.plant_step_jax(x, U, dt)
        return x_next, fstate, (x, U, U_des, info)

    return step, P


def _vmapped_setup(scenario, kind, steps, filter_opts):
    """What the scan and batch runners share: steps, dt, agent count, the filter, the step, params, values map."""
    steps = scenario.steps if steps is None else int(steps)
    filt = _agent_filter(scenario, kind, filter_opts)
    step, P = make_step(scenario, filt, scenario.dt)
    N = len(scenario.agents)
    values = jax.vmap(filt.constraint_values, in_axes=(None, 0), axis_size=N)
    return steps, scenario.dt, N, filt, step, P, values


def simulate_scan(scenario, kind: str = "explicit_asif", steps: int | None = None, x0=None,
                  chunks: int = 1, progress: Callable[[int], None] | None = None, **filter_opts) -> SimResult:
    """The whole closed loop as a jitted ``lax.scan`` (in ``chunks`` pieces; ``progress(n_steps)`` after each)."""
    steps, dt, N, filt, step, P, values = _vmapped_setup(scenario, kind, steps, filter_opts)
    chunks = max(1, min(int(chunks), steps))
    L = -(-steps // chunks)

    def run_chunk(x, fstate, k0, length):
        def body(carry, k):
            x, fs = carry
            x_next, fs, (xk, U, U_des, info) = step(x, fs, k)
            return (x_next, fs), (xk, U, U_des, info.intervening, info.h, info.phi, info.status)

        return jax.lax.scan(body, (x, fstate), k0 + jnp.arange(length))

    x = jnp.asarray(scenario.initial_state() if x0 is None else x0, jnp.float64)
    fstate = _stack_states(filt, N)
    t0 = time.perf_counter()
    compiled = {}
    lengths = [min(L, steps - c * L) for c in range(chunks) if steps - c * L > 0]
    for length in sorted(set(lengths)):
        compiled[length] = jax.jit(run_chunk, static_argnums=3).lower(x, fstate, 0, length).compile()
    final_values = jax.jit(values).lower(x, P).compile()
    compile_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    outs, k0 = [], 0
    for length in lengths:
        (x, fstate), out = compiled[length](x, fstate, k0)
        jax.block_until_ready(x)
        outs.append(out)
        k0 += length
        if progress:
            progress(length)
    hT, phiT = final_values(x, P)
    jax.block_until_ready(phiT)
    run_s = time.perf_counter() - t0
    xs, us, ud, iv, h, phi, st = (np.concatenate([np.asarray(o[j]) for o in outs]) for j in range(7))
    return SimResult(
        scenario=scenario.name, agents=list(scenario.agents), names=tuple(filt.constraint_names), dt=dt,
        xs=np.concatenate([xs, np.asarray(x)[None]]), us=us, u_des=ud, intervening=iv,
        h=np.concatenate([h, np.asarray(hT)[None]]), phi=np.concatenate([phi, np.asarray(phiT)[None]]),
        status=st, compile_s=compile_s, run_s=run_s, mode="scan", kind=kind,
    )


def simulate_loop(scenario, kind: str = "explicit_asif", steps: int | None = None, x0=None,
                  progress: Callable[[int], None] | None = None, progress_every: int = 100, team: bool = False,
                  **filter_opts) -> SimResult:
    """Step by step in Python through ``rta.filter`` (numpy plant and primary).

    One filter object per agent, one call per agent per step, as a service
    serves them; with ``team=True`` one :class:`rta.TeamFilter` call per step
    decides for every agent (the same decisions).
    """
    steps = scenario.steps if steps is None else int(steps)
    dt = scenario.dt
    agents = list(scenario.agents)
    N, m = len(agents), scenario.control_dim
    if team:
        tf = scenario.make_team_filter(kind, **filter_opts)
        filters = [tf.filt]
    else:
        filters = [scenario.make_filter(a, kind, **filter_opts) for a in agents]
    names = tuple(filters[0].constraint_names)
    x = np.array(scenario.initial_state() if x0 is None else x0, np.float64)

    t0 = time.perf_counter()
    if team:
        tf.filter(x, np.zeros((N, m)), dt)
        tf.reset()
    else:
        for f in filters:  # compile (same dt for every agent: one trace per filter object)
            f.warmup(x, np.zeros(m), dt)
    compile_s = time.perf_counter() - t0

    nc = len(names)
    xs = np.empty((steps + 1, x.size))
    ud = np.empty((steps, N, m))
    h, phi = np.empty((steps + 1, N, nc)), np.empty((steps + 1, N, nc))
    status_codes = {v: k for k, v in rta.status.STATUS_NAMES.items()}
    log = []  # every step's results; turned into arrays in one pass after the loop (timed too)
    t0 = time.perf_counter()
    for k in range(steps):
        xs[k] = x
        ud[k] = U_des = scenario.primary_all(x, k * dt)
        results = tf.filter(x, U_des, dt) if team else [f.filter(x, U_des[i], dt) for i, f in enumerate(filters)]
        log.append(results)
        x = scenario.plant_step(x, {a: r.u for a, r in zip(agents, results)}, dt)
        if progress and (k + 1) % progress_every == 0:
            progress(progress_every)
    xs[steps] = x
    flat = [r for results in log for r in results]
    us = np.array([r.u for r in flat]).reshape(steps, N, m)
    iv = np.array([r.intervening for r in flat], bool).reshape(steps, N)
    h[:steps] = np.array([list(r.values.values()) for r in flat]).reshape(steps, N, nc)
    phi[:steps] = np.array([list(r.phi.values()) for r in flat]).reshape(steps, N, nc)
    st = np.array([status_codes[r.status] for r in flat], np.int32).reshape(steps, N)
    run_s = time.perf_counter() - t0
    fv = jax.jit(jax.vmap(filters[0].constraint_values, in_axes=(None, 0), axis_size=N))
    hT, phiT = fv(jnp.asarray(x), scenario.stacked_params())
    h[steps], phi[steps] = np.asarray(hT), np.asarray(phiT)
    if progress and steps % progress_every:
        progress(steps % progress_every)
    return SimResult(
        scenario=scenario.name, agents=agents, names=names, dt=dt, xs=xs, us=us, u_des=ud, intervening=iv,
        h=h, phi=phi, status=st, compile_s=compile_s, run_s=run_s, mode="loop-team" if team else "loop", kind=kind,
    )


def simulate(scenario, mode: str = "scan", **kw) -> SimResult:
    if mode == "scan":
        return simulate_scan(scenario, **kw)
    if mode == "loop":
        return simulate_loop(scenario, **kw)
    if mode == "loop-team":
        return simulate_loop(scenario, team=True, **kw)
    raise ValueError(f"mode must be 'scan', 'loop' or 'loop-team', got {mode!r}")


def simulate_batch(scenario, x0s, kind: str = "explicit_asif", steps: int | None = None, batch: int = 100,
                   progress: Callable[[int], None] | None = None, devices=None, **filter_opts) -> dict:
    """Many episodes from the initial states ``x0s`` (E, n), vmapped; per-episode statistics only.

    ``devices`` (default: every JAX device, of every process): with more than one, each program call runs
    ``batch`` episodes on every device (:mod:`rta_service.sim.devices`), the same per-device program as a
    single device's, so the statistics are identical to a one-device run's; an int takes the first ones.

    Returns numpy arrays: ``min_phi``/``min_h`` (E, nc) over time and agents,
    ``argmin_step`` (E, nc), ``interventions`` (E,), ``violations`` (E,)
    (steps with any φ < 0), ``fallbacks`` (E,); plus ``names``, ``compile_s``, ``run_s``, ``devices``.
    """
    from rta_service.sim import devices as dev

    devs = dev.select_devices(devices)
    steps, dt, N, filt, step, P, values = _vmapped_setup(scenario, kind, steps, filter_opts)
    nc = len(filt.constraint_names)

    def episode(x0):
        def body(carry, k):
            x, fs, mphi, arg, mh, n_iv, n_viol, n_fb = carry
            x_next, fs, (_, _, _, info) = step(x, fs, k)
            phi_k = info.phi.min(axis=0)
            better = phi_k < mphi
            return (
                x_next, fs, jnp.minimum(mphi, phi_k), jnp.where(better, k, arg).astype(jnp.int32),
                jnp.minimum(mh, info.h.min(axis=0)), (n_iv + info.intervening.sum()).astype(jnp.int32),
                (n_viol + jnp.any(info.phi < 0)).astype(jnp.int32), (n_fb + jnp.sum(info.status != 0)).astype(jnp.int32),
            ), None

        init = (x0, _stack_states(filt, N), jnp.full(nc, jnp.inf), jnp.zeros(nc, jnp.int32), jnp.full(nc, jnp.inf),
                jnp.int32(0), jnp.int32(0), jnp.int32(0))
        (xT, _, mphi, arg, mh, n_iv, n_viol, n_fb), _ = jax.lax.scan(body, init, jnp.arange(steps, dtype=jnp.int32))
        hT, phiT = values(xT, P)
        phiT = phiT.min(axis=0)
        arg = jnp.where(phiT < mphi, steps, arg)
        return (jnp.minimum(mphi, phiT), arg, jnp.minimum(mh, hT.min(axis=0)), n_iv,
                n_viol + jnp.any(phiT < 0), n_fb)

    x0s = np.asarray(x0s, np.float64)
    E = x0s.shape[0]
    batch = max(1, min(batch, E))
    D = len(devs)
    chunk = batch * D  # every device runs `batch` episodes per call: the single-device program's width
    pad = (-E) % chunk
    xpad = np.concatenate([x0s, np.repeat(x0s[-1:], pad, axis=0)]) if pad else x0s
    t0 = time.perf_counter()
    if D == 1:
        fn = jax.jit(jax.vmap(episode)).lower(jnp.asarray(xpad[:batch])).compile()
        place, fetch = jnp.asarray, np.asarray
    else:
        sharding = dev.episode_sharding(devs)
        spec = jax.ShapeDtypeStruct((chunk, xpad.shape[1]), jnp.float64, sharding=sharding)
        fn = jax.jit(jax.vmap(episode), in_shardings=sharding, out_shardings=sharding).lower(spec).compile()
        place, fetch = (lambda x: dev.put(x, sharding)), dev.fetch
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    parts = []
    for b in range(0, xpad.shape[0], chunk):
        out = fn(place(xpad[b : b + chunk]))
        parts.append([fetch(o) for o in out])
        if progress:
            progress(min(chunk, E - b))
    run_s = time.perf_counter() - t0
    cols = [np.concatenate([p[j] for p in parts])[:E] for j in range(6)]
    return {
        "names": tuple(filt.constraint_names), "min_phi": cols[0], "argmin_step": cols[1], "min_h": cols[2],
        "interventions": cols[3], "violations": cols[4], "fallbacks": cols[5], "compile_s": compile_s,
        "run_s": run_s, "steps": steps, "agents": N, "devices": D,
    }
