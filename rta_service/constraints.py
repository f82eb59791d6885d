"""Safety constraints ``h(x, p) ≥ 0``, strengthening functions, HOCBF chains and direct QP rows."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import rta_service._x64  # noqa: F401
from rta_service.passed_checks import PassedChecks, value_key

ScalarFn = Callable[[jax.Array, Any], jax.Array]


@dataclass(frozen=True)
class PolynomialAlpha:
    """The strengthening function ``α(h) = c1·h + c3·h³`` (class-K for c1, c3 ≥ 0)."""

    c1: float
    c3: float = 0.0

    def __post_init__(self):
        if self.c1 < 0 or self.c3 < 0 or (self.c1 == 0 and self.c3 == 0):
            raise ValueError(f"PolynomialAlpha needs c1, c3 >= 0, not both zero (got c1={self.c1}, c3={self.c3})")

    def __call__(self, h):
        return self.c1 * h + self.c3 * h**3


def as_alpha(alpha, what: str) -> Callable[[jax.Array], jax.Array]:
    """Accept a callable, a ``PolynomialAlpha``, a number (linear gain) or a ``(c1, c3)`` pair."""
    if isinstance(alpha, (int, float)):
        alpha = PolynomialAlpha(float(alpha))
    elif isinstance(alpha, tuple) and len(alpha) == 2:
        alpha = PolynomialAlpha(float(alpha[0]), float(alpha[1]))
    if not callable(alpha):
        raise TypeError(f"{what}: a strengthening function must be callable, a number or (c1, c3); got {alpha!r}")
    _check_class_k(alpha, what)
    return alpha


def _check_class_k(alpha, what: str) -> None:
    """Fail early on strengthening functions that are not zero at zero or not monotone."""
    grid = np.concatenate([-np.logspace(-3, 2, 12)[::-1], [0.0], np.logspace(-3, 2, 12)])
    try:
        vals = np.asarray(jax.vmap(alpha)(jnp.asarray(grid)), dtype=np.float64)
    except Exception as exc:  # noqa: BLE001
        raise TypeError(f"{what}: the strengthening function must accept a JAX scalar ({exc})") from exc
    if vals.shape != grid.shape:
        raise ValueError(f"{what}: the strengthening function must map a scalar to a scalar")
    if abs(vals[12]) > 1e-12:
        raise ValueError(f"{what}: a strengthening function must satisfy α(0) = 0, got α(0) = {vals[12]}")
    finite = np.isfinite(vals)
    if np.any(np.diff(vals[finite]) < -1e-12):
        raise ValueError(f"{what}: a strengthening function must be non-decreasing")


@dataclass(frozen=True, eq=False)
class Constraint:
    """A safety constraint, satisfied when ``h(x, p) ≥ 0``.

    Args:
        name: unique label, used in reports and to enable/disable it.
        h: the barrier function ``h(x, p) -> scalar`` (pure JAX). For
            explicit methods it should describe a control-invariant set; the
            implicit methods evaluate it along backup trajectories.
        alpha: strengthening function for the barrier row
            ``∇h·(f + g u) + α(h) ≥ 0``: a callable, ``PolynomialAlpha``, a
            number (linear gain) or ``(c1, c3)``.
        phi: monitoring function φ (the allowable set, for reports and
            plots). Defaults to ``h``.
        recovery_alpha: strengthening used when the constraint value is
            negative (outside the safe set), e.g. a steeper linear gain to
            drive the state back. Defaults to ``alpha``.
        relative_degree: ``r > 1`` builds a high-order CBF chain
            ``ψ0 = h``, ``ψk = ∇ψk-1·f + αk(ψk-1)`` by autodiff; the QP row is
            built from ``ψr-1``.
        alphas: one strengthening function per order ``1..r`` for HOCBFs
            (defaults to ``alpha`` for every order).
        slack_weight: makes the constraint soft: a slack ``s ≥ 0`` is added
            to its row with cost ``slack_weight·s²``. Larger weights mean
            higher priority. ``None`` (default) means hard.
        enabled: initial enable state; filters can switch it at run time.
        row: optional custom barrier row ``row(x, p) -> (a, b)`` meaning
            ``a·u ≥ b``, used by explicit ASIF instead of the autodiff row
            (``h`` and φ are still evaluated and reported). For example a
            multi-agent constraint whose agents share responsibility: each
            agent's filter enforces only its own part of ``ḣ + α(h) ≥ 0``.
    """

    name: str
    h: ScalarFn
    alpha: Any = 1.0
    phi: ScalarFn | None = None
    recovery_alpha: Any = None
    relative_degree: int = 1
    alphas: Sequence[Any] | None = None
    slack_weight: float | None = None
    enabled: bool = True
    row: Callable | None = None
    _chain: tuple = field(init=False, repr=False)
    _recovery: Callable = field(init=False, repr=False)

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError("a Constraint needs a non-empty string name")
        if not callable(self.h):
            raise TypeError(f"constraint {self.name!r}: h must be callable h(x, p) -> scalar")
        r = int(self.relative_degree)
        if r < 1:
            raise ValueError(f"constraint {self.name!r}: relative_degree must be >= 1, got {r}")
        if self.alphas is not None:
            if len(self.alphas) != r:
                raise ValueError(
                    f"constraint {self.name!r}: relative_degree={r} needs {r} strengthening functions in alphas, got {len(self.alphas)}"
                )
            chain = tuple(as_alpha(a, f"constraint {self.name!r} alphas[{k}]") for k, a in enumerate(self.alphas))
        else:
            a = as_alpha(self.alpha, f"constraint {self.name!r} alpha")
            chain = (a,) * r
        if self.slack_weight is not None and not self.slack_weight > 0:
            raise ValueError(f"constraint {self.name!r}: slack_weight must be > 0, got {self.slack_weight}")
        object.__setattr__(self, "_chain", chain)
        rec = chain[-1] if self.recovery_alpha is None else as_alpha(self.recovery_alpha, f"constraint {self.name!r} recovery_alpha")
        object.__setattr__(self, "_recovery", rec)

    @property
    def soft(self) -> bool:
        return self.slack_weight is not None

    # -- evaluation (pure JAX) ----------------------------------------------
    def value(self, x, p):
        return jnp.asarray(self.h(x, p), jnp.float64)

    def monitor(self, x, p):
        fn = self.phi if self.phi is not None else self.h
        return jnp.asarray(fn(x, p), jnp.float64)

    def psi(self, system, p) -> ScalarFn:
        """``ψr-1(x)`` of the HOCBF chain (``h`` itself for relative degree 1)."""
        psi = lambda x: self.value(x, p)  # noqa: E731
        for k in range(self.relative_degree - 1):
            psi = _next_psi(psi, self._chain[k], system, p)
        return psi

    def strengthen(self, psi_value):
        """The final-order strengthening, switching to the recovery function when ψ < 0."""
        return jnp.where(psi_value >= 0, self._chain[-1](psi_value), self._recovery(psi_value))

    def barrier_row(self, system, x, p):
        """Row ``(a, b)`` of the barrier condition ``a·u ≥ b`` at ``x``.

        ``a = ∇ψ·g(x)``, ``b = −(∇ψ·f(x) + α(ψ))`` with ``ψ = ψr-1``
        (or the custom ``row``).
        """
        a, b, _, _ = self.row_and_values(system, x, p, system.f(x, p), system.g(x, p))
        return a, b

    def row_and_values(self, system, x, p, fx, gx):
        """``(a, b, h, φ)`` at ``x`` given ``f(x)``, ``g(x)``: the row and the reported values.

        Shares work between them: for relative degree 1 the row's ψ is h, and
        φ defaults to h.
        """
        if self.row is not None:
            a, b = self.row(x, p)
            a, b = jnp.asarray(a, jnp.float64), jnp.asarray(b, jnp.float64)
            h = self.value(x, p)
        else:
            psi_val, grad = jax.value_and_grad(self.psi(system, p))(x)
            lf, a = lie_derivatives(grad, fx, gx)
            b = -(lf + self.strengthen(psi_val))
            h = psi_val if self.relative_degree == 1 else self.value(x, p)
        phi = h if self.phi is None else self.monitor(x, p)
        return a, b, h, phi

    # -- checks ----------------------------------------------------------
    def check_relative_degree(self, system, p, probes) -> None:
        """Raise when the declared relative degree is wrong at the probe states.

        For ``k < r−1`` the chain needs ``L_g ψk = 0``; if ``L_g ψk ≠ 0`` the
        control enters earlier than declared and the HOCBF would ignore it.
        And ``L_g ψr-1`` must not be zero at every probe while a higher Lie
        derivative depends on ``u``: the control enters later than declared, the
        row would read ``0·u ≥ b`` and the filter could never act (constraints
        with a custom ``row`` are exempt from this one: their row is given).
        ``L_g ψr-1 = 0`` at some states only (e.g. ``h = 2(10 − p) − v|v|`` at
        ``v = 0``) is fine. Probe states where the derivatives are not finite
        are skipped; if none is left, the error asks for ``probe_states``.

        A pass is remembered while this constraint and ``system`` live, for the
        same ``p``, probe states and relative degree (:data:`RELATIVE_DEGREE_PASSES`),
        so rebuilding a filter from them skips the probes; a refusal is not.
        """
        if self.row is not None and self.relative_degree == 1:
            return  # the row is given and there is no chain to check
        X = np.stack([np.asarray(x, dtype=np.float64).reshape(-1) for x in probes])
        key = (int(self.relative_degree), value_key(p), value_key(X))
        if any(k is None for k in key):  # a value the key cannot capture: check every time
            key = None
        RELATIVE_DEGREE_PASSES.run(self, system, key, lambda: self._probe_relative_degree(system, p, X))

    def _probe_relative_degree(self, system, p, X: np.ndarray) -> None:
        """:meth:`check_relative_degree` itself, at the probe states ``X`` (rows)."""
        r = self.relative_degree
        X = jnp.asarray(X)
        G = _at_probes(lambda x: system.g(x, p), X)
        with np.errstate(invalid="ignore", over="ignore"):
            scale = 1.0 + np.max(np.abs(G.reshape(len(X), -1)), axis=1)
        tol = 1e-9 * scale
        usable = np.isfinite(scale)

        def lie_g(psi):
            def at(x):
                val, grad = jax.value_and_grad(psi)(x)
                return jnp.concatenate([jnp.reshape(val, 1), grad @ system.g(x, p)])

            out = _at_probes(at, X).reshape(len(X), -1)
            lg = out[:, 1:]
            fin = np.all(np.isfinite(out), axis=1)  # ψ and L_g ψ finite
            with np.errstate(invalid="ignore"):
                nonzero = fin & (np.max(np.abs(np.where(np.isfinite(lg), lg, 0.0)), axis=1) > tol)
            return lg, fin, nonzero

        psi = lambda x: self.value(x, p)  # noqa: E731
        for k in range(r):
            lg, fin, nonzero = lie_g(psi)
            if k < r - 1 and np.any(nonzero & usable):
                i = int(np.flatnonzero(nonzero & usable)[0])
                raise ValueError(
                    f"constraint {self.name!r}: declared relative_degree={r}, but L_g ψ{k} = {lg[i]} ≠ 0 at probe "
                    f"state {np.asarray(X[i])}; the control already enters at order {k + 1}. "
                    f"Use relative_degree={k + 1}."
                )
            usable = usable & fin
            if k < r - 1:
                psi = _next_psi(psi, self._chain[k], system, p)
        if not np.any(usable):
            raise ValueError(
                f"constraint {self.name!r}: the Lie derivatives of its HOCBF chain are not finite at any probe "
                f"state, so its relative_degree={r} cannot be checked; pass probe_states= (states where h and "
                f"its derivatives are finite, e.g. inside the region it is meant for)"
            )
        if self.row is not None or np.any(nonzero & usable):
            return
        # L_g ψr-1 = 0 at every usable probe: does the control enter at a higher order?
        for j in range(r, min(system.n, r + _MAX_EXTRA_ORDERS)):
            psi = _next_psi(psi, self._chain[min(j - 1, r - 1)], system, p)
            lg, fin, nonzero = lie_g(psi)
            if np.any(nonzero & usable):
                i = int(np.flatnonzero(nonzero & usable)[0])
                raise ValueError(
                    f"constraint {self.name!r}: declared relative_degree={r}, but L_g ψ{r - 1} = 0 at every probe "
                    f"state while L_g ψ{j} = {lg[i]} ≠ 0 at probe state {np.asarray(X[i])}: the control enters at "
                    f"order {j + 1}, and the barrier row 0·u ≥ b could never act; use relative_degree={j + 1}."
                )

# Orders beyond the declared relative degree searched for the control (see check_relative_degree).
_MAX_EXTRA_ORDERS = 3

# The relative-degree checks that passed, per (constraint, system): builds of the same pair skip them.
RELATIVE_DEGREE_PASSES = PassedChecks()


def _at_probes(fn, X):
    """``fn`` at each probe state (rows of ``X``), as a numpy array: one batched evaluation where it vmaps."""
    try:  # compiled: op-by-op dispatch of nested gradients costs several times the compile
        return np.asarray(jax.jit(jax.vmap(fn))(X))
    except Exception:  # noqa: BLE001 - a user function that does not vmap: one probe at a time
        return np.stack([np.asarray(fn(x)) for x in X])


# XLA's CPU runtime runs a program inline only when every buffer in it is at most
# 512 bytes; anything larger goes through its thread pool, which costs several times
# the arithmetic of filters this small.
_INLINE_DOUBLES = 64


def lie_derivatives(grad, fx, gx):
    """``(∇ψ·f(x), ∇ψ·g(x))``, in whichever form runs fastest for the sizes.

    When ``[f g]`` fits one small buffer, one product with it (one kernel per
    constraint instead of ``m + 1``). Otherwise ``f`` and each column of ``g``
    separately: slicing a constant ``g`` (linear and control-affine models
    with fixed input matrices) lets XLA fold it into one small constant per
    column instead of one ``(n, m)`` buffer over the inline limit.
    """
    n, m = gx.shape[-2], gx.shape[-1]
    if n * (m + 1) <= _INLINE_DOUBLES:
        lv = grad @ jnp.concatenate([fx[:, None], gx], axis=1)
        return lv[0], lv[1:]
    return grad @ fx, lie_derivative_g(grad, gx)


def lie_derivative_g(grad, gx):
    """``∇ψ·g(x)``, one column at a time for narrow ``g`` (see :func:`lie_derivatives`)."""
    m = gx.shape[-1]
    if m > 8:
        return grad @ gx
    return jnp.stack([grad @ gx[:, j] for j in range(m)])


def _next_psi(psi, alpha, system, p):
    def nxt(x):
        val, grad = jax.value_and_grad(psi)(x)
        return grad @ system.f(x, p) + alpha(val)

    return nxt


@dataclass(frozen=True, eq=False)
class InequalityRow:
    """A direct QP row ``a(x, p)·u ≥ b(x, p)`` (e.g. a thrust cone or a rate limit).

    Args:
        name: label used in reports.
        a: ``a(x, p) -> (m,)``.
        b: ``b(x, p) -> scalar``.
    """

    name: str
    a: Callable[[jax.Array, Any], jax.Array]
    b: Callable[[jax.Array, Any], jax.Array]

    def row(self, x, p):
        return jnp.asarray(self.a(x, p), jnp.float64), jnp.asarray(self.b(x, p), jnp.float64)


def unique_names(items, what: str) -> tuple[str, ...]:
    names = tuple(c.name for c in items)
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"{what} names must be unique; duplicated: {dup}")
    return names
