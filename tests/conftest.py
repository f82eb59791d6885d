"""Shared fixtures: small systems every filter test uses; one XLA compilation cache per test session."""

import atexit
import shutil
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rta_service as rta

# Many tests build the same filters (the same scenario, the same constraints), which lower to the
# same XLA programs: a compilation cache lets the second build skip XLA's compile (a fifth of the
# suite's time). It is fresh for every session and removed after it, so no run depends on another.
_XLA_CACHE = tempfile.mkdtemp(prefix="rta-tests-xla-")
atexit.register(shutil.rmtree, _XLA_CACHE, ignore_errors=True)
jax.config.update("jax_compilation_cache_dir", _XLA_CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

WALL = 10.0
# Braking authority assumed by the control-invariant form: below u_max = 1 so that the
# sampled-data (zero-order hold) loop keeps a margin, as the paper's a_max does.
A_BRAKE = 0.8
# The control-invariant set stops this far short of the wall: the gradient of the sqrt form
# is unbounded at its boundary, and the buffer absorbs the sample-and-hold overshoot there.
BUFFER = 0.05


def double_integrator(u_max: float = 1.0) -> rta.ControlAffineSystem:
    """ẋ = [v, u]: position, velocity; |u| ≤ u_max."""
    return rta.ControlAffineSystem(
        lambda x, p: jnp.array([x[1], 0.0]),
        lambda x, p: jnp.array([[0.0], [1.0]]),
        u_min=-u_max,
        u_max=u_max,
    )


def braking_h(x, p):
    """Control-invariant wall constraint: braking at A_BRAKE from this velocity still stops before the wall."""
    d = WALL - BUFFER - x[0]
    return jnp.sign(d) * jnp.sqrt(2.0 * A_BRAKE * jnp.abs(d) + 1e-12) - x[1]


@pytest.fixture
def di():
    return double_integrator()


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
