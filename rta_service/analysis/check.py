"""``rta.check``: search a box of states for places where a filter's constraints are not control invariant.

    report = rta.check(filt, low=[...], high=[...], samples=4096)
    report.valid, report.verdict, report.counterexamples, report.coverage, report.exit_status

What is searched, per filter kind, is in :mod:`rta_service.analysis.targets`; how, in
:mod:`rta_service.analysis.search`. A check is a search, not a proof: ``valid`` means no counterexample was
found in the states visited, and the coverage says which those were. It fails closed: a target whose
boundary no visited state reached is *not* shown valid (verdict ``inconclusive``), and a member state with a
non-finite margin is a counterexample.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field

import numpy as np

import rta_service._x64  # noqa: F401
from rta_service.analysis.search import run_search
from rta_service.analysis.targets import targets_for

EXIT_VALID, EXIT_INVALID, EXIT_ERROR = 0, 1, 2


@dataclass
class Counterexample:
    """A state where target ``constraint``'s margin is negative (``margin``: ``max_u`` of its row, or the least
    value after the backup horizon); ``value``: the target's boundary value there; ``found_by``: which stage."""

    constraint: str
    margin: float
    value: float
    state: list
    found_by: str


@dataclass
class CheckReport:
    valid: bool
    verdict: str
    kind: str
    counterexamples: list[Counterexample]
    coverage: dict
    targets: dict
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def exit_status(self) -> int:
        """For CI: 0 valid, 1 a counterexample or a target not covered (see :data:`EXIT_ERROR` for errors)."""
        return EXIT_VALID if self.valid else EXIT_INVALID

    def to_dict(self) -> dict:
        return {**asdict(self), "exit_status": self.exit_status}

    def to_json(self, **kw) -> str:
        return json.dumps(self.to_dict(), **kw)


def _box(low, high, n: int):
    low = np.asarray(low, np.float64).reshape(-1)
    high = np.asarray(high, np.float64).reshape(-1)
    for name, v in (("low", low), ("high", high)):
        if v.shape != (n,):
            raise ValueError(f"{name} has {v.shape[0]} entries but the filter's state has {n}: give one bound per state entry")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be finite (the search samples the box uniformly): got {v.tolist()}")
    if np.any(low > high):
        i = int(np.flatnonzero(low > high)[0])
        raise ValueError(f"low[{i}] = {low[i]} exceeds high[{i}] = {high[i]}: swap them")
    return low, high


def _positive_int(name, v, minimum=0):
    if isinstance(v, bool) or int(v) != v or int(v) < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {v!r}")
    return int(v)


def check(filt, low, high, samples: int = 4096, *, only=None, domain=None, shared=(), team=None,
          band: float = 0.05, p=None, dt=None,
          seed: int = 0, boundary_starts: int = 256, ascent_starts: int = 16, ascent_steps: int = 40,
          lr: float = 0.02, extend: int = 3, tol: float = 1e-9, max_counterexamples: int = 5,
          batch: int = 512) -> CheckReport:
    """Search the box ``low ≤ x ≤ high`` for states where ``filt``'s constraints are not control invariant.

    Args:
        filt: an ``ExplicitASIF``, ``ExplicitSimplex``, ``ImplicitASIF`` or ``ImplicitSimplex``.
        low, high: the box of the filter's input states searched (``(n,)`` each; equal entries fix a coordinate).
        samples: states drawn uniformly in the box.
        only: names of the constraints (rows, ``"backup_set"``) to search (default all); the others still
            define which states the filter must handle.
        domain: optional ``domain(x) -> scalar or (k,)``, ``≥ 0`` on the states the filter is meant for (e.g.
            ``r_max − ‖p‖``, when the constraints were derived for ``‖p‖ ≤ r_max``).
        shared, team: names of constraints whose row is one agent's share of a joint condition (e.g. the
            inspection's deputy pairs), checked as ``max ḣ + α(h)`` under ``team``'s controls (a
            ``ControlAffineSystem`` over the filter's input state with every agent's controls).
        band: the near-boundary band: a target is covered by member states with ``0 ≤ value ≤ band``.
        p: the filter's parameters (default its own); dt: the control period (implicit filters without
            ``backup_dt``); extend: implicit filters: backup horizons rolled beyond the filter's.
        boundary_starts, ascent_starts, ascent_steps, lr: the projection and descent stages' sizes.
        tol: relative rounding tolerance of a margin; seed: the sampling seed.
    """
    t0 = time.perf_counter()
    samples = _positive_int("samples", samples, 1)
    boundary_starts = _positive_int("boundary_starts", boundary_starts)
    ascent_starts = _positive_int("ascent_starts", ascent_starts)
    ascent_steps = _positive_int("ascent_steps", ascent_steps)
    if not (np.isfinite(band) and band > 0):
        raise ValueError(f"band must be a positive number, got {band!r}")
    targets = targets_for(filt, p, dt=dt, domain=domain, extend=extend, shared=shared, team=team, only=only)
    low, high = _box(low, high, filt.system.n)
    ev = run_search(targets, low, high, samples=samples, band=band, seed=seed,
                    boundary_starts=boundary_starts, ascent_starts=ascent_starts, ascent_steps=ascent_steps,
                    lr=lr, batch=min(batch, samples))
    bad, member, in_band = ev.violating(tol), ev.member(), ev.in_band(band)
    counterexamples, per_target = [], {}
    for k, name in enumerate(targets.names):
        rows = np.flatnonzero(bad[:, k])
        rows = rows[np.argsort(np.where(np.isfinite(ev.margin[rows, k]), ev.margin[rows, k], -np.inf), kind="stable")]
        for i in rows[:max_counterexamples]:
            counterexamples.append(Counterexample(name, float(ev.margin[i, k]), float(ev.boundary[i, k]),
                                                  ev.x[i].tolist(), str(ev.found_by[i])))
        has_boundary = bool(np.any(np.isfinite(ev.boundary[:, k])))
        covered = int(in_band[:, k].sum()) if has_boundary else int(member.sum())
        ok = member & np.isfinite(ev.margin[:, k])
        least = int(np.argmin(np.where(ok, ev.margin[:, k], np.inf))) if ok.any() else None
        per_target[name] = {
            "counterexamples": int(bad[:, k].sum()),
            "near_boundary_states": covered,
            "least_margin": None if least is None else float(ev.margin[least, k]),
            "least_margin_state": None if least is None else ev.x[least].tolist(),
        }
    uncovered = [n for n, t in per_target.items() if t["near_boundary_states"] == 0]
    failing = sorted({c.constraint for c in counterexamples})
    if failing:
        verdict = (f"NOT VALID: {len(failing)} of {len(targets.names)} constraints are not control invariant under "
                   f"the control bounds somewhere in the region ({', '.join(failing)})")
    elif uncovered:
        verdict = (f"INCONCLUSIVE: no counterexample, but no visited state reached the boundary band of "
                   f"{', '.join(uncovered)}: enlarge the region, the samples or the band")
    else:
        verdict = (f"VALID: no counterexample among {len(ev.x)} visited states; every one of the "
                   f"{len(targets.names)} constraints' boundary band was reached")
    stages = {s: int(np.sum(ev.found_by == s)) for s in ("sampling", "projection", "descent")}
    coverage = {
        "samples": samples, "visited": int(len(ev.x)), "by_stage": stages, "member_states": int(member.sum()),
        "region": {"low": low.tolist(), "high": high.tolist(), "domain": domain is not None,
                   "members": list(targets.member_names)},
        "band": band, "seed": seed, "ascent": {"starts": ascent_starts, "steps": ascent_steps},
        "uncovered": uncovered,
    }
    return CheckReport(valid=not failing and not uncovered, verdict=verdict, kind=targets.kind,
                       counterexamples=counterexamples, coverage=coverage, targets=per_target,
                       notes=list(targets.notes), seconds=time.perf_counter() - t0)
