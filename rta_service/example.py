"""``rta-service example``: the README's double-integrator filter, run closed loop."""

from __future__ import annotations

import json
import time

import jax.numpy as jnp
import numpy as np

import rta_service as rta


def wall_filter(wall: float = 10.0, a_brake: float = 0.8) -> rta.ExplicitASIF:
    """A cart (ẋ = v, v̇ = u, |u| ≤ 1) that must stop before a wall, braking at most ``a_brake``."""
    cart = rta.ControlAffineSystem(
        f=lambda x, p: jnp.array([x[1], 0.0]),
        g=lambda x, p: jnp.array([[0.0], [1.0]]),
        u_min=-1.0,
        u_max=1.0,
    )
    stop_in_time = rta.Constraint(
        "wall",
        lambda x, p: jnp.sqrt(2 * a_brake * jnp.maximum(wall - 0.05 - x[0], 0.0)) - x[1],
        phi=lambda x, p: wall - x[0],
        alpha=(1.0, 0.0),
    )
    brake = rta.BackupController.stateless(lambda x, p: jnp.array([-1.0]))
    return rta.ExplicitASIF(cart, [stop_in_time], backup=brake)


def run(steps: int = 400, dt: float = 0.05) -> dict:
    """Full thrust at the wall for ``steps``; the filter must hold the cart short of it."""
    f = wall_filter()
    x = np.array([0.0, 0.0])
    interventions, min_gap, statuses = 0, np.inf, {}
    f.warmup(x, np.array([1.0]), dt)
    elapsed = 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        res = f.filter(x, np.array([1.0]), dt)
        elapsed += time.perf_counter() - t0
        interventions += res.intervening
        statuses[res.status] = statuses.get(res.status, 0) + 1
        u = res.u[0]  # the plant, exactly: constant acceleration over the step
        x = np.array([x[0] + x[1] * dt + 0.5 * u * dt**2, x[1] + u * dt])
        min_gap = min(min_gap, 10.0 - x[0])
    return {
        "scenario": "double-integrator wall",
        "steps": steps,
        "interventions": int(interventions),
        "min_gap_m": float(min_gap),
        "violations": int(min_gap < 0),
        "statuses": statuses,
        "per_call_us": 1e6 * elapsed / steps,
        "final_state": x.tolist(),
    }


def add_commands(sub) -> None:
    p = sub.add_parser("example", help="run the README's double-integrator filter closed loop")
    p.add_argument("--steps", type=int, default=400)
    p.set_defaults(func=lambda args: print(json.dumps(run(args.steps), indent=2)) or 0)
