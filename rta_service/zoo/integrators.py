"""Double integrators ``p̈ = u`` (1D/2D/3D) between position walls ``|p_k| ≤ 5``, ``|u_k| ≤ 1``.

The shortest complete example of the four RTA kinds: explicit methods need a
control-invariant h (here: "can still brake before the wall",
``sqrt(2·a·d) − v ≥ 0`` with ``a`` below the actuator limit); implicit methods
only need the allowable set φ = distance to the wall and a backup (brake).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

import rta_service as rta
from rta_service.zoo.scenario import Scenario, axis_labels, sroot, standard_factory

WALL = 5.0
U_MAX = 1.0
A_BRAKE = 0.5 * U_MAX  # braking deceleration assumed by the explicit h (margin for sampling)
MARGIN = 0.01  # [m] the explicit h keeps this far from the wall: absorbs the zero-order-hold sampling error


def double_integrator(dim: int, u_max: float = U_MAX) -> rta.LinearSystem:
    A = np.block([[np.zeros((dim, dim)), np.eye(dim)], [np.zeros((dim, 2 * dim))]])
    B = np.vstack([np.zeros((dim, dim)), np.eye(dim)])
    return rta.LinearSystem(A, B, u_min=-u_max, u_max=u_max)


def wall(dim: int, k: int, s: float):
    """``(h, φ)`` of the wall on axis ``k``, side ``s`` (+1 upper, −1 lower)."""

    def phi(x, p):  # distance to the wall
        return WALL - s * x[k]

    def h(x, p):  # still able to stop before the wall
        return sroot(2 * A_BRAKE * (WALL - MARGIN - s * x[k])) - s * x[dim + k]

    return h, phi


def wall_constraints(dim: int):
    """``(explicit, implicit)`` constraint lists: two walls per axis."""
    explicit, implicit = [], []
    for k, axis in enumerate("xyz"[:dim]):
        for side, s in (("upper", 1.0), ("lower", -1.0)):
            h, phi = wall(dim, k, s)
            name = f"wall_{axis}_{side}"
            explicit.append(rta.Constraint(name, h, alpha=(1.0, 0.0), phi=phi))
            implicit.append(rta.Constraint(name, phi, alpha=(5.0, 0.0)))
    return explicit, implicit


def integrator(dim: int = 1, steps: int = 200, x0=None, u_max: float | None = None) -> Scenario:
    """``u_max`` (default :data:`U_MAX`): the actuator bound of the system, the brake and the primary; the explicit
    h keeps its braking deceleration :data:`A_BRAKE` (derived for the default), so a smaller ``u_max`` is a bound
    changed without re-deriving h (``rta-service check`` finds it below ``u_max = A_BRAKE``)."""
    u_lim = U_MAX if u_max is None else float(u_max)
    if not (np.isfinite(u_lim) and u_lim > 0):
        raise ValueError(f"integrator: u_max must be a positive number, got {u_max!r}")
    system = double_integrator(dim, u_lim)
    explicit, implicit = wall_constraints(dim)
    backup = rta.BackupController.stateless(lambda x, p: jnp.clip(-4.0 * x[dim:], -u_lim, u_lim), name="brake")
    target = np.array([8.0, -8.0, 8.0][:dim])  # beyond the walls: the primary is unsafe

    def primary(xp, x, t):
        return xp.clip(-1.0 * (x[:dim] - target) - 1.0 * x[dim:], -u_lim, u_lim)[None, :]

    def sampler(rng, count):
        return np.concatenate([rng.uniform(-WALL, WALL, (count, dim)), rng.uniform(-3, 3, (count, dim))], axis=1)

    return Scenario(
        name="integrator", agents=["agent"], state_dim=2 * dim, control_dim=dim,
        agent_slices={"agent": slice(0, 2 * dim)}, shared_slice=slice(2 * dim, 2 * dim), dt=0.1,
        x0=np.zeros(2 * dim) if x0 is None else np.asarray(x0, np.float64), A=system.A, B=system.B,
        c=np.zeros(2 * dim), primary_fn=primary,
        filter_factory=standard_factory(system, explicit, implicit, backup, backup_window=60),
        agent_params=[None], steps=steps, options={"dim": dim}, sampler=sampler,
        state_names=axis_labels("", dim)[0], state_units=axis_labels("", dim)[1],
        control_names=[f"a{a}" for a in "xyz"[:dim]], control_units=["m/s^2"] * dim,
    )
