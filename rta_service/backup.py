"""Backup controllers: pure functions with explicit controller state."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import jax
import jax.numpy as jnp

import rta_service._x64  # noqa: F401

BackupFn = Callable[[jax.Array, Any, Any], tuple[jax.Array, Any]]


@dataclass(frozen=True, eq=False)
class BackupController:
    """A backup control law ``fn(x, c, p) -> (u, c')``.

    ``c`` is the controller's own state (any pytree: an integrator, a latched
    set point). Because it is an explicit argument rather than a hidden
    attribute, a stateful backup jits, vmaps and can be rolled forward along
    a backup trajectory without touching the live controller state.

    Args:
        fn: the control law. Must be pure JAX. ``p`` is the filter's
            parameter pytree.
        init: the initial controller state; ``None`` means stateless (an
            empty tuple is used internally).
        name: label used in reports.
    """

    fn: BackupFn
    init: Any = None
    name: str = "backup"
    _init_tree: Any = field(init=False, repr=False)

    def __post_init__(self):
        tree = () if self.init is None else jax.tree_util.tree_map(jnp.asarray, self.init)
        object.__setattr__(self, "_init_tree", tree)

    def initial_state(self) -> Any:
        """The controller state to start from (a fresh pytree of arrays)."""
        return self._init_tree

    def __call__(self, x, c, p):
        u, c_next = self.fn(x, c, p)
        return jnp.asarray(u, dtype=jnp.float64), c_next

    @staticmethod
    def stateless(fn: Callable[[jax.Array, Any], jax.Array], name: str = "backup") -> "BackupController":
        """Wrap a memoryless law ``fn(x, p) -> u``."""
        return BackupController(lambda x, c, p: (fn(x, p), c), None, name)
