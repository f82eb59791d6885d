"""Closed-loop safety as a property: 1000 random safe starts, an adversarial primary, every step checked."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rta_service as rta
from conftest import WALL, braking_h, double_integrator

DT, STEPS, SAMPLES = 0.05, 300, 1000
K1, VMAX = 0.5, 2.0  # K1·VMAX ≤ u_max: the HOCBF row stays feasible at its boundary
BRAKE = rta.BackupController.stateless(lambda x, p: jnp.array([-1.0]))


def hocbf_filter():
    wall = rta.Constraint("wall", lambda x, p: WALL - x[0], relative_degree=2, alphas=[K1, 2.0])
    speed = rta.Constraint("speed", lambda x, p: VMAX - x[1], alpha=2.0)
    return rta.ExplicitASIF(double_integrator(), [wall, speed], backup=BRAKE)


def invariant_filter():
    return rta.ExplicitASIF(double_integrator(), [rta.Constraint("wall", braking_h, alpha=(1.0, 0.0))], backup=BRAKE)


def safe_starts(rta_filter, rng):
    """Rejection-sample states where every constraint of the filter holds."""
    out = []
    while len(out) < SAMPLES:
        cand = np.column_stack([rng.uniform(-30.0, WALL, 4 * SAMPLES), rng.uniform(-3.0, 3.0, 4 * SAMPLES)])
        levels = [c.value for c in rta_filter.constraints] + [
            (lambda x, p, c=c: c.psi(rta_filter.system, p)(x)) for c in rta_filter.constraints
        ]  # ψ0 and ψr-1: the HOCBF safe set needs every level of the chain
        ok = np.all([jax.vmap(lambda x, fn=fn: fn(x, None))(cand) >= 0 for fn in levels], axis=0)
        out.extend(cand[ok])
    return jnp.asarray(np.array(out[:SAMPLES]))


def run_closed_loop(rta_filter, x0s, t_phase):
    """The primary pushes at the wall at full thrust, with random bang-bang phases."""
    sys = rta_filter.system

    def episode(x0, phase):
        def body(carry, k):
            x, st = carry
            u_des = jnp.where(jnp.sin(0.05 * k + phase) > -0.3, 1.0, -1.0) * jnp.ones(1) * 1.5
            u, st, info = rta_filter.step(st, x, u_des, DT)
            return (sys.step(x, u, DT), st), (x, u, info.status, info.intervening)

        _, out = jax.lax.scan(body, (x0, rta_filter.init()), jnp.arange(STEPS))
        return out

    return jax.jit(jax.vmap(episode))(x0s, t_phase)


@pytest.mark.parametrize("make", [hocbf_filter, invariant_filter], ids=["hocbf", "control_invariant"])
def test_wall_is_never_crossed_from_1000_safe_starts(make, rng):
    f = make()
    x0s = safe_starts(f, rng)
    xs, us, status, intervening = run_closed_loop(f, x0s, jnp.asarray(rng.uniform(0, 6.28, SAMPLES)))
    phi = WALL - xs[..., 0]
    assert float(phi.min()) >= -1e-6, f"wall crossed by {-float(phi.min())} m"
    assert float(jnp.abs(us).max()) <= 1.0 + 1e-12
    # the filter did real work: it intervened a lot, and its QP answer was used almost always
    assert float(intervening.mean()) > 0.2
    assert float((status == rta.status.OK).mean()) > 0.99
    # the certificate itself stays non-negative up to sampled-data error
    h = jax.vmap(jax.vmap(lambda x: f.constraints[0].psi(f.system, None)(x)))(xs)
    assert float(h.min()) > -1e-2
