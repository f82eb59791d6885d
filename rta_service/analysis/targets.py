"""What the validity check searches: per target (a constraint, a direct row, the backup set), a margin that must
not be negative at any state the filter has to handle.

A :class:`Targets` is three pure JAX functions of the filter's input state ``x``:

* ``margins(x) -> (margin (K,), scale (K,))``: ``margin < 0`` is a counterexample; ``scale`` sizes the
  rounding tolerance (``margin < −tol·(1 + scale)``);
* ``boundary(x) -> (K,)``: the value whose zero level is target k's boundary (``h`` / ``ψ_{r−1}``, or the
  backup trajectory's least value of the constraint); NaN: the target has no boundary (a direct row);
* ``members(x) -> (M,)``: all ``≥ 0`` exactly where ``x`` is a state the filter must handle (every constraint's
  ``h`` and HOCBF ``ψ_k``, resp. every constraint along the backup horizon; the user's ``domain``).

Explicit filters (``ExplicitASIF``, ``ExplicitSimplex``): the margin of a constraint is the row the filter
enforces, ``a·u ≥ b`` (``a = L_g ψ``, ``b = −(L_f ψ + α(ψ))``, or the constraint's own ``row``), maximised
over the box of control bounds in closed form: ``Σ_j max(a_j·lo_j, a_j·hi_j) − b``. Where it is negative no
admissible control keeps ``ḣ + α(h) ≥ 0``: the constraint is not control invariant there.

Implicit filters (``ImplicitASIF``, ``ImplicitSimplex``): the backup is rolled ``(1 + extend)·H`` steps from
``x``; a state whose first ``H`` steps are safe (and end in the backup set, where there is one) is one the
filter accepts, so the margin of a constraint is its least value on the steps after the horizon, and the
backup set's, its least value from step ``H`` on: negative means the backup leaves the safe set (or the
backup set) after the horizon the filter looked at.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

import rta_service._x64  # noqa: F401
from rta_service.constraints import _next_psi
from rta_service.filters.asif import ExplicitASIF
from rta_service.filters.implicit import ImplicitASIF, ImplicitSimplex
from rta_service.filters.simplex import ExplicitSimplex

CHECKABLE = (ExplicitASIF, ExplicitSimplex, ImplicitASIF, ImplicitSimplex)


@dataclass(frozen=True)
class Targets:
    """The check's view of one filter (see the module docstring)."""

    names: tuple[str, ...]
    margins: Callable
    boundary: Callable
    members: Callable
    member_names: tuple[str, ...]
    kind: str  # "explicit" or "implicit"
    notes: tuple[str, ...] = ()


def box_maximum(a, lo, hi):
    """``max over lo ≤ u ≤ hi of a·u`` in closed form (``+inf`` along an unbounded direction, 0 where ``a_j = 0``)."""
    best = jnp.where(a > 0, a * hi, a * lo)
    return jnp.sum(jnp.where(a == 0, 0.0, best))


def _psi_chain(c, system, p):
    """``[ψ0, …, ψ_{r−1}]`` of constraint ``c`` (the HOCBF chain the filter builds)."""
    chain = [lambda x: c.value(x, p)]
    for k in range(c.relative_degree - 1):
        chain.append(_next_psi(chain[-1], c._chain[k], system, p))
    return chain


def _domain_values(domain, x):
    if domain is None:
        return jnp.zeros(0)
    return jnp.reshape(jnp.asarray(domain(x), jnp.float64), (-1,))


def _shared_margin(c, team, x, z, p):
    """``max over the team's control box of ḣ + α(h)``: the joint condition a shared constraint's rows sum to.

    ``h`` is read through the filter's ``rta_state`` (``z`` from ``x``), its gradient taken in the input state
    ``x``, where the team model ``ẋ = f(x) + g(x)·U`` (every agent's controls) lives.
    """
    h, grad = jax.value_and_grad(lambda y: c.value(z(y), p))(x)
    a = grad @ team.g(x, team.params)
    lo, hi = jnp.asarray(team.control_lower), jnp.asarray(team.control_upper)
    b = -(grad @ team.f(x, team.params) + c.strengthen(h))
    return box_maximum(a, lo, hi) - b, jnp.abs(b) + jnp.sum(jnp.abs(jnp.where(a > 0, a * hi, a * lo)))


def explicit_targets(filt, p, domain=None, shared=(), team=None, only=None) -> Targets:
    system = filt.system
    lo, hi = jnp.asarray(system.control_lower), jnp.asarray(system.control_upper)
    shared = tuple(shared)
    if shared and team is None:
        raise ValueError("shared constraints are checked under the team's controls: pass team= (a ControlAffineSystem "
                         "over the filter's input state with every agent's controls)")
    unknown = sorted(set(shared) - {c.name for c in filt.constraints})
    if unknown:
        raise ValueError(f"shared names {unknown} are not constraints of the filter; its constraints: "
                         f"{list(filt.constraint_names)}")
    if team is not None and team.n != system.n:
        raise ValueError(f"the team model has {team.n} states but the filter's input state has {system.n}")
    enabled = np.asarray(filt.init().enabled)
    every = [c for c, on in zip(filt.constraints, enabled) if on]  # all of them define the member states
    rows = tuple(getattr(filt, "rows", ()))
    cons = [c for c in every if only is None or c.name in only]  # the ones searched
    rows = tuple(r for r in rows if only is None or r.name in only)
    names = tuple(c.name for c in cons) + tuple(r.name for r in rows)
    member_names = tuple(
        c.name if k == 0 else f"{c.name}.psi{k}" for c in every for k in range(c.relative_degree)
    )
    notes = tuple(f"constraint {c.name!r} is disabled at init: not checked" for c, on in zip(filt.constraints, enabled)
                  if not on) + tuple(f"constraint {n!r} is shared: checked as the team's joint condition ḣ + α(h) ≥ 0 "
                                     f"under every agent's control bounds (the sum of the agents' rows)" for n in shared)

    def rta(x):
        return filt._to_rta(x, p)

    def margins(x):
        z = rta(x)
        fx, gx = system.f(z, p), system.g(z, p)
        out, scale = [], []
        for c in cons:
            if c.name in shared:
                m, sc = _shared_margin(c, team, x, rta, p)
                out.append(m)
                scale.append(sc)
                continue
            a, b, _, _ = c.row_and_values(system, z, p, fx, gx)
            best = box_maximum(a, lo, hi)
            out.append(best - b)
            scale.append(jnp.abs(b) + jnp.sum(jnp.abs(jnp.where(a == 0, 0.0, a * jnp.where(a > 0, hi, lo)))))
        for r in rows:
            a, b = r.row(z, p)
            best = box_maximum(a, lo, hi)
            out.append(best - b)
            scale.append(jnp.abs(b) + jnp.abs(best))
        return jnp.stack(out), jnp.stack(scale)

    def boundary(x):
        z = rta(x)
        vals = [_psi_chain(c, system, p)[-1](z) for c in cons] + [jnp.float64(jnp.nan)] * len(rows)
        return jnp.stack(vals)

    def members(x):
        z = rta(x)
        vals = [psi(z) for c in every for psi in _psi_chain(c, system, p)]
        return jnp.concatenate([jnp.stack(vals) if vals else jnp.zeros(0), _domain_values(domain, x)])

    dom = ("domain",) if domain is not None else ()
    return Targets(names, margins, boundary, members, member_names + dom, "explicit", notes)


def implicit_targets(filt, p, dt, domain=None, extend: int = 3, only=None) -> Targets:
    if filt.backup_dt is None and dt is None:
        raise ValueError("checking an implicit filter without backup_dt needs the control period: pass dt=")
    bdt = filt.backup_dt if filt.backup_dt is not None else float(dt)
    H = filt.backup_window
    total = H * (1 + int(extend))
    model, backup, c0 = filt.model, filt.backup, filt.init().c
    cons = list(filt.constraints)  # every one: the member states are those safe for all of them
    bs = filt.backup_set
    names = tuple(c.name for c in cons) + (("backup_set",) if bs is not None else ())
    pick = np.array([only is None or n in only for n in names])
    member_names = tuple(f"{c.name}@horizon" for c in cons) + (("backup_set@H",) if bs is not None else ())
    notes = []
    if not getattr(filt.propagator, "is_jax", False):
        notes.append("the filter's propagator is external: the backup trajectories are the JAX model's")

    def values(x):
        z = filt._to_rta(x, p)
        xs = model.rollout(z, backup, c0, total, bdt, p).xs  # (total+1, n)
        vals = jnp.stack([jax.vmap(lambda s, c=c: c.value(s, p))(xs) for c in cons])  # (nc, total+1)
        bvals = jax.vmap(lambda s: bs.value(s, p))(xs) if bs is not None else None
        return vals, bvals

    def margins(x):
        vals, bvals = values(x)
        out = [jnp.min(vals[:, H + 1:], axis=1)]
        scale = [jnp.max(jnp.abs(vals), axis=1)]
        if bs is not None:
            out.append(jnp.min(bvals[H:])[None])
            scale.append(jnp.max(jnp.abs(bvals))[None])
        return jnp.concatenate(out)[pick], jnp.concatenate(scale)[pick]

    def horizon(x):
        vals, bvals = values(x)
        out = [jnp.min(vals[:, : H + 1], axis=1)]
        if bs is not None:
            out.append(bvals[H][None])
        return jnp.concatenate(out)

    def boundary(x):
        return horizon(x)[pick]

    def members(x):
        return jnp.concatenate([horizon(x), _domain_values(domain, x)])

    dom = ("domain",) if domain is not None else ()
    return Targets(tuple(n for n, k in zip(names, pick) if k), margins, boundary, members, member_names + dom,
                   "implicit", tuple(notes))


def targets_for(filt, p=None, *, dt=None, domain=None, extend: int = 3, shared=(), team=None,
                only=None) -> Targets:
    """The targets of ``filt`` (an explicit or implicit ASIF / Simplex); a clear ``TypeError`` for anything else."""
    if not isinstance(filt, CHECKABLE):
        raise TypeError(
            f"rta.check checks ExplicitASIF, ExplicitSimplex, ImplicitASIF and ImplicitSimplex filters, not "
            f"{type(filt).__name__}; check a Cascade's or TeamFilter's member filters one by one"
        )
    p = filt.params if p is None else p
    if only is not None:
        known = set(filt.constraint_names) | {r.name for r in getattr(filt, "rows", ())} | {"backup_set"}
        unknown = sorted(set(only) - known)
        if unknown or not only:
            raise ValueError(f"only= names {unknown or '(none)'} that the filter does not have; its constraints: "
                             f"{list(filt.constraint_names)}")
    if isinstance(filt, (ImplicitASIF, ImplicitSimplex)):
        if shared:
            raise ValueError("shared constraints are an explicit filter's rows; an implicit filter has none")
        return implicit_targets(filt, p, dt, domain, extend, only)
    return explicit_targets(filt, p, domain, shared, team, only)
