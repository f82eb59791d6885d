"""Explicit Simplex: pass the desired command unless its one-step prediction leaves the safe set."""

from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp

import rta_service._x64  # noqa: F401
from rta_service import small
from rta_service import status as S
from rta_service.backup import BackupController
from rta_service.constraints import Constraint
from rta_service.filters.base import RTAFilter, constraint_values_at
from rta_service.filters.fail_safe import decide, prepare_inputs
from rta_service.filters.records import MODE_BACKUP, MODE_PRIMARY, SOURCE_NONE, FilterInfo
from rta_service.propagators import check_sizes


def switch_decision(system, state, backup, unsafe_now, u_des_clipped, x, p, latch_steps):
    """Latched switching between the desired command and the backup.

    Returns ``(u_candidate, c_next, latch_next, mode, status)``; a backup
    that yields a non-finite action gives status ``NONFINITE`` so the
    fail-safe rule takes over.
    """
    use_backup = unsafe_now | (state.latch > 0)
    u_b, c_b = backup(x, state.c, p)
    u_b = system.clip(u_b)
    u = jnp.where(use_backup, u_b, u_des_clipped)
    c_next = jax.tree_util.tree_map(lambda new, old: jnp.where(use_backup, new, old), c_b, state.c)
    latch_next = jnp.where(unsafe_now, jnp.int32(latch_steps), jnp.maximum(state.latch - 1, 0)).astype(jnp.int32)
    status = jnp.where(jnp.all(jnp.isfinite(u)), S.OK, S.NONFINITE)
    mode = jnp.where(use_backup, MODE_BACKUP, MODE_PRIMARY)
    return u, c_next, latch_next, mode, status


class ExplicitSimplex(RTAFilter):
    """Explicit Simplex with an optional latch.

    Predicts one step under the desired command (clipped to the bounds) with
    the propagator; if any enabled constraint ``h`` would be negative at the
    predicted state, applies the backup controller instead, and keeps it for
    ``latch_steps`` further steps.

    Args:
        system: the plant model.
        constraints: control-invariant constraints ``h ≥ 0``.
        backup: the backup controller (drives the system to safety).
        latch_steps: steps to stay on the backup after a switch (0 = none).
        propagator: next-state model; defaults to ``system`` (RK4 or exact).
        fail_safe: action when even the backup fails (non-finite).
        params, state_converter, rta_state: as for :class:`ExplicitASIF`.
    """

    def __init__(
        self,
        system,
        constraints: Sequence[Constraint],
        backup: BackupController,
        *,
        latch_steps: int = 0,
        propagator=None,
        fail_safe=None,
        params: Any = None,
        state_converter: Callable | None = None,
        rta_state: Callable | None = None,
    ):
        self._setup(system, constraints, backup=backup, fail_safe=fail_safe, params=params,
                    state_converter=state_converter, rta_state=rta_state, needs_backup=True, needs_constraints=True)
        self.latch_steps = int(latch_steps)
        self.propagator = system if propagator is None else propagator
        if not getattr(self.propagator, "is_jax", False):
            raise ValueError("ExplicitSimplex needs a JAX propagator (is_jax = True)")
        check_sizes(self.propagator, system.n, system.m, "propagator")

    def step(self, state, x, u_des, dt, p=None, *, defer_fallback=False):
        p = self.params if p is None else p
        x = self._to_rta(x, p)
        x_in, u_in, finite = prepare_inputs(self.system, x, u_des)
        u_try = self.system.clip(u_in)
        h, phi = constraint_values_at(self.constraints, x_in, p)
        x_next = self.propagator.step(x_in, u_try, dt, p)
        h_next, _ = constraint_values_at(self.constraints, x_next, p)
        violated = state.enabled & ~(h_next >= 0)
        u, c_next, latch, mode, status = switch_decision(
            self.system, state, self.backup, jnp.any(violated), u_try, x_in, p, self.latch_steps
        )
        # A non-finite prediction or constraint value is not a verdict: "violated" by NaN would
        # pass as an ordinary switch to the backup with status ok.
        checked = small.all_finite(x_next, h_next, h, phi)
        status = jnp.where(checked, status, S.NONFINITE)
        status = jnp.where(finite, status, S.INVALID_INPUT)
        state = state._replace(c=c_next, latch=latch)
        d = decide(self.system, jnp.asarray(u_des, jnp.float64), u, status, mode, self.backup, self.fail_safe, jnp.asarray(x, jnp.float64), state.c, p,
                   defer=defer_fallback)
        info = FilterInfo(
            d.intervening, violated & ~d.fallback, h, phi, d.status, d.fallback, d.mode,
            jnp.full(len(self._names), -1, jnp.int32), jnp.int32(SOURCE_NONE),
        )
        return d.u, state._replace(c=d.c), info
