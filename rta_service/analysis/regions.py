"""The region ``rta-service check <scenario>`` searches by default: a box of the full state, and a domain.

The inspection's constraints are derived for ``‖p‖ ≤ r_max`` (``a_max`` budgets the CWH drift there), so its
domain is that ball for every deputy; its box spans the positions of that ball, velocities a little past the
2 m/s limit (so the limit's boundary is inside) and a whole turn of θ_sun. Any other scenario: the box spanned
by 4096 states of its own sampler (its initial-state distribution), and no domain. In a scenario of several
agents, the constraints whose row is one agent's share of a joint condition (:func:`shared_constraints`) are
checked under the team's controls (:func:`team_model`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import jax.numpy as jnp
import numpy as np


@dataclass(frozen=True)
class Region:
    low: np.ndarray
    high: np.ndarray
    domain: Callable | None
    description: str
    shared: tuple = ()  # constraints whose row is one agent's share (checked under the team's controls)
    team: object = None  # the team model: the scenario's plant with every agent's controls


def team_model(sc, filt):
    """The scenario's full plant ``ẋ = A x + B U + c`` with every agent's controls, each within ``filt``'s bounds."""
    import rta_service as rta

    A, B, c = (jnp.asarray(v) for v in (sc.A, sc.B, sc.c))
    N = len(sc.agents)
    return rta.ControlAffineSystem(lambda x, p: A @ x + c, lambda x, p: B, n=sc.state_dim,
                                   u_min=np.tile(filt.system.control_lower, N), u_max=np.tile(filt.system.control_upper, N))


def inspection_region(sc, filt) -> Region:
    from rta_service.zoo import cwh

    N = len(sc.agents)
    block_lo = np.array([-cwh.R_MAX] * 3 + [-1.25 * cwh.V_MAX] * 3)
    low = np.concatenate([np.tile(block_lo, N), [0.0]])
    high = np.concatenate([np.tile(-block_lo, N), [2 * np.pi]])

    def within_r_max(x):
        P = x[: 6 * N].reshape(N, 6)[:, :3]
        return cwh.R_MAX - jnp.sqrt(jnp.sum(P * P, axis=1))

    # Wang, Ames & Egerstedt's shared responsibility: each deputy's row is its half of the pair's ḣ + α(h) ≥ 0
    shared = shared_constraints(sc, filt)
    return Region(low, high, within_r_max,
                  f"every deputy: |p_k| ≤ {cwh.R_MAX:g} m with ‖p‖ ≤ r_max (the domain a_max is derived for), "
                  f"|v_k| ≤ {1.25 * cwh.V_MAX:g} m/s; θ_sun in [0, 2π]", shared, team_model(sc, filt))


def shared_constraints(sc, filt, probes: int = 8, seed: int = 0) -> tuple:
    """The constraints of ``filt`` (agent 0's) that are a share of a joint condition: those with their own
    ``row`` whose ``h`` depends on another agent's block (found from ``∇h`` at sampler states). In this
    code base such a row is one agent's part of the pair's ``ḣ + α(h) ≥ 0`` (shared responsibility); an
    autodiff row treats the other agents as drifting and is checked as it is."""
    import jax

    if len(sc.agents) < 2 or sc.sampler is None:
        return ()
    X = jnp.asarray(sc.sampler(np.random.default_rng(seed), probes), jnp.float64)
    own = sc.agent_slices[sc.agents[0]]
    others = np.zeros(sc.state_dim, bool)
    for a in sc.agents[1:]:
        others[sc.agent_slices[a]] = True
    others[own] = False
    p = filt.params
    shared = []
    for c in filt.constraints:
        if c.row is None:
            continue
        G = np.asarray(jax.vmap(jax.grad(lambda x, c=c: c.value(filt._to_rta(x, p), p)))(X))
        if np.any(np.abs(np.where(np.isfinite(G), G, 0.0))[:, others] > 0):
            shared.append(c.name)
    return tuple(shared)


def sampler_region(sc, filt=None, count: int = 4096, seed: int = 0) -> Region:
    if sc.sampler is None:
        raise ValueError(f"scenario {sc.name!r} has no sampler to take a region from: give --low and --high")
    X = np.asarray(sc.sampler(np.random.default_rng(seed), count), np.float64)
    shared = shared_constraints(sc, filt) if filt is not None else ()
    return Region(X.min(axis=0), X.max(axis=0), None, f"the box spanned by {count} states of the scenario's sampler",
                  shared, team_model(sc, filt) if shared else None)


def scenario_region(sc, filt) -> Region:
    """The default region of ``sc`` for its agent filter ``filt``."""
    return inspection_region(sc, filt) if sc.name == "inspection" else sampler_region(sc, filt)
