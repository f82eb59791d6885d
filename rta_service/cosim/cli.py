"""``rta-service cosim``: argparse builds :class:`CosimOptions`; :func:`main` runs them (``demo`` too,
see :mod:`rta_service.demo`).

``cosim``: a registered scenario whose plant is an FMU (one instance per agent, the
truth model); the primary controller and the plant run here; every filter
decision is a request to the RTA service over Zenoh (a service already
answering at ``--connect``, or one started as a subprocess on a free loopback
port). ``--local`` runs the filters in this process instead (implicit kinds
then roll their backup trajectories out on the FMU).

``demo`` (:mod:`rta_service.demo`) is ``cosim`` on embedded defaults: the
5-deputy inspection, 5 FMU plants, the service started in peer mode.

``--fmu PATH`` may be any FMI 2.0/3.0 co-simulation FMU that implements the
scenario's plant: ``--fmu-map FILE.toml`` or ``--fmu-state``/``--fmu-inputs``/
``--fmu-param`` map its variables onto the scenario's state and inputs
(without them: the CWH names for the bundled FMU, else what the FMU's
``ModelStructure`` lists; :mod:`rta_service.cosim.mapping`). The mapping
and the FMU are checked before any service starts or progress bar shows.

Exit status: 0 success; 1 a constraint was violated; 2 an error (service,
FMU, failed requests); 130 interrupted. The service subprocess is always
stopped.
"""

from __future__ import annotations

import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from rta_service import flags
from rta_service.flags import DEFAULT_FILTER_KIND

EXIT_OK, EXIT_VIOLATION, EXIT_ERROR, EXIT_INTERRUPTED = 0, 1, 2, 130
FMU_TAG = "cwh-fmu"  # the registry tag of scenarios whose plant the bundled CWH FMU is
DEFAULT_SCENARIO = "docking-3d"


@dataclass
class CosimOptions:
    """What ``cosim`` (and ``demo``) run, apart from argparse."""

    scenario: str = DEFAULT_SCENARIO
    out: Path = Path("rta-cosim-out")
    filter_kind: str = DEFAULT_FILTER_KIND
    fmu: Path | None = None  # default: the bundled CWH FMU, built if needed
    steps: int | None = None
    mass: float | None = None  # the CWH FMU's m (default 12); refused with a user mapping
    fmu_state: tuple[str, ...] | None = None  # the FMU's state variables (default: see cosim.mapping)
    fmu_inputs: tuple[str, ...] | None = None
    fmu_parameters: dict | None = None  # --fmu-param NAME=VALUE
    fmu_map: Path | None = None  # a TOML file with an [fmu] table
    connect: list[str] | None = None  # a service already answering there
    listen: str | None = None  # the started service's endpoint (default: a free loopback port)
    service_name: str = "rta"
    no_progress: bool = False
    local: bool = False
    demo: bool = False  # named "demo" in messages


def options_from_args(args, **fixed) -> CosimOptions:
    """The options of a parsed ``cosim``/``demo`` command line (``fixed`` overrides; raises ConfigError)."""
    from .mapping import names, parameter_flags
    from .service import endpoint

    listen = flags.endpoints("--listen", args.listen)
    if listen and len(listen) > 1:
        raise flags.ConfigError("--listen", f"the started service listens on one endpoint, got {listen}")
    listen = listen[0] if listen else (endpoint(args.port) if args.port else None)
    values = dict(scenario=getattr(args, "scenario", None), out=Path(args.out),
                  filter_kind=getattr(args, "filter_kind", DEFAULT_FILTER_KIND),
                  fmu=Path(args.fmu) if args.fmu else None, steps=args.steps,
                  mass=None if args.mass is None else float(args.mass),
                  fmu_state=names("--fmu-state", args.fmu_state), fmu_inputs=names("--fmu-inputs", args.fmu_inputs),
                  fmu_parameters=parameter_flags(args.fmu_param) or None,
                  fmu_map=Path(args.fmu_map) if args.fmu_map else None,
                  connect=flags.endpoints("--connect", args.connect), listen=listen,
                  service_name=flags.service_name("--service-name", args.service_name),
                  no_progress=bool(args.no_progress), local=bool(getattr(args, "local", False)))
    values.update(fixed)
    return CosimOptions(**values)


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


def main(args: CosimOptions) -> int:
    """Run a co-simulation; returns the exit status (``EXIT_*``)."""
    from tqdm import tqdm

    from rta_service.fmu import FMUError, build_fmu
    from rta_service.zoo import get_scenario

    from .mapping import DEFAULT_MASS, choose
    from .plant import FMUScenarioPlant
    from .runner import Monitor, run_local, run_service, write_outputs
    from .service import ServiceError, connect_or_start

    wall0 = time.perf_counter()
    old_term = _term_to_interrupt()
    out = Path(args.out)
    client = sp = plant = None
    demo = args.demo
    tag = "rta-service demo" if demo else "rta-service cosim"
    try:
        if args.steps is not None and args.steps < 1:  # before any work (the FMU build, the service)
            raise ValueError(f"--steps must be >= 1, got {args.steps}")
        mapping = choose(args.fmu, state=args.fmu_state, inputs=args.fmu_inputs, parameters=args.fmu_parameters,
                         map_file=args.fmu_map, mass=args.mass)  # a bad mapping: before the FMU build
        mass = DEFAULT_MASS if args.mass is None else float(args.mass)
        fmu = args.fmu or build_fmu()
        sc = get_scenario(args.scenario)
        steps = sc.steps if args.steps is None else int(args.steps)
        kind = args.filter_kind
        params = dict(mapping.parameters)
        desc = f"{'demo' if demo else 'cosim'} {sc.name}"
        if args.local:
            bars = []

            def local_progress(n):  # the bar appears with the first progress, once everything is set up
                if not bars:
                    bars.append(tqdm(total=steps, desc=desc + " (local)", unit="step", disable=args.no_progress))
                bars[0].update(n)

            try:
                res = run_local(sc, kind, fmu=fmu, plant_mass=mass, steps=steps, progress=local_progress,
                                progress_every=20, mapping=mapping)
            finally:
                for bar in bars:
                    bar.close()
            extra = {"wall_s": None}
        else:
            plant = FMUScenarioPlant(sc, fmu, mapping=mapping)
            t0 = time.perf_counter()
            monitor = Monitor(sc, kind)
            client, sp = connect_or_start(sc.name, args.connect, name=args.service_name, filter_kind=kind,
                                          listen=args.listen, meanwhile=lambda: monitor.warm(steps + 1))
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
        if plant is not None:  # (run_local reports its own)
            extra["fmu_mapping"] = {**mapping.describe(), "state": plant.state_names, "inputs": plant.input_names}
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


def add_run_flags(p, out_default: str, steps_help: str) -> None:
    """The flags ``cosim`` and ``demo`` share."""
    p.add_argument("--out", default=out_default, help=f"output folder (default {out_default})")
    p.add_argument("--fmu", default=None,
                   help="plant FMU, FMI 2.0 or 3.0 co-simulation (default: the bundled CWH FMU, built if needed); "
                        "any FMU implementing the scenario's plant, its variables mapped with --fmu-map or "
                        "--fmu-state/--fmu-inputs/--fmu-param (without them: the CWH names, else the FMU's own "
                        "ModelStructure)")
    p.add_argument("--fmu-map", dest="fmu_map", default=None, metavar="FILE.toml",
                   help="a TOML file with an [fmu] table: state = [names in the scenario's state order], "
                        "inputs = [names], [fmu.parameters] NAME = VALUE")
    p.add_argument("--fmu-state", dest="fmu_state", default=None, metavar="NAMES",
                   help="the FMU variables that are an agent's state, in the scenario's order (comma-separated; "
                        "an FMI 3 array counts with its elements)")
    p.add_argument("--fmu-inputs", dest="fmu_inputs", default=None, metavar="NAMES",
                   help="the FMU variables that are an agent's controls (comma-separated)")
    p.add_argument("--fmu-param", dest="fmu_param", action="append", default=None, metavar="NAME=VALUE",
                   help="an FMU parameter (repeatable; VALUE a number or a JSON list for an array)")
    p.add_argument("--steps", type=int, default=None, help=steps_help)
    p.add_argument("--mass", type=float, default=None,
                   help="the bundled CWH FMU's mass m [kg] (default 12, the model's); not with a user mapping")
    flags.add_zenoh(p, listen_help="listen endpoint of the started service (default: a free tcp/127.0.0.1 port)",
                    connect_help="use a service already answering here (default: start one)")
    p.add_argument("--port", type=int, default=None, help="shorthand for --listen tcp/127.0.0.1:PORT")
    flags.add_service_name(p)
    p.add_argument("--no-progress", dest="no_progress", action="store_true", help="no progress bar or status lines")


def add_commands(subparsers) -> None:
    p = subparsers.add_parser(
        "cosim", help="co-simulation: FMU plant, decisions over the RTA service",
        description="The plant FMU is the truth model; primary and plant run here; every filter decision goes "
                    "through the Zenoh RTA service (started as a subprocess unless one answers at --connect).")
    flags.add_scenario(p, tag=FMU_TAG, default=DEFAULT_SCENARIO,
                       help_extra=" whose plant is the bundled CWH FMU, or a user FMU mapped onto its state and inputs")
    add_run_flags(p, "rta-cosim-out", "number of steps (default: the scenario's)")
    flags.add_filter_kind(p, help_extra="; the started service's --filter-kind")
    p.add_argument("--local", action="store_true",
                   help="filters in this process instead of the service (implicit kinds roll out on the FMU)")
    p.set_defaults(func=flags.command(options_from_args, main, usage_status=EXIT_ERROR))
