"""Control-affine plant models ``ẋ = f(x, p) + g(x, p) u`` and their propagators."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

import rta_service._x64  # noqa: F401
from rta_service.stepping import Trajectory, rk4_step, rollout_with
from rta_service.zoh import exponential_for_traced_dt, phi1_matrices, phi1_range, phi1_step, zoh_exponential, zoh_matrices

DynamicsFn = Callable[[jax.Array, Any], jax.Array]


def _bounds(value, m: int | None, name: str) -> np.ndarray | None:
    if value is None:
        return None
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim > 1:
        raise ValueError(f"{name} must be a scalar or a 1-D array, got shape {arr.shape}")
    if m is not None and arr.ndim == 1 and arr.shape[0] != m:
        raise ValueError(f"{name} has {arr.shape[0]} entries but the system has {m} controls")
    return arr


def _infer_state_dim(f: DynamicsFn, params: Any, max_dim: int = 512) -> int:
    """Smallest ``n`` for which ``f`` maps an ``(n,)`` state to an ``(n,)`` derivative.

    Only shapes are traced (``jax.eval_shape``), so this costs milliseconds.
    """
    for n in range(1, max_dim + 1):
        try:
            out = jax.eval_shape(f, jax.ShapeDtypeStruct((n,), jnp.float64), params)
        except Exception:  # noqa: BLE001 - wrong sizes raise arbitrary errors
            continue
        if getattr(out, "shape", None) == (n,):
            return n
    raise ValueError(
        "could not infer the state dimension from f(x, p); pass n=... to ControlAffineSystem"
    )


@dataclass(frozen=True, eq=False)
class ControlAffineSystem:
    """A control-affine system ``ẋ = f(x, p) + g(x, p) u`` with bounded controls.

    Args:
        f: drift, ``f(x, p) -> (n,)``. Pure JAX.
        g: input matrix, ``g(x, p) -> (n, m)``. Pure JAX.
        u_min, u_max: control bounds, scalars or ``(m,)`` arrays (``±inf``
            for unbounded). Every action a filter returns satisfies them.
        params: default parameter pytree ``p`` passed to ``f``, ``g`` and to
            every constraint and backup function. It is a traced argument:
            new values between calls do not recompile.
        n, m: state and control dimensions; inferred from ``f`` and ``g``
            when omitted.
        substeps: RK4 substeps per ``step`` (ignored by exact propagators).
    """

    f: DynamicsFn
    g: DynamicsFn
    u_min: Any = None
    u_max: Any = None
    params: Any = None
    n: int | None = None
    m: int | None = None
    substeps: int = 4
    _lo: np.ndarray = field(init=False, repr=False)
    _hi: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        n = self.n if self.n is not None else _infer_state_dim(self.f, self.params)
        g_shape = jax.eval_shape(self.g, jax.ShapeDtypeStruct((n,), jnp.float64), self.params).shape
        if len(g_shape) != 2 or g_shape[0] != n:
            raise ValueError(f"g(x, p) must return shape (n, m) = ({n}, m), got {g_shape}")
        m = g_shape[1]
        if self.m is not None and self.m != m:
            raise ValueError(f"m={self.m} given but g(x, p) has {m} columns")
        object.__setattr__(self, "n", n)
        object.__setattr__(self, "m", m)
        lo = _bounds(self.u_min, m, "u_min")
        hi = _bounds(self.u_max, m, "u_max")
        lo = np.full(m, -np.inf) if lo is None else np.broadcast_to(lo, (m,)).copy()
        hi = np.full(m, np.inf) if hi is None else np.broadcast_to(hi, (m,)).copy()
        if np.any(lo > hi):
            raise ValueError(f"u_min must not exceed u_max (u_min={lo}, u_max={hi})")
        object.__setattr__(self, "_lo", lo)
        object.__setattr__(self, "_hi", hi)

    # -- model -----------------------------------------------------------
    @property
    def control_lower(self) -> np.ndarray:
        return self._lo

    @property
    def control_upper(self) -> np.ndarray:
        return self._hi

    def xdot(self, x, u, p):
        return self.f(x, p) + self.g(x, p) @ u

    def clip(self, u):
        """Project a control onto the bounds (used for backup/fail-safe actions)."""
        return jnp.clip(u, self._lo, self._hi)

    # -- propagation (the JAX propagator interface) ------------------------
    is_jax = True

    def step(self, x, u, dt, p=None):
        """State after holding ``u`` for ``dt`` (RK4 with ``substeps``)."""
        return rk4_step(self, x, u, dt, self.params if p is None else p, self.substeps)

    def rollout(self, x0, backup, c0, horizon_steps: int, dt, p=None) -> Trajectory:
        """Closed-loop trajectory under ``backup`` (zero-order hold per step)."""
        return rollout_with(self.step, self, x0, backup, c0, horizon_steps, dt, p)


class LinearSystem(ControlAffineSystem):
    """``ẋ = A x + B u`` with the exact zero-order-hold discretisation as its propagator.

    ``A`` and ``B`` are fixed numpy arrays (changing them means a new
    system); the discretisation for a given ``dt`` is computed once and
    cached, so ``step`` is a matrix-vector product. Inside jit with a traced
    ``dt`` (the object form passes the control period as an input, so a
    jittering period does not recompile) the same matrices come from the
    ``φ1`` series, and ``step`` applies the series to ``ẋ`` by matrix-vector
    products (they fuse into few kernels). The series is truncated where its
    tail is below float64 rounding for this ``A`` (every ``dt`` for a
    nilpotent ``A``); the object form, told that range while it traces
    (:class:`~rta_service.zoh.traced_dt`), runs a second program that takes
    the matrix exponential for a ``dt`` beyond it. A user's own jit with a
    traced ``dt`` gets the series only for a nilpotent ``A`` (nothing checks
    the range there), else the exponential. Both are in :mod:`rta_service.zoh`.
    """

    def __init__(self, A, B, u_min=None, u_max=None, params=None):
        A = np.asarray(A, dtype=np.float64)
        B = np.asarray(B, dtype=np.float64)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square, got shape {A.shape}")
        if B.ndim != 2 or B.shape[0] != A.shape[0]:
            raise ValueError(f"B must have shape ({A.shape[0]}, m), got {B.shape}")
        Aj, Bj = jnp.asarray(A), jnp.asarray(B)
        super().__init__(
            f=lambda x, p: Aj @ x,
            g=lambda x, p: Bj,
            u_min=u_min,
            u_max=u_max,
            params=params,
            n=A.shape[0],
            m=B.shape[1],
        )
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "_zoh_cache", {})
        object.__setattr__(self, "_phi1", phi1_range(A))  # (terms, largest dt the series is exact for)

    def discretize(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(Ad, Bd)`` with ``x⁺ = Ad x + Bd u`` exactly for a zero-order hold of ``dt``."""
        key = float(dt)
        if key not in self._zoh_cache:
            self._zoh_cache[key] = zoh_matrices(self.A, self.B, key)
        return self._zoh_cache[key]

    def _how(self, dt) -> str:
        """How to discretise for this ``dt``: ``"table"`` (a number: :meth:`discretize`'s cache),
        ``"exponential"`` or ``"series"`` (a traced ``dt``: see :func:`~rta_service.zoh.exponential_for_traced_dt`)."""
        if isinstance(dt, (int, float, np.floating)):
            return "table"
        return "exponential" if exponential_for_traced_dt(self._phi1[1]) else "series"

    def _matrices(self, dt, how: str):
        if how == "table":
            Ad, Bd = self.discretize(float(dt))
            return jnp.asarray(Ad), jnp.asarray(Bd)
        if how == "exponential":
            return zoh_exponential(self.A, self.B, dt)
        return phi1_matrices(self.A, self.B, dt, self._phi1[0])

    def step(self, x, u, dt, p=None):
        how = self._how(dt)
        if how == "series":  # no matrices: the series applied to ẋ by matrix-vector products
            return phi1_step(self.A, self.B, x, u, dt, self._phi1[0])
        Ad, Bd = self._matrices(dt, how)
        return Ad @ x + Bd @ u

    def rollout(self, x0, backup, c0, horizon_steps: int, dt, p=None) -> Trajectory:
        Ad, Bd = self._matrices(dt, self._how(dt))
        return rollout_with(lambda x, u, dt, p: Ad @ x + Bd @ u, self, x0, backup, c0, horizon_steps, dt, p)
