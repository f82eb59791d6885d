"""Closed loops with an FMU as the truth model.

- :func:`run_local`: the filters run in this process with an FMU propagator
  (implicit kinds: backup trajectories from the FMU, sensitivities from the
  JAX model along them); records where each trajectory came from and how far
  the FMU's backup trajectory is from the JAX model's prediction.
- :func:`run_service`: every decision is a request to the RTA service over
  Zenoh (:class:`~rta_service.service.client.RTAClient`); records round-trip latency.

Both return a :class:`rta_service.sim.runner.SimResult`, so the summary and
figures are the simulator's (``SimResult.summary``, ``write_figures``);
:func:`write_outputs` writes ``summary.json``, ``trajectory.npz`` and
``figures/`` as ``rta-service simulate`` does.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

import numpy as np

import rta_service as rta  # noqa: F401  (float64)
from rta_service.status import STATUS_NAMES

STATUS_CODES = {v: k for k, v in STATUS_NAMES.items()}
OTHER_STATUS = 99  # a service status outside the filter codes (e.g. "fail_safe"), or a failed request


def describe(a, scale: float = 1.0) -> dict:
    """``{n, mean, p50, p99, max}`` of a sample (NaN-free), scaled."""
    a = np.asarray(a, np.float64).ravel() * scale
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"n": 0, "mean": None, "p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(a, [50, 99])
    return {"n": int(a.size), "mean": float(a.mean()), "p50": float(p50), "p99": float(p99), "max": float(a.max())}


class RecordingPropagator:
    """Delegates to an external propagator and keeps the last rollout (for the mismatch report)."""

    is_jax = False

    def __init__(self, inner):
        self.inner = inner
        self.last = None  # (x0, c0, Trajectory)

    def step(self, x, u, dt, p=None):
        return self.inner.step(x, u, dt, p)

    def rollout(self, x0, backup, c0, horizon_steps, dt, p=None):
        tr = self.inner.rollout(x0, backup, c0, horizon_steps, dt, p)
        self.last = (np.array(x0, np.float64), c0, tr)
        return tr

    def __getattr__(self, name):
        return getattr(self.inner, name)


class Monitor:
    """``(h, phi)`` of shape (T, N, nc) at every recorded state, one jitted call (for any filter kind's constraints)."""

    def __init__(self, scenario, kind: str = "explicit_asif", filt=None):
        import jax

        self.scenario = scenario
        self.filter = scenario.make_filter(scenario.agents[0], kind) if filt is None else filt
        self.names = tuple(self.filter.constraint_names)
        N = len(scenario.agents)
        self._fn = jax.jit(jax.vmap(jax.vmap(self.filter.constraint_values, in_axes=(None, 0), axis_size=N), in_axes=(0, None)))
        self._P = scenario.stacked_params()

    def warm(self, T: int) -> "Monitor":
        """Compile for ``T`` states ahead of time."""
        self(np.tile(np.asarray(self.scenario.initial_state(), np.float64), (int(T), 1)))
        return self

    def __call__(self, xs):
        import jax.numpy as jnp

        h, phi = self._fn(jnp.asarray(xs), self._P)
        return np.asarray(h), np.asarray(phi)


def _position_velocity_split(scenario):
    """Index arrays of the agents' position and velocity components (CWH layout: p then v per agent)."""
    pos, vel = [], []
    for a in scenario.agents:
        s = range(*scenario.agent_slices[a].indices(scenario.state_dim))
        k = len(s) // 2
        pos += list(s)[:k]
        vel += list(s)[k:]
    return np.asarray(pos, int), np.asarray(vel, int)


def _norms_per_agent(D, idx, N):
    """Per-agent Euclidean norm of the components ``idx`` of rows of ``D`` (..., n) -> (..., N)."""
    sub = D[..., idx]
    return np.linalg.norm(sub.reshape(sub.shape[:-1] + (N, -1)), axis=-1)


def one_step_mismatch(scenario, prediction_error) -> dict:
    """Truth (FMU) vs the scenario model's one-step prediction, per agent step."""
    if not len(prediction_error):
        return {}
    E = np.asarray(prediction_error)
    pos, vel = _position_velocity_split(scenario)
    N = len(scenario.agents)
    return {"position_m": describe(_norms_per_agent(E, pos, N)), "velocity_mps": describe(_norms_per_agent(E, vel, N))}


def _result(scenario, names, kind, mode, xs, us, ud, iv, h, phi, st, compile_s, run_s, extra):
    from rta_service.sim.runner import SimResult

    return SimResult(scenario=scenario.name, agents=list(scenario.agents), names=tuple(names), dt=float(scenario.dt),
                     xs=xs, us=us, u_des=ud, intervening=iv, h=h, phi=phi, status=st, compile_s=compile_s,
                     run_s=run_s, mode=mode, kind=kind, extra=extra)


# ------------------------------------------------------------------ local
def run_local(scenario, kind: str = "implicit_asif", *, fmu=None, plant_mass: float = 12.0, propagator_mass: float | None = None,
              steps: int | None = None, progress: Callable[[int], None] | None = None, progress_every: int = 100,
              propagator_hook: Callable | None = None, mismatch: bool = True, mapping=None, **filter_opts):
    """One filter per agent in this process; the plant is an FMU; implicit kinds use FMU trajectories.

    ``plant_mass``: the FMU's mass (the truth); ``propagator_mass``: the mass of
    the FMU the filters roll out on (default: the plant's; the filters' JAX
    model keeps the scenario's). ``mapping``: the FMU's variables for the
    scenario's state and inputs (:class:`~rta_service.cosim.mapping.FMUMapping`;
    default the bundled CWH FMU's, with ``plant_mass`` / ``propagator_mass``;
    a user mapping's parameters go to the plant and the propagator alike). ``propagator_hook(prop)`` may wrap or modify
    each agent's FMU propagator (fault injection). The summary ``extra`` holds
    ``trajectory`` (counts per source), ``model_mismatch`` and ``fmu``.
    """
    import jax

    from rta_service.fmu import FMUPropagator, build_fmu

    from .mapping import CWH_N, cwh_mapping
    from .plant import FMUScenarioPlant

    path = build_fmu() if fmu is None else fmu
    steps = scenario.steps if steps is None else int(steps)
    dt = float(scenario.dt)
    agents = list(scenario.agents)
    N, m = len(agents), scenario.control_dim
    implicit = kind.startswith("implicit")
    pm = plant_mass if propagator_mass is None else propagator_mass
    mp = cwh_mapping(plant_mass) if mapping is None else mapping
    prop_params = {"m": pm, "n": CWH_N} if mp.is_cwh else dict(mp.parameters)
    props, recs, filters = [], [], []
    plant = FMUScenarioPlant(scenario, path, mapping=mp)
    try:
        for a in agents:
            opts = dict(filter_opts)
            if implicit:
                prop = FMUPropagator(path, state=mp.state, inputs=mp.inputs, parameters=prop_params,
                                     instance_name=f"{a}-propagator")
                props.append(prop)
                if scenario.state_dim != prop.n:
                    raise ValueError("FMU trajectories need a single-agent scenario whose state is the FMU state "
                                     f"({scenario.name!r} has {scenario.state_dim} states, the FMU {prop.n})")
                inner = propagator_hook(prop) if propagator_hook else prop
                rec = RecordingPropagator(inner)
                recs.append(rec)
                opts["propagator"] = rec
            f = scenario.make_filter(a, kind, **opts)
            if implicit:  # the FMU rollout clips the backup's commands to the bounds the model clips them to
                prop.u_min = np.asarray(f.system.control_lower, np.float64)
                prop.u_max = np.asarray(f.system.control_upper, np.float64)
            filters.append(f)
        names = tuple(filters[0].constraint_names)
        x = plant.reset()
        t0 = time.perf_counter()
        for f in filters:
            f.warmup(x, np.zeros(m), dt)
        model_xs = None
        if implicit and mismatch:
            f0 = filters[0]
            H, bdt = f0.backup_window, f0._bdt(dt)
            model_xs = jax.jit(lambda x0, c0: f0.model.rollout(x0, f0.backup, c0, H, bdt, f0.params).xs)
        for r in recs:
            r.last = None
        compile_s = time.perf_counter() - t0


        xs = np.empty((steps + 1, x.size))
        us, ud = np.empty((steps, N, m)), np.empty((steps, N, m))
        iv = np.empty((steps, N), bool)
        st = np.empty((steps, N), np.int32)
        sources: dict[str, int] = {}
        traj_dp, traj_dv = [], []
        pos, vel = _position_velocity_split(scenario)
        t0 = time.perf_counter()
        for k in range(steps):
            xs[k] = x
            U_des = scenario.primary_all(x, k * dt)
            u_all = {}
            for i, (a, f) in enumerate(zip(agents, filters)):
                res = f.filter(x, U_des[i], dt)
                u_all[a] = us[k, i] = res.u
                ud[k, i] = U_des[i]
                iv[k, i] = res.intervening
                st[k, i] = STATUS_CODES.get(res.status, OTHER_STATUS)
                src = res.trajectory or "none"
                sources[src] = sources.get(src, 0) + 1
                if model_xs is not None and src == "external" and recs[i].last is not None:
                    x0, c0, tr = recs[i].last
                    D = np.abs(np.asarray(tr.xs) - np.asarray(model_xs(x0, c0)))
                    traj_dp.append(np.linalg.norm(D[:, pos], axis=1).max())
                    traj_dv.append(np.linalg.norm(D[:, vel], axis=1).max())
            x = plant.step(u_all, dt)
            if progress and (k + 1) % progress_every == 0:
                progress(progress_every)
        xs[steps] = x
        run_s = time.perf_counter() - t0
        if progress and steps % progress_every:
            progress(steps % progress_every)
        h, phi = Monitor(scenario, filt=filters[0])(xs)
        if mp.is_cwh:
            mm = {"plant_mass": plant_mass, "propagator_mass": pm if implicit else None, "model_mass": 12.0}
        else:
            mm = {"fmu_parameters": dict(mp.parameters)}
        mm["one_step"] = one_step_mismatch(scenario, plant.prediction_error)
        if implicit and mismatch:
            mm["backup_trajectory"] = {"horizon_steps": filters[0].backup_window,
                                       "max_position_m": describe(traj_dp), "max_velocity_mps": describe(traj_dv)}
        extra = {"trajectory": sources, "model_mismatch": mm, "plant": "fmu", "fmu": str(path),
                 "fmu_mapping": {**mp.describe(), "state": plant.state_names, "inputs": plant.input_names},
                 "decisions": "local",
                 "step_ms_per_agent": run_s / max(1, steps * N) * 1e3}
        if implicit:
            extra["backup_window"] = filters[0].backup_window
            extra["propagator_mode"] = props[0].mode
        return _result(scenario, names, kind, "cosim-local", xs, us, ud, iv, h, phi, st, compile_s, run_s, extra)
    finally:
        plant.close()
        for p in props:
            p.close()


# ---------------------------------------------------------------- service
def client_fail_safe(scenario, agent: str, x, u_lo, u_hi) -> np.ndarray:
    """The command applied when a request fails: ``scenario.fail_safe(agent, x)``, zero where it
    raises or is not finite, always clipped to the control bounds ``[u_lo, u_hi]``."""
    m = int(scenario.control_dim)
    try:
        u = np.asarray(scenario.fail_safe(agent, x), np.float64).reshape(m)
    except Exception:  # noqa: BLE001 - a broken fail-safe must not stop the loop unsafely
        u = np.zeros(m)
    u = np.where(np.isfinite(u), u, 0.0)
    return np.clip(u, u_lo, u_hi)


def run_service(scenario, client, plant, *, kind: str = "explicit_asif", steps: int | None = None,
                progress: Callable[[int, dict], None] | None = None, progress_every: int = 20,
                max_consecutive_errors: int = 10, service_alive: Callable[[], bool] | None = None,
                monitor: "Monitor | None" = None):
    """The closed loop with every decision a request to the service (one per agent per step).

    ``plant`` has ``reset()``/``step(u_all, dt)`` (e.g. :class:`FMUScenarioPlant`).
    A failed request (timeout, error reply) applies the scenario's fail-safe
    command for that agent and is counted (``request_errors``); after
    ``max_consecutive_errors`` failures in a row the run stops with
    :class:`RuntimeError`. ``progress(n_steps, info)`` is called every
    ``progress_every`` steps with live figures. ``monitor``: a (warmed)
    :class:`Monitor` for the constraint values of the recorded states.
    """
    from rta_service.service.client import RTAError

    steps = scenario.steps if steps is None else int(steps)
    dt = float(scenario.dt)
    agents = list(scenario.agents)
    N, m = len(agents), scenario.control_dim
    monitor = Monitor(scenario, kind) if monitor is None else monitor  # h, φ of the recorded states
    names = monitor.names
    u_lo, u_hi = monitor.filter.system.control_lower, monitor.filter.system.control_upper
    for a in agents:  # a new run: fresh filter state and seq/t bookkeeping on the service (our agents only)
        client.reset(a)
    x = plant.reset()
    xs = np.empty((steps + 1, x.size))
    us, ud = np.empty((steps, N, m)), np.empty((steps, N, m))
    iv = np.zeros((steps, N), bool)
    st = np.empty((steps, N), np.int32)
    rtt = np.full((steps, N), np.nan)
    svc = np.full((steps, N), np.nan)
    errors: dict[str, int] = {}
    consecutive = 0
    fallbacks: dict[str, int] = {}
    t_run = time.perf_counter()
    for k in range(steps):
        xs[k] = x
        U_des = scenario.primary_all(x, k * dt)
        u_all = {}
        for i, a in enumerate(agents):
            t0 = time.perf_counter()
            try:
                r = client.filter(a, x, U_des[i], dt, t=k * dt)
            except RTAError as exc:
                rtt[k, i] = (time.perf_counter() - t0) * 1e6
                name = type(exc).__name__
                errors[name] = errors.get(name, 0) + 1
                consecutive += 1
                if consecutive >= max_consecutive_errors or (service_alive is not None and not service_alive()):
                    raise RuntimeError(f"the RTA service stopped answering at step {k} ({agents[i]}): {exc}") from exc
                u = client_fail_safe(scenario, a, x, u_lo, u_hi)
                iv[k, i], st[k, i] = True, OTHER_STATUS
            else:
                rtt[k, i] = (time.perf_counter() - t0) * 1e6
                consecutive = 0
                u = r.u
                svc[k, i] = r.latency_us
                iv[k, i] = r.intervening
                st[k, i] = STATUS_CODES.get(r.status, OTHER_STATUS)
                if r.fallback is not None:
                    fallbacks[r.fallback] = fallbacks.get(r.fallback, 0) + 1
            u_all[a] = us[k, i] = u
            ud[k, i] = U_des[i]
        x = plant.step(u_all, dt)
        if progress and ((k + 1) % progress_every == 0 or k + 1 == steps):
            done = (k + 1) % progress_every or progress_every
            w = rtt[max(0, k + 1 - 200) : k + 1]
            progress(done, {"p50_us": float(np.nanmedian(w)), "errors": sum(errors.values())})
    xs[steps] = x
    run_s = time.perf_counter() - t_run
    h, phi = monitor(xs)
    extra = {
        "plant": "fmu",
        "decisions": "service",
        "latency_us": {"round_trip": describe(rtt), "service": describe(svc)},
        "request_errors": errors,
        "service_fallbacks": fallbacks,
        "requests": int(np.isfinite(rtt).sum()),
        "model_mismatch": {"one_step": one_step_mismatch(scenario, getattr(plant, "prediction_error", []))},
    }
    return _result(scenario, names, kind, "cosim-service", xs, us, ud, iv, h, phi, st, 0.0, run_s, extra)


# ----------------------------------------------------------------- output
def write_outputs(res, out, extra: dict | None = None) -> dict:
    """``summary.json``, ``trajectory.npz`` and ``figures/`` as ``rta-service simulate`` writes them; returns the summary."""
    from rta_service.sim.figures import write_figures

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = res.summary()
    if res.scenario == "inspection":
        N = len(res.agents)
        P = res.xs[:, : 6 * N].reshape(-1, N, 6)[:, :, :3]
        summary["min_chief_distance"] = float(np.linalg.norm(P, axis=2).min())
    summary.update(extra or {})
    np.savez_compressed(
        out / "trajectory.npz", t=res.t, x=res.xs, u=res.us, u_des=res.u_des, intervening=res.intervening,
        h=res.h, phi=res.phi, status=res.status, constraint_names=np.array(res.names), agents=np.array(res.agents),
    )
    figs = write_figures(res, out / "figures")
    summary["figures"] = [str(Path(f).relative_to(out)) for f in figs]
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
