"""The exact zero-order hold of a linear model ``ẋ = A x + B u``, for a fixed and for a traced ``dt``.

Holding ``u`` for ``dt`` gives ``x⁺ = Ad x + Bd u`` with ``Ad = e^(A dt)``,
``Bd = ∫₀^dt e^(A s) ds B``. Two ways to compute them, each written once here
and used by :class:`~rta_service.LinearSystem`:

- :func:`zoh_exponential`: the exponential of the augmented matrix
  ``[[A, B], [0, 0]]·dt``, exact for every ``dt``. Eagerly once per fixed
  ``dt`` (:func:`zoh_matrices`, cached by the system), or in the graph
  for a traced ``dt`` beyond the series' range;
- the ``φ1`` series, ``Ad = I + dt·φ1(A dt)·A``, ``Bd = dt·φ1(A dt)·B`` with
  ``φ1(X) = Σ X^k / (k+1)!`` summed by Horner's rule (:func:`phi1_times`):
  a few small products that fuse, for a ``dt`` that is a traced input (the
  object form passes the control period in, so a jittering period does not
  recompile). It is truncated where its tail is below float64 rounding
  (:func:`phi1_range`).

Which one a traced ``dt`` gets is decided while the program is traced
(:class:`traced_dt`, :func:`exponential_for_traced_dt`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

import rta_service._x64  # noqa: F401


# ------------------------------------------------------ the exponential ---
def zoh_exponential(A, B, dt):
    """``(Ad, Bd)`` from the exponential of the augmented matrix (traceable; ``dt`` may be traced)."""
    n, m = B.shape
    M = jnp.zeros((n + m, n + m)).at[:n, :n].set(A).at[:n, n:].set(B)
    E = jax.scipy.linalg.expm(M * dt)
    return E[:n, :n], E[:n, n:]


def zoh_matrices(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Ad, Bd)`` for a fixed ``dt``, as numpy arrays (:func:`zoh_exponential`, computed now)."""
    with jax.ensure_compile_time_eval():  # may be first called while tracing: compute eagerly
        Ad, Bd = zoh_exponential(A, B, float(dt))
        return np.asarray(Ad), np.asarray(Bd)


# ------------------------------------------------------- the φ1 series ---
PHI_TERMS = 12  # powers of A·dt in the series for a traced dt
PHI_TOL = 2.0**-56  # its truncation bound: below float64 rounding


def phi1_range(A: np.ndarray, terms: int = PHI_TERMS, tol: float = PHI_TOL) -> tuple[int, float]:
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


def phi1_times(A, w, dt, q: int):
    """``φ1(A·dt)·w`` through ``(A·dt)^q``, by Horner's rule (``w`` a vector or a matrix)."""
    y = w
    for k in range(q, 0, -1):
        y = w + (dt / (k + 1)) * (A @ y)
    return y


def phi1_matrices(A: np.ndarray, B: np.ndarray, dt, q: int):
    """``(Ad, Bd) = (I + dt·φ1(A dt)·A, dt·φ1(A dt)·B)`` for a traced ``dt`` (exact within :func:`phi1_range`)."""
    dt = jnp.asarray(dt, jnp.float64)
    A, B, eye = jnp.asarray(A), jnp.asarray(B), jnp.eye(A.shape[0])
    P = phi1_times(A, eye, dt, q)
    return eye + dt * (P @ A), dt * (P @ B)


def phi1_step(A: np.ndarray, B: np.ndarray, x, u, dt, q: int):
    """``x + dt·φ1(A dt)·(A x + B u)``: the same step as :func:`phi1_matrices` gives, by matrix-vector
    products only (they fuse into few kernels)."""
    dt = jnp.asarray(dt, jnp.float64)
    x, u = jnp.asarray(x, jnp.float64), jnp.asarray(u, jnp.float64)
    A, B = jnp.asarray(A), jnp.asarray(B)
    return x + dt * phi1_times(A, A @ x + B @ u, dt, q)


# ------------------------------------------- which one a traced dt gets ---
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


def exponential_for_traced_dt(series_dt_max: float) -> bool:
    """For a traced ``dt``: whether to take the exponential rather than a series exact up to ``series_dt_max``.

    Inside the object form's programs (:class:`traced_dt`) the series' range is reported and the
    exponential is used only beyond it. Anywhere else (a user's own jit with a traced ``dt``) nothing
    checks the range, so the series is used only where it has none (a nilpotent ``A``: integrators).
    """
    if _DT_TRACES:
        _DT_TRACES[-1]["limit"] = min(_DT_TRACES[-1]["limit"], series_dt_max)
        return _DT_TRACES[-1]["exact"]
    return not math.isinf(series_dt_max)
