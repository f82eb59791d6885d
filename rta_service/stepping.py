"""How a JAX plant model moves: the backup :class:`Trajectory`, RK4 steps and closed-loop rollouts.

The system models (:mod:`rta_service.system`) and the propagators
(:mod:`rta_service.propagators`) both step and roll out with these; they
live here, below both, so that neither module imports the other back. The
exact stepping of linear models is in :mod:`rta_service.zoh`.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

import rta_service._x64  # noqa: F401


class Trajectory(NamedTuple):
    """A backup trajectory.

    Attributes:
        xs: states, shape ``(horizon_steps + 1, n)``; ``xs[0] == x0``.
        cs: backup-controller states at each point (pytree, leading axis
            ``horizon_steps + 1``; ``cs[0] == c0``).
        us: backup controls applied, shape ``(horizon_steps, m)``.
        ok: scalar bool; ``False`` when an external simulator failed during
            the rollout (the filter then falls back to its JAX model).
    """

    xs: Any
    cs: Any
    us: Any
    ok: Any


def rk4_step(system, x, u, dt, p, substeps: int):
    """Classical RK4 over ``substeps`` equal sub-intervals with ``u`` held constant.

    ``system`` needs only ``xdot(x, u, p)``. The one RK4 in the package: a
    :class:`~rta_service.ControlAffineSystem`'s own ``step`` and
    :class:`~rta_service.RK4Propagator` both call it.
    """
    h = dt / substeps

    def one(x, _):
        k1 = system.xdot(x, u, p)
        k2 = system.xdot(x + 0.5 * h * k1, u, p)
        k3 = system.xdot(x + 0.5 * h * k2, u, p)
        k4 = system.xdot(x + h * k3, u, p)
        return x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4), None

    x, _ = jax.lax.scan(one, jnp.asarray(x, jnp.float64), None, length=substeps)
    return x


def rollout_with(step, system, x0, backup, c0, horizon_steps, dt, p) -> Trajectory:
    """Roll ``backup`` forward with any JAX ``step(x, u, dt, p)``; controls are clipped to the bounds.

    ``system`` gives the default parameters (``system.params`` when ``p`` is
    ``None``) and the bounds (``system.clip``).
    """
    p = system.params if p is None else p

    def body(carry, _):
        x, c = carry
        u, c_next = backup(x, c, p)
        u = system.clip(u)
        x_next = step(x, u, dt, p)
        return (x_next, c_next), (x_next, c_next, u)

    x0 = jnp.asarray(x0, jnp.float64)
    _, (xs, cs, us) = jax.lax.scan(body, (x0, c0), None, length=horizon_steps)
    xs = jnp.concatenate([x0[None], xs])
    cs = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([jnp.asarray(a)[None], b]), c0, cs)
    return Trajectory(xs=xs, cs=cs, us=us, ok=jnp.array(True))
