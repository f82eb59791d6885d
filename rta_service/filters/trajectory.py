"""The backup trajectory of the implicit filters: its sensitivities, and the checks on an external one.

Sensitivities ``Sj = ∂φj/∂x0`` come from forward-mode differentiation of the
model's closed-loop step map, which is the variational equation
``dS/dt = J S`` integrated by the same integrator with the same step as the
trajectory (so they match finite differences of the rollout to rounding).
Stateful backups are differentiated through their floating-point state.

An external simulator's word that a rollout succeeded is not enough:
:func:`checked_external` checks the shapes and finiteness of what it returned.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import rta_service._x64  # noqa: F401
from rta_service.backup import BackupController
from rta_service.propagators import Trajectory


def trajectory_sensitivities(step, backup, system, xs, cs, dt, p):
    """``S`` of shape ``(H+1, n, n)``: ``S[j] = ∂xs[j]/∂xs[0]`` along a given trajectory.

    ``step(x, u, dt, p)`` is the JAX model; the backup's floating-point
    state is part of the differentiated closed-loop map.
    """
    n = xs.shape[1]
    leaves_all, treedef = jax.tree_util.tree_flatten(cs)
    is_float = [jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.inexact) for leaf in leaves_all]
    shapes = [jnp.asarray(leaf).shape[1:] for leaf in leaves_all]
    sizes = [int(np.prod(s)) for s in shapes]

    def flat_float(leaves):
        parts = [jnp.ravel(leaf) for leaf, f in zip(leaves, is_float) if f]
        return jnp.concatenate(parts) if parts else jnp.zeros(0)

    def closed_loop(z, j):
        x, cf = z[:n], z[n:]
        leaves, off = [], 0
        for leaf, f, shp, sz in zip(leaves_all, is_float, shapes, sizes):
            if f:
                leaves.append(cf[off : off + sz].reshape(shp))
                off += sz
            else:
                leaves.append(leaf[j])
        c = jax.tree_util.tree_unflatten(treedef, leaves)
        u, c_next = backup(x, c, p)
        x_next = step(x, system.clip(u), dt, p)
        return jnp.concatenate([x_next, flat_float(jax.tree_util.tree_leaves(c_next))])

    H = xs.shape[0] - 1
    cf_all = jax.vmap(lambda j: flat_float([leaf[j] for leaf in leaves_all]))(jnp.arange(H + 1))
    zs = jnp.concatenate([xs, cf_all], axis=1)
    jac = jax.vmap(jax.jacfwd(closed_loop), in_axes=(0, 0))(zs[:-1], jnp.arange(H))
    S0 = jnp.zeros((zs.shape[1], n)).at[:n, :n].set(jnp.eye(n))

    def chain(Sj, Jj):
        nxt = Jj @ Sj
        return nxt, nxt

    _, Ss = jax.lax.scan(chain, S0, jac)
    return jnp.concatenate([S0[None], Ss])[:, :n, :]


def clipped_backup(backup: BackupController, system) -> BackupController:
    """``backup`` with the system's control bounds applied to its action."""

    def fn(x, c, p):
        u, c_next = backup(x, c, p)
        return system.clip(u), c_next

    return BackupController(fn, backup.init, backup.name)


def checked_external(traj: Trajectory, c_ref, H: int, n: int):
    """``(xs, cs)`` of an external rollout that said ``ok``, or an exception saying why it is not one.

    ``xs`` must be ``(H+1, n)`` and finite; ``cs`` must have the structure of
    the filter's backup state, each leaf stacked to ``H+1`` and finite.
    """
    xs = np.asarray(traj.xs, dtype=np.float64)
    if xs.shape != (H + 1, n):
        raise ValueError(f"the propagator returned states of shape {xs.shape}, expected ({H + 1}, {n}) "
                         f"({H} steps of a {n}-state system)")
    if not np.isfinite(xs).all():
        j = int(np.flatnonzero(~np.isfinite(xs).all(axis=1))[0])
        raise FloatingPointError(f"the propagator said ok but returned a non-finite state at trajectory point {j}")
    ref_leaves, ref_def = jax.tree_util.tree_flatten(c_ref)
    leaves, tdef = jax.tree_util.tree_flatten(traj.cs)
    if tdef != ref_def:
        raise ValueError(f"the propagator returned backup states of structure {tdef}, expected {ref_def}")
    for a, r in zip(leaves, ref_leaves):
        a = np.asarray(a)
        want = (H + 1,) + np.shape(r)
        if a.shape != want:
            raise ValueError(f"the propagator returned backup states of shape {a.shape}, expected {want}")
        if np.issubdtype(a.dtype, np.inexact) and not np.isfinite(a).all():
            raise FloatingPointError("the propagator said ok but returned non-finite backup states")
    return xs, traj.cs


def select_points(H: int, window: int, keep_min: int) -> tuple[int, int, int]:
    """Row reduction sizes ``(first, k, total)``: the first ``first`` points, ``k`` minima, the final point."""
    if H + 1 <= window + keep_min + 1:
        return H + 1, 0, H + 1
    return window, keep_min, window + keep_min + 1
