"""Cascaded RTA: each filter's output is the next one's desired command, in increasing priority."""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp

import rta_service._x64  # noqa: F401
from rta_service import status as S
from rta_service.filters.base import RTAFilter
from rta_service.filters.fail_safe import is_intervening
from rta_service.filters.records import MODE_PRIMARY, FilterInfo


class Cascade(RTAFilter):
    """A sequence of filters; the last one has the highest priority (it acts last).

    All filters must share the state and control dimensions. The cascade's
    state is the tuple of its members' states; its parameters the tuple of
    their parameters. Constraint names are reported as ``"<k>.<name>"``
    with ``k`` the member's position, so equal names in two members stay
    distinguishable.

    It holds no constraints, backup or fail-safe of its own (each member
    applies its own): it sets the shared attributes itself rather than
    through ``_setup``, and overrides ``init``, ``constraint_values`` and
    ``with_enabled`` to delegate to the members.
    """

    # members apply their own fallbacks: a caller cannot take the fallback over
    supports_deferred_fallback = False

    def __init__(self, filters: Sequence[RTAFilter], *, state_converter=None):
        self.filters = tuple(filters)
        if not self.filters:
            raise ValueError("Cascade needs at least one filter")
        first = self.filters[0].system
        for k, f in enumerate(self.filters):
            if (f.system.n, f.system.m) != (first.n, first.m):
                raise ValueError(
                    f"Cascade member {k} has (n, m) = ({f.system.n}, {f.system.m}), expected ({first.n}, {first.m})"
                )
        self.system = first
        self.params = tuple(f.params for f in self.filters)
        self.state_converter = state_converter
        self._names = tuple(f"{k}.{n}" for k, f in enumerate(self.filters) for n in f.constraint_names)
        self._labels = tuple(f"{k}.{n}" for k, f in enumerate(self.filters) for n in f.row_labels)

    def init(self, c0=None):
        c0 = (None,) * len(self.filters) if c0 is None else c0
        return tuple(f.init(c) for f, c in zip(self.filters, c0))

    def step(self, state, x, u_des, dt, p=None, *, defer_fallback=False):
        """Members run in order (each applies its own fallback; ``defer_fallback`` is not propagated)."""
        p = self.params if p is None else p
        u = jnp.asarray(u_des, jnp.float64)
        states, infos = [], []
        for f, s, pk in zip(self.filters, state, p):
            u, s, info = f.step(s, x, u, dt, pk)
            states.append(s)
            infos.append(info)
        statuses = jnp.stack([i.status for i in infos])
        failed = statuses != S.OK
        status = jnp.where(jnp.any(failed), statuses[jnp.argmax(failed)], S.OK)
        modes = jnp.stack([i.mode for i in infos])
        acted = modes != MODE_PRIMARY
        mode = jnp.where(jnp.any(acted), modes[len(modes) - 1 - jnp.argmax(acted[::-1])], MODE_PRIMARY)
        fallback = jnp.any(jnp.stack([i.fallback for i in infos]))
        info = FilterInfo(
            intervening=is_intervening(u, jnp.asarray(u_des, jnp.float64)) | fallback,
            active=jnp.concatenate([i.active for i in infos]),
            h=jnp.concatenate([i.h for i in infos]),
            phi=jnp.concatenate([i.phi for i in infos]),
            status=status.astype(jnp.int32),
            fallback=fallback,
            mode=mode.astype(jnp.int32),
            points=jnp.concatenate([i.points for i in infos]),
            source=jnp.max(jnp.stack([i.source for i in infos])).astype(jnp.int32),
        )
        return u, tuple(states), info

    def fallback_action(self, state, x, p=None, u_des=None):
        raise TypeError("a Cascade's members apply their own fallbacks; it has no fallback action of its own")

    def constraint_values(self, x, p=None):
        p = self.params if p is None else p
        hs, phis = zip(*(f.constraint_values(x, pk) for f, pk in zip(self.filters, p)))
        return jnp.concatenate(hs), jnp.concatenate(phis)

    def with_enabled(self, state, name: str, enabled: bool):
        if name not in self._names:
            raise KeyError(f"unknown constraint {name!r}; known: {list(self._names)}")
        k, inner = name.split(".", 1)
        k = int(k)
        states = list(state)
        states[k] = self.filters[k].with_enabled(states[k], inner, enabled)
        return tuple(states)
