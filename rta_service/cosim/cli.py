"""``rta-service cosim`` and ``rta-service demo``.

``cosim``: a zoo scenario whose plant is an FMU (one instance per agent, the
truth model); the primary controller and the plant run here; every filter
decision is a request to the RTA service over Zenoh (a service already
answering at ``--connect``, or one started as a subprocess on a free loopback
port). ``--local`` runs the filters in this process instead (implicit kinds
then roll their backup trajectories out on the FMU).

``demo``: the project's main job on embedded defaults: the 5-deputy
inspection, 5 FMU plants, the service started in peer mode, 2000 steps.

Exit status: 0 success; 1 a constraint was violated; 2 an error (service,
FMU, failed requests); 130 interrupted. The service subprocess is always
stopped.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

EXIT_OK, EXIT_VIOLATION, EXIT_ERROR, EXIT_INTERRUPTED = 0, 1, 2, 130
COSIM_SCENARIOS = ("docking-3d", "inspection")
KIND_CHOICES = ("explicit_asif", "explicit_simplex", "implicit_asif", "implicit_simplex")


def _listen(args) -> str | None:
    from .service import endpoint

    if args.listen:
        return args.listen
    if args.port:
        return endpoint(args.port)
    return None


def _term_to_interrupt():
    """SIGTERM behaves like Ctrl-C, so the ``finally`` blocks stop the service."""

    def handler(signum, frame):
        raise KeyboardInterrupt

    try:
        return signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        return None


def _fmt(v, spec=".1f"):
    return "n/a" if v is None else format(v, spec)


def _print_summary(summary: dict, out: Path, wall_s: float) -> None:
    lat = summary.get("latency_us", {}).get("round_trip", {})
    svc = summary.get("latency_us", {}).get("service", {})
    lines = [
        f"scenario        {summary['scenario']} ({summary['deputies']} agent(s), {summary['steps']} steps, "
        f"filter {summary['kind']}, decisions: {summary.get('decisions')})",
        f"violations      {summary['violations']} (steps with any φ < 0)",
    ]
    if "min_chief_distance" in summary:
        lines.append(f"min chief dist  {summary['min_chief_distance']:.3f} m (collision at 10 m)")
    lines.append(f"min φ           {min(summary['min_phi'].values()):.4g} "
                 f"({min(summary['min_phi'], key=summary['min_phi'].get)})")
    lines.append(f"interventions   {summary['interventions']} of {summary['agent_steps']} agent steps")
    if lat:
        lines.append(f"latency         round trip p50 {_fmt(lat.get('p50'))} µs, p99 {_fmt(lat.get('p99'))} µs "
                     f"(service compute p50 {_fmt(svc.get('p50'))} µs) over {lat.get('n')} requests")
    errs = summary.get("request_errors") or {}
    if errs:
        lines.append(f"request errors  {errs}")
    if summary.get("trajectory"):
        lines.append(f"trajectories    {summary['trajectory']}")
    mm = summary.get("model_mismatch", {}).get("one_step", {})
    if mm:
        lines.append(f"model mismatch  one step: max |Δp| {mm['position_m']['max']:.3g} m, "
                     f"max |Δv| {mm['velocity_mps']['max']:.3g} m/s (FMU truth vs JAX model)")
    lines.append(f"wall time       {wall_s:.1f} s (loop {summary['run_s']:.1f} s)")
    lines.append(f"outputs         {out / 'summary.json'}, {out / 'trajectory.npz'}")
    for f in summary.get("figures", []):
        lines.append(f"figure          {out / f}")
    print("\n".join(lines), flush=True)


def run(args, *, scenario_name: str, demo: bool = False) -> int:
    """Shared body of ``cosim`` and ``demo``."""
    from tqdm import tqdm

    from rta_service.fmu import FMUError, build_fmu
    from rta_service.zoo import get_scenario

    from .plant import FMUScenarioPlant
    from .runner import Monitor, run_local, run_service, write_outputs
    from .service import ServiceError, connect_or_start

    wall0 = time.perf_counter()
    old_term = _term_to_interrupt()
    out = Path(args.out)
    client = sp = plant = None
    tag = "rta-service demo" if demo else "rta-service cosim"
    try:
        fmu = Path(args.fmu) if args.fmu else build_fmu()
        sc = get_scenario(scenario_name)
        steps = sc.steps if args.steps is None else int(args.steps)
        if steps < 1:
            raise ValueError("--steps must be >= 1")
        kind = args.rta
        params = {"m": float(args.mass), "n": 0.001027}
        desc = f"{'demo' if demo else 'cosim'} {sc.name}"
        if getattr(args, "local", False):
            with tqdm(total=steps, desc=desc + " (local)", unit="step", disable=args.no_progress) as bar:
                res = run_local(sc, kind, fmu=fmu, plant_mass=float(args.mass), steps=steps, progress=bar.update,
                                progress_every=20)
            extra = {"wall_s": None}
        else:
            plant = FMUScenarioPlant(sc, fmu, parameters=params)
            t0 = time.perf_counter()
            monitor = Monitor(sc, kind)
            client, sp = connect_or_start(sc.name, args.connect, name=args.service_name, filter_kind=kind,
                                          listen=_listen(args), meanwhile=lambda: monitor.warm(steps + 1))
            startup_s = time.perf_counter() - t0
            if not args.no_progress:
                how = f"started (pid {sp.proc.pid}) on {sp.listen}" if sp else f"reached at {', '.join(args.connect)}"
                print(f"{tag}: RTA service {how} in {startup_s:.1f} s", file=sys.stderr, flush=True)
            with tqdm(total=steps, desc=desc, unit="step", disable=args.no_progress) as bar:
                def progress(n, info):
                    bar.set_postfix_str(f"rtt p50 {info['p50_us']:.0f} µs, errors {info['errors']}", refresh=False)
                    bar.update(n)

                res = run_service(sc, client, plant, kind=kind, steps=steps, progress=progress,
                                  service_alive=(lambda: sp.running) if sp else None, monitor=monitor)
            extra = {"service": {"started": sp is not None, "endpoint": sp.listen if sp else list(args.connect),
                                 "startup_s": startup_s, "name": args.service_name}}
        extra["fmu"] = str(fmu)
        extra["fmu_parameters"] = params
        wall = time.perf_counter() - wall0
        extra["wall_s"] = wall
        summary = write_outputs(res, out, extra)
        _print_summary(summary, out, wall)
        if summary.get("request_errors"):
            return EXIT_ERROR
        return EXIT_OK if summary["violations"] == 0 else EXIT_VIOLATION
    except KeyboardInterrupt:
        print(f"\n{tag}: interrupted; stopping", file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED
    except (FMUError, ServiceError, RuntimeError, ValueError, KeyError, OSError) as exc:
        print(f"{tag}: error: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return EXIT_ERROR
    finally:
        if client is not None:
            client.close()
        if sp is not None:
            rc = sp.stop()
            if not args.no_progress:
                print(f"{tag}: RTA service stopped (exit status {rc})", file=sys.stderr, flush=True)
        if plant is not None:
            plant.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)


def cmd_cosim(args) -> int:
    return run(args, scenario_name=args.scenario)


def cmd_demo(args) -> int:
    return run(args, scenario_name="inspection", demo=True)


def _common(p, out_default: str, steps_help: str):
    p.add_argument("--out", default=out_default, help=f"output folder (default {out_default})")
    p.add_argument("--fmu", default=None, help="plant FMU (default: the bundled CWH FMU, built if needed)")
    p.add_argument("--steps", type=int, default=None, help=steps_help)
    p.add_argument("--mass", type=float, default=12.0, help="the plant FMU's mass m [kg] (default 12, the model's)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="use a service already answering here (default: start one)")
    p.add_argument("--listen", default=None, metavar="ENDPOINT",
                   help="listen endpoint of the started service (default: a free tcp/127.0.0.1 port)")
    p.add_argument("--port", type=int, default=None, help="shorthand for --listen tcp/127.0.0.1:PORT")
    p.add_argument("--service-name", dest="service_name", default="rta", help="service name (rta/<name>/...)")
    p.add_argument("--no-progress", dest="no_progress", action="store_true", help="no progress bar or status lines")


def add_commands(subparsers) -> None:
    p = subparsers.add_parser(
        "cosim", help="co-simulation: FMU plant, decisions over the RTA service",
        description="The plant FMU is the truth model; primary and plant run here; every filter decision goes "
                    "through the Zenoh RTA service (started as a subprocess unless one answers at --connect).")
    p.add_argument("--scenario", default="docking-3d", choices=COSIM_SCENARIOS, help="zoo scenario (default docking-3d)")
    _common(p, "rta-cosim-out", "number of steps (default: the scenario's)")
    p.add_argument("--rta", default="explicit_asif", choices=KIND_CHOICES,
                   help="filter kind (the service's --filter-kind; default explicit_asif)")
    p.add_argument("--local", action="store_true",
                   help="filters in this process instead of the service (implicit kinds roll out on the FMU)")
    p.set_defaults(func=cmd_cosim)

    d = subparsers.add_parser(
        "demo", help="the 5-deputy inspection: 5 FMU plants, every decision over Zenoh (no arguments needed)",
        description="Builds the CWH FMU if needed, starts the RTA service (peer mode, subprocess), runs the 5-deputy "
                    "inspection with one FMU plant per deputy and one service request per deputy per step, "
                    "prints the summary and writes summary.json, trajectory.npz and figures.")
    _common(d, "rta-demo-out", "number of steps (default 2000)")
    d.set_defaults(func=cmd_demo, rta="explicit_asif", local=False)
