"""``rta-service check <scenario | module:function>``: argparse builds :class:`CheckOptions`; :func:`main` runs it.

Exit status for CI: 0 valid, 1 a counterexample (or a constraint whose boundary the search never reached),
2 an error (bad arguments, a filter that cannot be checked, anything that raised).
"""

from __future__ import annotations

import importlib
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rta_service import flags
from rta_service.analysis.check import EXIT_ERROR


@dataclass
class CheckOptions:
    """What ``check`` runs, apart from argparse."""

    target: str  # a registered scenario, or module:function
    filter_kind: str = flags.DEFAULT_FILTER_KIND
    agent: str | None = None
    scenario_options: dict = field(default_factory=dict)
    low: list | None = None
    high: list | None = None
    only: list | None = None
    samples: int = 4096
    seed: int = 0
    band: float = 0.05
    ascent_steps: int = 100
    out: Path | None = None
    slice_axes: tuple = (0, 1)
    zoom: float = 1.0


def _floats(flag: str, text: str | None):
    if text is None:
        return None
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"{flag} must be comma-separated numbers, got {text!r}") from None


def options_from_args(args) -> CheckOptions:
    from rta_service import registry
    from rta_service.sim.cli import SCENARIO_FLAGS, scenario_options

    given = {k: getattr(args, k) for k in SCENARIO_FLAGS}
    if ":" in args.target:
        if any(v is not None for v in given.values()):
            raise ValueError("scenario options apply to a registered scenario, not to a module:function")
        sc_opts = {}
    else:
        if args.target not in registry.scenario_names():
            raise ValueError(f"{args.target!r} is neither a registered scenario ({', '.join(registry.scenario_names())}) "
                             "nor module:function")
        sc_opts = scenario_options(args.target, given)
    axes = tuple(int(v) for v in args.slice.split(",")) if args.slice else (0, 1)
    if len(axes) != 2 or axes[0] == axes[1]:
        raise ValueError(f"--slice takes two different state indices, e.g. 0,1; got {args.slice!r}")
    if not args.zoom >= 1.0:
        raise ValueError(f"--zoom must be >= 1 (1: the whole box), got {args.zoom}")
    for name in ("samples", "ascent_steps"):
        if getattr(args, name) < (1 if name == "samples" else 0):
            raise ValueError(f"--{name.replace('_', '-')} must be {'>= 1' if name == 'samples' else '>= 0'}")
    return CheckOptions(target=args.target, filter_kind=args.filter_kind, agent=args.agent, scenario_options=sc_opts,
                        low=_floats("--low", args.low), high=_floats("--high", args.high), only=args.only,
                        samples=args.samples, seed=args.seed, band=args.band, ascent_steps=args.ascent_steps,
                        out=Path(args.out) if args.out else None, slice_axes=axes, zoom=args.zoom)


def add_commands(sub) -> None:
    from rta_service.sim.cli import add_scenario_option_flags

    p = sub.add_parser("check", help="search for states where a filter's constraints are not control invariant "
                                     "under the control bounds (exit 0 valid, 1 counterexample, 2 error)")
    p.add_argument("target", metavar="SCENARIO|MODULE:FUNCTION",
                   help="a registered scenario, or module:function returning a filter, a Scenario, or a dict "
                        "{filter, low, high[, domain, shared, team, dt]}")
    flags.add_filter_kind(p, registered_only=False)
    p.add_argument("--agent", default=None, help="the scenario agent whose filter is checked (default: the first)")
    add_scenario_option_flags(p)
    p.add_argument("--low", default=None, help="the box searched, lower corner, comma-separated (default: the scenario's region)")
    p.add_argument("--high", default=None, help="the box searched, upper corner")
    p.add_argument("--only", action="append", metavar="CONSTRAINT", help="search only this constraint (repeatable)")
    p.add_argument("--samples", type=int, default=4096, help="states sampled uniformly in the box (default 4096)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--band", type=float, default=0.05, help="near-boundary band 0 ≤ h ≤ band (default 0.05)")
    p.add_argument("--ascent-steps", dest="ascent_steps", type=int, default=100,
                   help="descent steps on the margin from the worst states (default 100)")
    p.add_argument("--out", default=None, help="directory for check.json and figures/violation_slice.png")
    p.add_argument("--slice", default=None, metavar="I,J", help="the figure's two state coordinates (default 0,1)")
    p.add_argument("--zoom", type=float, default=1.0,
                   help="the figure spans 1/ZOOM of the box around the worst state (default 1: the whole box)")
    p.set_defaults(func=flags.command(options_from_args, main))


def _resolve(opts: CheckOptions):
    """``(filter, check keyword arguments, state labels)`` for the options."""
    from rta_service.analysis.regions import scenario_region
    from rta_service.filters.base import RTAFilter
    from rta_service.zoo import get_scenario
    from rta_service.zoo.scenario import Scenario

    if ":" in opts.target:
        module, _, attr = opts.target.partition(":")
        obj = getattr(importlib.import_module(module), attr)()
    else:
        obj = get_scenario(opts.target, **opts.scenario_options)
    kw, labels = {}, None
    if isinstance(obj, Scenario):
        filt = obj.make_filter(opts.agent or obj.agents[0], opts.filter_kind)
        region = scenario_region(obj, filt)
        kw = {"low": region.low, "high": region.high, "domain": region.domain, "shared": region.shared,
              "team": region.team, "dt": obj.dt}
        labels = obj.state_names
    elif isinstance(obj, RTAFilter):
        filt = obj
    elif isinstance(obj, dict) and isinstance(obj.get("filter"), RTAFilter):
        filt = obj["filter"]
        kw = {k: obj[k] for k in ("low", "high", "domain", "shared", "team", "dt") if k in obj}
    else:
        raise TypeError(f"{opts.target} returned {type(obj).__name__}; expected a filter, a Scenario or a dict "
                        "with 'filter' (and 'low', 'high')")
    if opts.low is not None:
        kw["low"] = opts.low
    if opts.high is not None:
        kw["high"] = opts.high
    if "low" not in kw or "high" not in kw:
        raise ValueError("the region is not known: give --low and --high (one number per state entry)")
    if opts.only:
        kw["only"] = tuple(opts.only)
    return filt, kw, labels


def main(opts: CheckOptions) -> int:
    from rta_service.analysis.check import check

    try:
        filt, kw, labels = _resolve(opts)
        report = check(filt, samples=opts.samples, seed=opts.seed, band=opts.band, ascent_steps=opts.ascent_steps, **kw)
        figure = None
        if opts.out is not None:
            from rta_service.analysis.figure import write_slice_figure

            opts.out.mkdir(parents=True, exist_ok=True)
            (opts.out / "check.json").write_text(report.to_json(indent=2))
            figure = write_slice_figure(opts.out / "figures" / "violation_slice.png", filt, report,
                                        axes=opts.slice_axes, labels=labels, zoom=opts.zoom,
                                        check_kwargs={k: v for k, v in kw.items() if k not in ("low", "high")})
    except Exception as exc:  # noqa: BLE001 - any failure is an error status, never a pass
        print(f"rta-service check: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_ERROR
    print(report.verdict)
    worst = {}
    for c in report.counterexamples:
        worst.setdefault(c.constraint, c)
    summary = {"valid": report.valid, "exit_status": report.exit_status, "kind": report.kind,
               "visited": report.coverage["visited"], "member_states": report.coverage["member_states"],
               "counterexamples": {n: {"margin": c.margin, "state": np.round(c.state, 6).tolist()} for n, c in worst.items()},
               "seconds": round(report.seconds, 1)}
    if figure is not None:
        summary["figure"] = str(figure)
    print(json.dumps(summary))
    return report.exit_status
