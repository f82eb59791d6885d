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
from rta_service.filters.base import (
    FilterResult,
    InvalidInputError,
    RTAFilter,
    _any_nonfinite,
    _checked_dt,
    _raise_if_nonfinite,
    patch_fallback,
)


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
        if getattr(filt, "_external", False):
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
        self._compiled: dict = {}
        self._dt_range = [math.inf]  # the largest dt "step" is exact for (learnt as it is traced)
        self.reset()

    # -- state -------------------------------------------------------------
    def reset(self) -> None:
        """Every agent's filter state back to ``init()``."""
        one = np.asarray(self.filt._flat_state(self.filt.init()))
        self._flat = np.tile(one, (self.size, 1))

    @property
    def states(self) -> list:
        """Each agent's functional filter state (numpy leaves)."""
        return [self.filt._unflatten_state(row, xp=np) for row in self._flat]

    # -- programs ----------------------------------------------------------
    def _split(self, inputs):
        """``inputs = [N flat states, x, N u_des, dt]`` -> ``(states (N, k), x, u_des (N, m), dt)``."""
        N, k, n, m = self.size, self.filt._state_size, self.filt.system.n, self.filt.system.m
        return (inputs[: N * k].reshape(N, k), inputs[N * k : N * k + n], inputs[N * k + n : -1].reshape(N, m),
                inputs[-1])

    def _packed_step(self, exact: bool = False):
        """The compiled team step on ``(inputs, P)``; ``dt`` is an input, so one program serves every period
        (``exact``: the one for a ``dt`` beyond ``_dt_range``, see :meth:`RTAFilter._run`)."""
        key = "step_exact" if exact else "step"
        fn = self._compiled.get(key)
        if fn is None:
            batched = jax.vmap(self.filt._flat_step_fn(exact, self._dt_range), in_axes=(0, None, 0, None, 0))
            fn = self._compiled[key] = jax.jit(lambda inputs, P: batched(*self._split(inputs), P))
        return fn

    def _run(self, dt, inputs):
        fn = self._compiled.get("step")
        if fn is not None and dt <= self._dt_range[0]:
            return fn(inputs, self.params)
        out = self._packed_step()(inputs, self.params)  # its first call traces it, which sets the range
        if dt > self._dt_range[0]:
            out = self._packed_step(exact=True)(inputs, self.params)
        return out

    def _packed_fallback(self):
        fn = self._compiled.get("fallback")
        if fn is None:
            batched = jax.vmap(self.filt._flat_fallback_fn(), in_axes=(0, None, 0, 0))
            fn = self._compiled["fallback"] = jax.jit(lambda inputs, P: batched(*self._split(inputs)[:3], P))
        return fn

    # -- the call ----------------------------------------------------------
    def filter(self, x, u_des, dt: float) -> list[FilterResult]:
        """Safe actions for every agent: a list of N :class:`FilterResult`, in ``names`` order.

        Raises:
            InvalidInputError: ``x`` not the filter's state shape, ``u_des``
                not ``(N, m)``, NaN/inf in either, or a bad ``dt``.
        """
        f = self.filt
        N, k, m = self.size, f._state_size, f.system.m
        xv = f._as_state_vector(x, check_finite=False)
        try:
            U = np.asarray(u_des, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"u_des must be numeric, shape ({N}, {m}): {exc}") from exc
        if U.shape != (N, m):
            raise InvalidInputError(f"u_des must have shape ({N}, {m}) (one row per agent), got {U.shape}")
        if dt.__class__ is not float or not 0.0 < dt < math.inf:
            dt = _checked_dt(dt)
        inputs = np.concatenate([self._flat.ravel(), xv, U.ravel(), (dt,)])
        if _any_nonfinite(inputs):
            _raise_if_nonfinite(xv, "state")
            _raise_if_nonfinite(U.ravel(), "u_des")
        out = np.asarray(self._run(dt, inputs))
        failed = out[:, k + m + 2] == 1.0
        # the backup, as a second program, for the agents that need it (compiled on the first call)
        if f._defer_on and (True in failed.tolist() or "fallback" not in self._compiled):
            fb_inputs = inputs.copy()
            fb_inputs[: N * k] = out[:, :k].ravel()
            patched = out.copy()
            patch_fallback(patched, np.asarray(self._packed_fallback()(fb_inputs, self.params)), k, m)
            out = np.where(failed[:, None], patched, out)
        self._flat = out[:, :k].copy()
        return [f._result(vals, np.array(vals[:m])) for vals in out[:, k:].tolist()]

