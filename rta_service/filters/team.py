"""``TeamFilter``: one ``filter`` call decides for every agent of a team.

Agents that share one filter construction and differ only by their
parameters (which block of the shared state is theirs, their own limits) can
be decided together: the functional ``step`` is vmapped over the agents, so
one program call replaces N. This is the object form for a simulator or a
ground station that holds the whole team's state and commands each period.
Each agent keeps its own filter state (latches, backup-controller state),
and each gets its own :class:`FilterResult`, the same as N separate
``rta.filter`` calls would give.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import jax
import numpy as np

import rta_service._x64  # noqa: F401
from rta_service.filters.base import RTAFilter
from rta_service.filters.object_form import Programs, any_nonfinite, checked_dt, raise_if_nonfinite, with_fallback
from rta_service.filters.records import FilterResult, InvalidInputError


class TeamFilter:
    """Several agents' filters, decided in one call.

    Args:
        filt: the filter every agent uses (its construction: system,
            constraints, options). Its own state and default parameters are
            not used.
        params: one parameter pytree per agent (all with the same structure).
        names: the agents' names (default ``agent0``, ``agent1``, ...).

    ``filter(x, u_des, dt)`` takes the shared state ``x`` (what ``filt``
    takes) and ``u_des`` of shape ``(N, m)``, and returns a list of N
    :class:`FilterResult`. A filter with an external simulator cannot be
    shared by several agents; build one per agent.
    """

    def __init__(self, filt: RTAFilter, params: Sequence[Any], names: Sequence[str] | None = None):
        if filt.runs_host_simulator:
            raise ValueError("a filter with an external propagator holds a simulator; it cannot serve a team")
        params = list(params)
        if not params:
            raise ValueError("a team needs at least one agent's parameters")
        self.filt = filt
        self.size = len(params)
        self.names = tuple(names) if names is not None else tuple(f"agent{i}" for i in range(self.size))
        if len(self.names) != self.size:
            raise ValueError(f"{len(self.names)} names for {self.size} agents' parameters")
        try:
            stacked = jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(v) for v in a]), *params)
        except ValueError as exc:
            raise ValueError(f"the agents' parameters must share one structure and shapes: {exc}") from exc
        self.params = jax.device_put(stacked)
        self._programs = Programs(self._make_step_program, self._make_fallback_program)
        self.reset()

    # -- state -------------------------------------------------------------
    def reset(self) -> None:
        """Every agent's filter state back to ``init()``."""
        one = np.asarray(self.filt._flattener.flatten(self.filt.init()))
        self._flat = np.tile(one, (self.size, 1))

    @property
    def states(self) -> list:
        """Each agent's functional filter state (numpy leaves)."""
        return [self.filt._flattener.unflatten(row, xp=np) for row in self._flat]

    # -- programs: the filter's, vmapped over the agents ------------------------
    def _make_step_program(self, exact: bool, dt_range: list):
        batched = jax.vmap(self.filt._flat_step_fn(exact, dt_range), in_axes=(0, None, 0, None, 0))
        split, N = self.filt._packing.split_team_inputs, self.size
        return jax.jit(lambda inputs, P: batched(*split(inputs, N), P))

    def _make_fallback_program(self):
        batched = jax.vmap(self.filt._flat_fallback_fn(), in_axes=(0, None, 0, 0))
        split, N = self.filt._packing.split_team_inputs, self.size
        return jax.jit(lambda inputs, P: batched(*split(inputs, N)[:3], P))

    @property
    def _compiled(self) -> dict:
        return self._programs.compiled

    # -- the call ----------------------------------------------------------
    def filter(self, x, u_des, dt: float) -> list[FilterResult]:
        """Safe actions for every agent: a list of N :class:`FilterResult`, in ``names`` order.

        Raises:
            InvalidInputError: ``x`` not the filter's state shape, ``u_des``
                not ``(N, m)``, NaN/inf in either, or a bad ``dt``.
        """
        return self.filt._packing.results(self.decide(x, u_des, dt))

    def decide(self, x, u_des, dt: float) -> np.ndarray:
        """``filter``'s decisions as the packed output, one row per agent (``PackedLayout`` says
        where each field lies; :meth:`PackedLayout.rows` decodes them all at once): for a caller
        that builds its own records from the batch. Every agent's filter state is advanced: afterwards
        ``_flat`` is a fresh ``(N, k)`` array of the next states, which later calls replace and never
        write into (so a caller may hand its rows on as views).

        Raises:
            InvalidInputError: as :meth:`filter`.
        """
        f, layout = self.filt, self.filt._packing
        N, m = self.size, f.system.m
        xv = f._as_state_vector(x, check_finite=False)
        try:
            U = np.asarray(u_des, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"u_des must be numeric, shape ({N}, {m}): {exc}") from exc
        if U.shape != (N, m):
            raise InvalidInputError(f"u_des must have shape ({N}, {m}) (one row per agent), got {U.shape}")
        if dt.__class__ is not float or not 0.0 < dt < math.inf:
            dt = checked_dt(dt)
        inputs = np.concatenate([self._flat.ravel(), xv, U.ravel(), (dt,)])  # see PackedLayout.split_team_inputs
        if any_nonfinite(inputs):
            raise_if_nonfinite(xv, "state")
            raise_if_nonfinite(U.ravel(), "u_des")
        out = np.asarray(self._programs.run(dt, inputs, self.params))  # one row per agent
        failed = out[:, layout.failed] == 1.0
        # the fallback, as a second program, for the agents that need it (compiled on the first call)
        if f._defer_on and (True in failed.tolist() or "fallback" not in self._programs.compiled):
            patched = with_fallback(self._programs, layout, out, inputs, self.params)
            out = np.where(failed[:, None], patched, out)
        self._flat = out[:, layout.state].copy()
        return out

