"""Control-affine plant models ``ẋ = f(x, p) + g(x, p) u`` and their propagators."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

import rta_service._x64  # noqa: F401
from rta_service.propagators import Trajectory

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


def rk4_step(system, x, u, dt, p, substeps: int):
    """Classical RK4 over ``substeps`` equal sub-intervals with ``u`` held constant."""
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
    """Roll ``backup`` forward with any JAX ``step(x, u, dt, p)``; controls are clipped to the bounds."""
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


def _zoh_matrices(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation via the augmented matrix exponential."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    with jax.ensure_compile_time_eval():  # may be first called while tracing: compute eagerly
        E = np.asarray(jax.scipy.linalg.expm(jnp.asarray(M * dt)))
    return E[:n, :n], E[:n, n:]


# Programs that take dt as a traced input collect here, while they are traced, the largest dt
# their LinearSystems' series are exact for ("limit"), and say whether to take the matrix
# exponential instead ("exact"): see ``traced_dt``.
_DT_TRACES: list[dict] = []


class traced_dt:
    """Context for tracing a program whose ``dt`` is an input: ``with traced_dt(exact) as t: ...``.

    Afterwards ``t["limit"]`` is the largest ``dt`` the program is exact for (``inf`` when no
    LinearSystem saw a traced ``dt``); with ``exact=True`` LinearSystems take the matrix
    exponential in the graph, exact for every ``dt``.
    """

    def __init__(self, exact: bool = False):
        self.state = {"limit": math.inf, "exact": bool(exact)}

    def __enter__(self) -> dict:
        _DT_TRACES.append(self.state)
        return self.state

    def __exit__(self, *exc) -> None:
        _DT_TRACES.remove(self.state)


_PHI_TERMS = 12  # powers of A·dt in the series for a traced dt
_PHI_TOL = 2.0**-56  # its truncation bound: below float64 rounding


def _phi1_range(A: np.ndarray, terms: int = _PHI_TERMS, tol: float = _PHI_TOL) -> tuple[int, float]:
    """``(q, dt_max)``: ``φ1(A·dt) = Σ_k (A·dt)^k / (k+1)!`` truncated after ``(A·dt)^q`` is exact to
    rounding for every ``0 < dt ≤ dt_max``.

    The tail after ``k = q`` is at most ``‖A^(q+1)‖ dt^(q+1) / (q+2)! · exp(‖A‖ dt)`` (1-norms); a
    nilpotent ``A`` (integrators) ends the series exactly, ``dt_max = inf``.
    """
    n = A.shape[0]
    power, norms = np.eye(n), []
    for k in range(1, terms + 2):
        power = power @ A
        norms.append(float(np.abs(power).sum(axis=0).max()))  # ‖A^k‖₁
        if norms[-1] == 0.0:
            return k - 1, math.inf
    q, a1, aq = terms, norms[0], norms[terms]

    def log_tail(dt):
        return math.log(aq) + (q + 1) * math.log(dt) - math.lgamma(q + 3) + a1 * dt

    lo, hi = 0.0, 1.0
    while log_tail(hi) <= math.log(tol) and hi < 1e300:
        lo, hi = hi, hi * 2.0
    if lo == 0.0:
        lo = hi
        while log_tail(lo) > math.log(tol) and lo > 1e-300:
            lo *= 0.5
        hi = 2.0 * lo
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if log_tail(mid) <= math.log(tol) else (lo, mid)
    return q, lo


class LinearSystem(ControlAffineSystem):
    """``ẋ = A x + B u`` with the exact zero-order-hold discretisation as its propagator.

    ``A`` and ``B`` are fixed numpy arrays (changing them means a new
    system); the discretisation for a given ``dt`` is computed once and
    cached, so ``step`` is a matrix-vector product. Inside jit with a traced
    ``dt`` (the object form passes the control period as an input, so a
    jittering period does not recompile) the same matrices come from
    ``Ad = I + dt·φ1(A·dt)·A``, ``Bd = dt·φ1(A·dt)·B`` with
    ``φ1(X) = Σ X^k/(k+1)!`` summed by Horner's rule over a few small matrix
    products, and ``step`` applies the same series to ``ẋ`` by matrix-vector
    products (they fuse into few kernels). The series is truncated where its
    tail is below float64 rounding for this ``A`` (every ``dt`` for a
    nilpotent ``A``); the object form, told that range while it traces
    (:class:`traced_dt`), runs a second program that takes the matrix
    exponential for a ``dt`` beyond it.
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
        object.__setattr__(self, "_phi1", _phi1_range(A))

    def discretize(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(Ad, Bd)`` with ``x⁺ = Ad x + Bd u`` exactly for a zero-order hold of ``dt``."""
        key = float(dt)
        if key not in self._zoh_cache:
            self._zoh_cache[key] = _zoh_matrices(self.A, self.B, key)
        return self._zoh_cache[key]

    @staticmethod
    def _static_dt(dt) -> bool:
        return isinstance(dt, (int, float, np.floating))

    def _expm_matrices(self, dt):
        n, m = self.B.shape  # the exponential of the augmented matrix, in the graph
        M = jnp.zeros((n + m, n + m)).at[:n, :n].set(self.A).at[:n, n:].set(self.B)
        E = jax.scipy.linalg.expm(M * dt)
        return E[:n, :n], E[:n, n:]

    def _traced_exact(self) -> bool:
        """For a traced dt: whether to take the exponential rather than the series. Inside the object
        form's programs (:class:`traced_dt`) the series' range is reported and the exponential is
        used only beyond it; anywhere else (a user's own jit with a traced dt) always."""
        if _DT_TRACES:
            _DT_TRACES[-1]["limit"] = min(_DT_TRACES[-1]["limit"], self._phi1[1])
            return _DT_TRACES[-1]["exact"]
        return True  # a traced dt outside the object form: nothing checks its range, so be exact

    def _matrices(self, dt):
        if self._static_dt(dt):
            Ad, Bd = self.discretize(float(dt))
            return jnp.asarray(Ad), jnp.asarray(Bd)
        if self._traced_exact():
            return self._expm_matrices(dt)
        dt = jnp.asarray(dt, jnp.float64)
        A, B, eye = jnp.asarray(self.A), jnp.asarray(self.B), jnp.eye(self.A.shape[0])
        P = eye  # Ad = I + dt·φ1(A dt)·A, Bd = dt·φ1(A dt)·B
        for k in range(self._phi1[0], 0, -1):
            P = eye + (dt / (k + 1)) * (A @ P)
        return eye + dt * (P @ A), dt * (P @ B)

    def step(self, x, u, dt, p=None):
        if self._static_dt(dt) or self._traced_exact():
            Ad, Bd = self._matrices(dt)
            return Ad @ x + Bd @ u
        dt = jnp.asarray(dt, jnp.float64)
        x, u = jnp.asarray(x, jnp.float64), jnp.asarray(u, jnp.float64)
        A, B = jnp.asarray(self.A), jnp.asarray(self.B)
        w = A @ x + B @ u  # x + dt·φ1(A dt)·ẋ: matrix-vector products only (they fuse)
        y = w
        for k in range(self._phi1[0], 0, -1):
            y = w + (dt / (k + 1)) * (A @ y)
        return x + dt * y

    def rollout(self, x0, backup, c0, horizon_steps: int, dt, p=None) -> Trajectory:
        Ad, Bd = self._matrices(dt)
        return rollout_with(lambda x, u, dt, p: Ad @ x + Bd @ u, self, x0, backup, c0, horizon_steps, dt, p)
