"""The fail-safe rule every filter's ``step`` applies (pure JAX), and the inputs it starts from.

A decision's own answer is used only when its status is OK; otherwise the
backup's action replaces it where the backup gives a finite one, else the
fail-safe action. The desired command is never passed through unchecked, and
every action leaves here clipped to the control bounds. See docs/safety.md
for what each filter reports in each failure.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import rta_service._x64  # noqa: F401
from rta_service import small
from rta_service import status as S
from rta_service.filters.records import MODE_BACKUP, MODE_FAIL_SAFE, MODE_PRIMARY, InvalidInputError

INTERVENTION_EPS = 1e-6


def default_fail_safe(system) -> np.ndarray:
    """Zero action projected onto the bounds."""
    return np.clip(np.zeros(system.m), system.control_lower, system.control_upper)


def fail_safe_vector(system, fail_safe) -> np.ndarray:
    """The configured fail-safe as an ``(m,)`` float64 vector (``None``: :func:`default_fail_safe`)."""
    if fail_safe is None:
        return default_fail_safe(system)
    return np.broadcast_to(np.asarray(fail_safe, dtype=np.float64), (system.m,))


def prepare_inputs(system, x, u_des):
    """Check shapes (statically: an error at trace time), sanitise NaN/inf and clip ``u_des`` to the bounds.

    Returns ``(x, u_des, finite)`` with non-finite entries replaced by 0 so
    the numerics stay finite, and the desired command clipped to the control
    bounds before anything else sees it (a finite but huge command, e.g.
    1e308, would otherwise overflow inside the QP); ``finite`` says whether
    the inputs were clean. Callers compare the action against the original
    ``u_des`` (:func:`is_intervening`), so a clipped command counts as
    intervened on.
    """
    x = jnp.asarray(x, jnp.float64)
    u_des = jnp.asarray(u_des, jnp.float64)
    if x.shape != (system.n,):
        raise InvalidInputError(f"state must have shape ({system.n},), got {x.shape}")
    if u_des.shape != (system.m,):
        raise InvalidInputError(f"u_des must have shape ({system.m},), got {u_des.shape}")
    finite = small.all_finite(x, u_des)
    return jnp.where(jnp.isfinite(x), x, 0.0), system.clip(jnp.where(jnp.isfinite(u_des), u_des, 0.0)), finite


def is_intervening(u, u_des):
    """``‖u − u_des‖ > ε`` (a non-finite desired command always counts as intervened on)."""
    diff = jnp.where(jnp.isfinite(u_des), u - u_des, jnp.inf)
    return jnp.sqrt(small.dot(diff, diff)) > INTERVENTION_EPS


def fail_safe_action(system, fallback_fn, fail_safe, x, c, p):
    """The action used when a decision fails: the backup where it gives a finite action, else the fail-safe.

    Returns ``(u, c_next, mode)``; the action is clipped to the bounds.
    """
    fs = system.clip(jnp.asarray(fail_safe, jnp.float64))
    if fallback_fn is None:
        return fs, c, jnp.int32(MODE_FAIL_SAFE)
    x_safe = jnp.where(jnp.isfinite(x), x, 0.0)
    u_b, c_b = fallback_fn(x_safe, c, p)
    ok = small.all_finite(u_b, x)
    u = jnp.where(ok, system.clip(u_b), fs)
    c_next = jax.tree_util.tree_map(lambda new, old: jnp.where(ok, new, old), c_b, c)
    return u, c_next, jnp.where(ok, MODE_BACKUP, MODE_FAIL_SAFE).astype(jnp.int32)


class Decision(NamedTuple):
    u: jax.Array
    c: Any
    status: jax.Array
    fallback: jax.Array
    mode: jax.Array
    intervening: jax.Array


def decide(system, u_des, u_candidate, status, mode_ok, fallback_fn, fail_safe, x, c, p, defer=False) -> Decision:
    """Apply the fail-safe rule: use ``u_candidate`` only when ``status == OK``.

    Otherwise the backup action (or the fail-safe) replaces it; the desired
    command is never passed through unchecked. The action is clipped to the
    bounds either way. The backup is evaluated under ``lax.cond``, so an
    unbatched call pays for it only when the decision failed. With
    ``defer=True`` the fail-safe stands in and the caller applies the backup
    itself (see :meth:`RTAFilter.fallback_action`): a batched caller can then
    evaluate it only when some member needs it.
    """
    ok = status == S.OK
    fs = system.clip(jnp.asarray(fail_safe, jnp.float64))
    if fallback_fn is None or defer:
        u_fb, c_fb, mode_fb = fs, c, jnp.int32(MODE_FAIL_SAFE)
    else:
        u_fb, c_fb, mode_fb = jax.lax.cond(
            ok,
            lambda: (fs, c, jnp.int32(MODE_FAIL_SAFE)),
            lambda: fail_safe_action(system, fallback_fn, fail_safe, x, c, p),
        )
    u = jnp.where(ok, system.clip(u_candidate), u_fb)
    c_next = jax.tree_util.tree_map(lambda fb, old: jnp.where(ok, old, fb), c_fb, c)
    moved = is_intervening(u, u_des)
    intervening = moved | ~ok  # a fallback replaced the decision: an intervention, even if it equals u_des
    mode = jnp.where(ok, jnp.where(moved, mode_ok, MODE_PRIMARY), mode_fb).astype(jnp.int32)
    return Decision(u, c_next, status.astype(jnp.int32), ~ok, mode, intervening)
