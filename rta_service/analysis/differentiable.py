"""The safe command as a differentiable function of the desired command, the state and the parameters.

Every filter's functional ``step`` is pure JAX, and the jax QP backend's answer
has a derivative (implicit differentiation of the final active set's KKT
system, :mod:`rta_service.qp.kkt`), so ``jax.grad`` / ``jax.vjp`` /
``jax.jacfwd`` of :func:`safe_command` train a policy through the filter::

    loss = lambda theta: jnp.sum((safe_command(filt, x, policy(theta, x), dt) - target) ** 2)
    jax.grad(loss)(theta)

Where the derivative is not defined (the active set changes, the decision
falls back, the desired command sits on a control bound) see
docs/differentiable.md. The ``"osqp"`` backend solves on the host
(``pure_callback``) and has no derivative: differentiating through it raises.
"""

from __future__ import annotations

import jax.numpy as jnp

import rta_service._x64  # noqa: F401


def safe_command(filt, x, u_des, dt, p=None, state=None):
    """The action ``filt.step`` returns for ``(x, u_des)``: pure JAX, differentiable in ``x``, ``u_des`` and ``p``.

    ``state`` is the filter state (default: a fresh ``filt.init()``); ``p`` the
    parameter pytree (default: the filter's ``params``).
    """
    state = filt.init() if state is None else state
    u, _, _ = filt.step(state, jnp.asarray(x, jnp.float64), jnp.asarray(u_des, jnp.float64), dt, p)
    return u


def safe_command_and_info(filt, x, u_des, dt, p=None, state=None):
    """``(u, info)``: :func:`safe_command` with the decision record (``info.status``: was the derivative defined?)."""
    state = filt.init() if state is None else state
    u, _, info = filt.step(state, jnp.asarray(x, jnp.float64), jnp.asarray(u_des, jnp.float64), dt, p)
    return u, info
