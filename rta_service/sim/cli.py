"""``rta-service simulate`` and ``rta-service verify``: argparse builds :class:`RunOptions`; ``main_simulate`` and
``main_verify`` run them."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rta_service import flags, registry
from rta_service.flags import DEFAULT_FILTER_KIND

# the scenario options these commands can set; which ones a scenario takes is in its registry entry
SCENARIO_FLAGS = ("deputies", "hocbf", "dim", "margin", "a_max", "thrust_limit", "u_max", "n_vehicles")


@dataclass
class RunOptions:
    """What ``simulate`` and ``verify`` run, apart from argparse."""

    scenario: str
    out: Path
    filter_kind: str = DEFAULT_FILTER_KIND
    scenario_options: dict = field(default_factory=dict)
    steps: int | None = None
    seed: int = 0
    mode: str = "scan"  # simulate: scan, loop or loop-team
    samples: int = 1000  # verify
    batch: int = 100  # verify: episodes per device per program call
    devices: int | None = None  # verify: JAX devices to shard the episodes over (None: all)
    coordinator: str | None = None  # verify over several hosts: jax.distributed's coordinator address
    num_processes: int | None = None
    process_id: int | None = None


def scenario_options(name: str, given: dict) -> dict:
    """The registry entry's command-line defaults, overridden by the options the user set (each one it takes)."""
    entry = registry.scenario_entry(name)
    given = {k: v for k, v in given.items() if v is not None}
    entry.check_settable(given)
    return {**{k: v for k, v in entry.parameters.items() if v is not None}, **given}


def options_from_args(args) -> RunOptions:
    opts = RunOptions(scenario=args.scenario, out=Path(args.out), filter_kind=args.filter_kind, steps=args.steps,
                      seed=args.seed,
                      scenario_options=scenario_options(args.scenario, {k: getattr(args, k) for k in SCENARIO_FLAGS}))
    for k in ("mode", "samples", "batch", "devices", "coordinator", "num_processes", "process_id"):
        if hasattr(args, k):
            setattr(opts, k, getattr(args, k))
    if opts.devices is not None and opts.coordinator is None and opts.num_processes is None:
        import jax  # (with jax.distributed, the devices are known only after it starts)

        if not 1 <= opts.devices <= jax.device_count():
            raise ValueError(f"--devices {opts.devices}: there are {jax.device_count()} JAX devices; give 1 to "
                             f"{jax.device_count()} (more CPU devices: XLA_FLAGS=--xla_force_host_platform_device_count=N)")
    return opts


def _scenario(opts: RunOptions):
    from rta_service.zoo import get_scenario

    return get_scenario(opts.scenario, **opts.scenario_options)


def add_scenario_option_flags(p) -> None:
    """The scenario options as flags (:data:`SCENARIO_FLAGS`; which ones a scenario takes is in its registry entry)."""
    p.add_argument("--deputies", type=int, default=None, help="inspection: number of deputies (default 5)")
    p.add_argument("--hocbf", action="store_true", default=None, help="inspection: HOCBF chief-collision constraint")
    p.add_argument("--dim", type=int, default=None, choices=(1, 2, 3), help="integrator: dimension (default 2)")
    p.add_argument("--margin", type=float, default=None,
                   help="inspection, multirotor: extra constant tightening of the explicit h (default 0: the reference h; sampled-data safety comes from the rows, see docs/zoo.md)")
    p.add_argument("--a-max", dest="a_max", type=float, default=None,
                   help="inspection: the braking acceleration the constraints assume (default 0.0760611, derived from the thrust limit)")
    p.add_argument("--thrust-limit", dest="thrust_limit", type=float, default=None,
                   help="inspection: the actuator bound in N (default 1; the constraints keep their a_max)")
    p.add_argument("--u-max", dest="u_max", type=float, default=None,
                   help="integrator: the actuator bound (default 1; the explicit h keeps its braking 0.5)")
    p.add_argument("--n-vehicles", dest="n_vehicles", type=int, default=None,
                   help="multirotor: number of vehicles (default 1)")


def _common(p):
    flags.add_scenario(p, positional=True)
    p.add_argument("--out", required=True, help="output directory")
    add_scenario_option_flags(p)
    flags.add_filter_kind(p)
    p.add_argument("--steps", type=int, default=None, help="number of steps (default: the scenario's)")
    p.add_argument("--seed", type=int, default=0)


def add_commands(sub) -> None:
    p = sub.add_parser("simulate", help="closed-loop simulation of a zoo scenario: summary, trajectory, figures")
    _common(p)
    p.add_argument("--mode", choices=("scan", "loop", "loop-team"), default="scan",
                   help="jitted lax.scan, a Python loop over per-agent rta.filter calls, or over one TeamFilter call per step")
    p.set_defaults(func=flags.command(options_from_args, main_simulate))
    p = sub.add_parser("verify", help="random safe initial conditions, all episodes vmapped: violations and margins")
    _common(p)
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--batch", type=int, default=100, help="episodes per vmapped batch (per device)")
    p.add_argument("--devices", type=int, default=None,
                   help="shard the episodes over the first N JAX devices (default: all; the results do not depend on it)")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="several hosts: jax.distributed's coordinator address (with --num-processes, --process-id; "
                        "the same command on every host, see docs/verify_devices.md)")
    p.add_argument("--num-processes", dest="num_processes", type=int, default=None)
    p.add_argument("--process-id", dest="process_id", type=int, default=None)
    p.set_defaults(func=flags.command(options_from_args, main_verify))


def main_simulate(args: RunOptions) -> int:
    from tqdm import tqdm

    from rta_service.sim import simulate
    from rta_service.sim.figures import write_figures

    sc = _scenario(args)
    steps = sc.steps if args.steps is None else args.steps
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    with tqdm(total=steps, desc=f"simulate {sc.name} ({args.mode})", unit="step") as bar:
        kw = {"chunks": 10} if args.mode == "scan" else {}
        res = simulate(sc, mode=args.mode, kind=args.filter_kind, steps=steps, progress=bar.update, **kw)
    summary = res.summary()
    hocbf = bool(args.scenario_options.get("hocbf", False))
    summary["hocbf"] = hocbf
    summary["seed"] = args.seed
    if sc.name == "inspection":
        N = len(sc.agents)
        P = res.xs[:, : 6 * N].reshape(-1, N, 6)[:, :, :3]
        summary["min_chief_distance"] = float(np.linalg.norm(P, axis=2).min())
    np.savez_compressed(
        out / "trajectory.npz", t=res.t, x=res.xs, u=res.us, u_des=res.u_des, intervening=res.intervening,
        h=res.h, phi=res.phi, status=res.status, constraint_names=np.array(res.names), agents=np.array(res.agents),
    )
    figs = write_figures(res, out / "figures", hocbf=hocbf)
    summary["figures"] = [str(f.relative_to(out)) for f in figs]
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: summary[k] for k in ("scenario", "steps", "interventions", "violations", "compile_s", "run_s")}))
    return 0 if summary["violations"] == 0 else 1


def sample_safe(sc, kind: str, count: int, seed: int) -> tuple[np.ndarray, int]:
    """Rejection sampling: initial states where every agent's h ≥ 0 and φ ≥ 0. Returns (states, tried)."""
    import jax
    import jax.numpy as jnp

    filt = sc.make_filter(sc.agents[0], kind)
    vals = jax.jit(jax.vmap(jax.vmap(filt.constraint_values, in_axes=(None, 0), axis_size=len(sc.agents)), in_axes=(0, None)))
    P = sc.stacked_params()
    rng = np.random.default_rng(seed)
    keep, tried = [], 0
    while sum(len(k) for k in keep) < count:
        cand = sc.sampler(rng, 4096)
        tried += len(cand)
        h, phi = vals(jnp.asarray(cand), P)
        ok = np.all(np.asarray(h) >= 0, axis=(1, 2)) & np.all(np.asarray(phi) >= 0, axis=(1, 2))
        keep.append(cand[ok])
        found = sum(len(k) for k in keep)
        if found < count and tried >= max(1000 * count, 100_000):  # small counts still get a fair search
            raise RuntimeError(f"rejection sampling found {found} safe initial states of {count} in {tried} candidates")
    return np.concatenate(keep)[:count], tried


def main_verify(args: RunOptions) -> int:
    from tqdm import tqdm

    from rta_service.sim import simulate_batch
    from rta_service.sim.figures import histogram_figure

    import jax

    if args.coordinator is not None or args.num_processes is not None:
        from rta_service.sim.devices import initialize_distributed

        initialize_distributed(args.coordinator, args.num_processes, args.process_id)  # before any computation
    sc = _scenario(args)
    steps = args.steps if args.steps is not None else sc.steps
    out = args.out
    x0s, tried = sample_safe(sc, args.filter_kind, args.samples, args.seed)
    with tqdm(total=args.samples, desc=f"verify {sc.name}", unit="episode") as bar:
        st = simulate_batch(sc, x0s, kind=args.filter_kind, steps=steps, batch=args.batch, progress=bar.update,
                            devices=args.devices)
    names = st["names"]
    worst = st["min_phi"].min(axis=1)
    e = int(np.argmin(worst))
    k = int(np.argmin(st["min_phi"][e]))
    agent_steps = steps * len(sc.agents)
    report = {
        "scenario": sc.name, "filter_kind": args.filter_kind, "samples": args.samples, "candidates_tried": tried, "steps": steps,
        "deputies": len(sc.agents), "seed": args.seed,
        "violations": int(st["violations"].sum()), "episodes_with_violations": int((st["violations"] > 0).sum()),
        "fallbacks": int(st["fallbacks"].sum()),
        "intervention_rate": {"mean": float(st["interventions"].mean() / agent_steps),
                              "min": float(st["interventions"].min() / agent_steps),
                              "max": float(st["interventions"].max() / agent_steps)},
        "worst_margin": {"phi": float(worst[e]), "constraint": names[k], "episode": e,
                         "step": int(st["argmin_step"][e, k]), "initial_state": x0s[e].tolist()},
        "min_phi": {n: float(st["min_phi"][:, j].min()) for j, n in enumerate(names)},
        "min_h": {n: float(st["min_h"][:, j].min()) for j, n in enumerate(names)},
        "compile_s": st["compile_s"], "run_s": st["run_s"],
        "devices": st["devices"], "processes": jax.process_count(),
    }
    code = 0 if report["violations"] == 0 else 1
    if jax.process_index() != 0:  # every process has the whole result; one writes it
        return code
    out.mkdir(parents=True, exist_ok=True)
    (out / "figures").mkdir(exist_ok=True)
    histogram_figure(st, out / "figures" / "min_phi_histogram.png",
                     f"verify {sc.name}: min φ per episode ({args.samples} episodes × {steps} steps)")
    np.savez_compressed(out / "episodes.npz", x0=x0s, **{k: v for k, v in st.items() if isinstance(v, np.ndarray)})
    (out / "verify.json").write_text(json.dumps(report, indent=2))
    print(json.dumps({k: report[k] for k in ("scenario", "samples", "steps", "violations", "worst_margin", "run_s",
                                             "devices")}))
    return code
