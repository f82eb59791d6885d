"""The scenario contract shared by the zoo, the simulator and the service.

A scenario is a linear time-invariant plant made of agents (each owning a
slice of the full state and ``control_dim`` controls), a primary controller,
and a recipe for each agent's safety filter. Every agent's filter is the same
filter object up to its parameter pytree (``agent_params``): the
constraints read "my own block" through those parameters, so one filter can
be ``vmap``-ped over agents.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

import rta_service as rta
from rta_service import registry


def axis_labels(prefix: str, dim: int) -> tuple[list[str], list[str]]:
    """Names and units of a ``[position, velocity]`` block: ``<prefix>x, …, <prefix>vx, …`` in m and m/s."""
    axes = "xyz"[:dim]
    return ([f"{prefix}{a}" for a in axes] + [f"{prefix}v{a}" for a in axes], ["m"] * dim + ["m/s"] * dim)


def sroot(z):
    """Signed square root ``sign(z)·sqrt(|z|)`` with a finite gradient at 0."""
    return jnp.sign(z) * jnp.sqrt(jnp.abs(z) + 1e-12)


def snorm(v, eps=1e-5):
    """Smoothed Euclidean norm ``sqrt(‖v‖² + eps)`` (differentiable at 0)."""
    return jnp.sqrt(jnp.sum(v * v) + eps)


@dataclass
class Scenario:
    """A closed-loop scenario (see the module docstring).

    ``primary_fn(xp, x, t) -> (N, m)`` is written once against an array
    module ``xp`` (numpy or jax.numpy), so the same law runs on the host
    (``primary``) and inside a jitted simulation (``primary_jax``).
    ``filter_factory(kind, params, **opts)`` builds the filter for one agent.
    """

    name: str
    agents: list[str]
    state_dim: int
    control_dim: int
    agent_slices: dict[str, slice]
    shared_slice: slice
    dt: float
    x0: np.ndarray
    A: np.ndarray  # full plant ẋ = A x + B u_flat (u_flat: the agents' controls in order)
    B: np.ndarray
    c: np.ndarray  # constant drift (e.g. θ̇_sun = −n); exact in the discretisation
    primary_fn: Callable
    filter_factory: Callable
    agent_params: list[Any]
    steps: int = 1000
    kinds: tuple[str, ...] | None = None  # None: every kind registered when the scenario is built
    options: dict = field(default_factory=dict)
    sampler: Callable | None = None  # sampler(rng, count) -> (count, n) candidate initial states
    # what each state entry and control is (the service's status ``layout``); None where not named
    state_names: list[str] | None = None
    state_units: list[str] | None = None
    control_names: list[str] | None = None
    control_units: list[str] | None = None
    _plant: Any = field(default=None, repr=False)

    def __post_init__(self):
        if self.kinds is None:
            self.kinds = registry.filter_kinds()
        for what, size in (("state_names", self.state_dim), ("state_units", self.state_dim),
                           ("control_names", self.control_dim), ("control_units", self.control_dim)):
            labels = getattr(self, what)
            if labels is not None and (len(labels) != size or not all(isinstance(v, str) for v in labels)):
                raise ValueError(f"scenario {self.name!r}: {what} must be {size} strings, got {labels!r}")
        # exact ZOH, cached per dt; the constant drift rides along as an input held at 1
        self._plant = rta.LinearSystem(self.A, np.column_stack([self.B, self.c]))
        self.Ad, self.Bd, self.cd = self._zoh(self.dt)
        self._filters: dict = {}  # constructed filters per (kind, options), shared by the agents

    # -- the contract the service uses --------------------------------------
    def make_filter(self, agent: str, kind: str = "explicit_asif", **opts):
        """A fresh ``rta`` filter for ``agent``; it takes the FULL state."""
        if kind not in self.kinds:
            raise ValueError(f"scenario {self.name!r} supports filter kinds {list(self.kinds)}, not {kind!r}")
        params = self.agent_params[self.agent_index(agent)]
        if not self._share_compiled(opts):
            return self.filter_factory(kind, params, **opts)
        # agents differ only by their parameters: one construction, compiled once, per-agent state
        key = (kind, tuple(sorted((k, _option_key(v)) for k, v in opts.items())))
        base = self._filters.get(key)
        if base is None:
            base = self._filters[key] = self.filter_factory(kind, params, **opts)
        return base.with_params(params)

    def make_team_filter(self, kind: str = "explicit_asif", **opts):
        """One :class:`rta.TeamFilter` for all agents (full state in, ``(N, m)`` commands in)."""
        if not self._share_compiled(opts):
            raise ValueError("a filter with an external propagator cannot serve a team; use make_filter per agent")
        base = self.make_filter(self.agents[0], kind, **opts)
        return rta.TeamFilter(base, self.agent_params, self.agents)

    @staticmethod
    def _share_compiled(opts) -> bool:
        prop = opts.get("propagator")
        return prop is None or getattr(prop, "is_jax", False)

    def agent_index(self, agent: str) -> int:
        try:
            return self.agents.index(agent)
        except ValueError:
            raise KeyError(f"unknown agent {agent!r}; agents: {self.agents}") from None

    def fail_safe(self, agent: str, x) -> np.ndarray:
        return np.zeros(self.control_dim)

    def initial_state(self) -> np.ndarray:
        return np.array(self.x0, dtype=np.float64)

    def primary(self, agent: str, x, t) -> np.ndarray:
        u = self.primary_fn(np, np.asarray(x, np.float64), float(t))
        return np.asarray(u[self.agent_index(agent)], dtype=np.float64)

    def primary_all(self, x, t) -> np.ndarray:
        """``(N, m)``: every agent's desired command (numpy)."""
        return np.asarray(self.primary_fn(np, np.asarray(x, np.float64), float(t)), np.float64)

    def plant_step(self, x_full, u_all: dict, dt: float | None = None) -> np.ndarray:
        """Exact zero-order-hold step of the full plant (numpy)."""
        Ad, Bd, cd = self._zoh(dt)
        u = np.concatenate([np.asarray(u_all[a], np.float64).reshape(self.control_dim) for a in self.agents])
        return Ad @ np.asarray(x_full, np.float64) + Bd @ u + cd

    # -- JAX forms for the simulator -------------------------------------
    def primary_jax(self, x, t):
        return self.primary_fn(jnp, x, t)

    def plant_step_jax(self, x, U, dt: float | None = None):
        """``U`` is ``(N, m)``."""
        Ad, Bd, cd = self._zoh(dt)
        return jnp.asarray(Ad) @ x + jnp.asarray(Bd) @ U.reshape(-1) + jnp.asarray(cd)

    def stacked_params(self):
        """The agents' parameter pytrees stacked along a leading axis (for ``vmap``)."""
        return jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(v) for v in a]), *self.agent_params)

    def _zoh(self, dt):
        Ad, Bc = self._plant.discretize(self.dt if dt is None else float(dt))
        return Ad, Bc[:, :-1], Bc[:, -1]


class _Identity:
    """A cache key for an unhashable option: its identity, holding the object itself, so the
    key cannot match a later object that reuses the id of a freed one."""

    __slots__ = ("obj",)

    def __init__(self, obj):
        self.obj = obj

    def __hash__(self):
        return id(self.obj)

    def __eq__(self, other):
        return isinstance(other, _Identity) and other.obj is self.obj


def _option_key(v):
    """Hashable options key by value (equal options share a filter); others by identity, held."""
    try:
        hash(v)
    except TypeError:
        return _Identity(v)
    return (type(v), v)


def standard_factory(system, explicit, implicit, backup, backup_window: int):
    """Every registered filter kind over one system (:mod:`rta_service.registry`): explicit kinds use the
    control-invariant constraints ``explicit``, implicit ones the allowable-set constraints ``implicit``."""
    recipe = registry.FilterRecipe(system, tuple(explicit), tuple(implicit), backup, backup_window)

    def make(kind, params, **opts):
        return registry.build_filter(kind, recipe, **opts)

    return make
