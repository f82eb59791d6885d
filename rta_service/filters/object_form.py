"""The pieces of the numpy-facing object form (``rta.filter``), which :class:`RTAFilter` and ``TeamFilter`` compose.

Per call the object form checks the host inputs, packs them with the filter
state into one float64 vector, runs one compiled program and reads one
vector back (:class:`~rta_service.filters.records.PackedLayout` says where
everything lies): feeding device outputs back in as inputs, and one transfer
per output, each cost microseconds. Here:

* input checks: a state, a command and a period checked on the host, with an
  ``InvalidInputError`` that says what is wrong;
* :class:`FlatState`: a filter state pytree as one flat float64 vector, and back;
* :func:`flat_step_fn` / :func:`flat_fallback_fn`: the functional core as a
  program on flat vectors, and the deferred fallback as a second one;
* :class:`Programs`: the compiled programs, and the one dispatch on ``dt``
  (one program for every period; the exact one beyond a series' range);
* :func:`with_fallback`: the deferred fallback's answer patched into an output.
"""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

import rta_service._x64  # noqa: F401
from rta_service import small
from rta_service.filters.records import InvalidInputError, PackedLayout
from rta_service.zoh import traced_dt

_F64 = np.dtype(np.float64)


# -- input checks (host) ------------------------------------------------------
def checked_vector(value, size: int, what: str, *, check_finite: bool = True) -> np.ndarray:
    """``value`` as a float64 vector of ``size``, or an ``InvalidInputError`` that says what is wrong."""
    if value.__class__ is np.ndarray and value.dtype is _F64:  # the common case, without a conversion call
        arr = value
    else:
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"{what} must be numeric, got {type(value).__name__}: {exc}") from exc
    if arr.shape != (size,):
        raise InvalidInputError(f"{what} must have shape ({size},), got {arr.shape}")
    if check_finite and any_nonfinite(arr):
        raise_if_nonfinite(arr, what)
    return arr


def any_nonfinite(arr: np.ndarray) -> bool:
    """Whether ``arr`` holds a NaN or inf."""
    # For short vectors a Python float sum is several times cheaper than isfinite().all(): it is
    # finite only when every entry is, and never warns (numpy's reductions warn on overflow). The
    # exact test runs when the sum is not finite, so huge finite values overflowing it still pass.
    if arr.size > 96:  # beyond this the list costs more than numpy's pass
        return not np.isfinite(arr).all()
    return not math.isfinite(sum(arr.tolist())) and not np.isfinite(arr).all()


def raise_if_nonfinite(arr: np.ndarray, what: str) -> None:
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise InvalidInputError(f"{what} contains NaN/inf at indices {bad.tolist()}")


def checked_dt(dt) -> float:
    """``dt`` as a positive finite float, or an ``InvalidInputError``."""
    try:
        dt = float(dt)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"dt must be a number, got {dt!r}") from exc
    if not (0.0 < dt < float("inf")):
        raise InvalidInputError(f"dt must be positive and finite, got {dt}")
    return dt


# -- the filter state as a flat vector ------------------------------------------
class FlatState:
    """A filter state pytree (the structure of ``example``) as one flat float64 vector, and back."""

    __slots__ = ("tree", "leaves", "size")

    def __init__(self, example):
        leaves, self.tree = jax.tree_util.tree_flatten(example)
        self.leaves = [(np.shape(a), np.asarray(a).dtype) for a in leaves]
        self.size = sum(int(np.prod(shape)) for shape, _ in self.leaves)

    @staticmethod
    def flatten(state) -> jax.Array:
        leaves = jax.tree_util.tree_leaves(state)
        if not leaves:
            return jnp.zeros(0)
        return jnp.concatenate([jnp.ravel(jnp.asarray(leaf)).astype(jnp.float64) for leaf in leaves])

    def unflatten(self, flat, xp=jnp):
        """The state pytree from its flat form (in the graph with ``xp=jnp``, numpy leaves with ``xp=np``)."""
        leaves, off = [], 0
        for shape, dtype in self.leaves:
            size = int(np.prod(shape))
            leaves.append(xp.reshape(flat[off : off + size], shape).astype(dtype))
            off += size
        return jax.tree_util.tree_unflatten(self.tree, leaves)


# -- the programs ---------------------------------------------------------------
def flat_step_fn(core: Callable, flat: FlatState, layout: PackedLayout, exact: bool, dt_range: list):
    """The unjitted object-form step ``(flat state, x, u_des, dt, p, *host) -> output`` (see :class:`PackedLayout`).

    ``core(state, x, u_des, dt, p, *host) -> (u, state', info)`` is the
    filter's functional core; ``host`` are arguments computed on the host
    before the call (an external simulator's trajectory). ``dt`` is a traced
    scalar: one program serves every control period. Tracing writes into
    ``dt_range[0]`` the largest ``dt`` the program is exact for (a
    ``LinearSystem`` discretises by a series with a range); ``exact=True``
    takes the matrix exponential instead, exact for every ``dt``.
    """

    def flat_step(flat_state, x, u_des, dt, p, *host):
        with traced_dt(exact) as traced:
            u, state, info = core(flat.unflatten(flat_state), x, u_des, dt, p, *host)
        if not exact:
            dt_range[0] = min(dt_range[0], traced["limit"])
        return layout.pack(flat.flatten(state), u, info)

    return small.unroll_small_reductions(flat_step)


def flat_fallback_fn(fallback_action: Callable, flat: FlatState, layout: PackedLayout):
    """The unjitted deferred fallback ``(flat state after the step, x, u_des, p) -> fallback vector``."""

    def flat_fallback(flat_state, x, u_des, p):
        u, state, mode = fallback_action(flat.unflatten(flat_state), x, p, u_des=u_des)
        # this program runs only for a failed decision: the fallback is an intervention whatever u is
        return layout.pack_fallback(flat.flatten(state), u, mode, jnp.bool_(True))

    return small.unroll_small_reductions(flat_fallback)


class Programs:
    """One filter's (or team's) compiled object-form programs, each built at its first use.

    ``compiled`` holds ``"step"`` (``dt`` an input: every period), ``"step_exact"`` (for a
    ``dt`` beyond ``dt_range[0]``, the range the ``"step"`` trace learnt) and ``"fallback"``
    (the deferred fallback). ``make_step(exact, dt_range)`` and ``make_fallback()`` return
    the jitted programs. Filters copied by ``with_params`` share one ``Programs``.
    """

    __slots__ = ("compiled", "dt_range", "_make_step", "_make_fallback")

    def __init__(self, make_step: Callable[[bool, list], Callable], make_fallback: Callable[[], Callable]):
        self.compiled: dict[str, Callable] = {}
        self.dt_range = [math.inf]  # the largest dt "step" is exact for (learnt as it is traced)
        self._make_step, self._make_fallback = make_step, make_fallback

    def step(self, exact: bool = False) -> Callable:
        key = "step_exact" if exact else "step"
        fn = self.compiled.get(key)
        if fn is None:
            fn = self.compiled[key] = self._make_step(exact, self.dt_range)
        return fn

    def fallback(self) -> Callable:
        fn = self.compiled.get("fallback")
        if fn is None:
            fn = self.compiled["fallback"] = self._make_fallback()
        return fn

    def run(self, dt: float, *args):
        """The step program's output for a period ``dt`` (the host float; the program reads the traced one)."""
        fn = self.compiled.get("step")
        if fn is not None and dt <= self.dt_range[0]:
            return fn(*args)
        out = self.step()(*args)  # its first call traces it, which sets the range
        if dt > self.dt_range[0]:  # beyond a LinearSystem series' range (rare): the exponential
            out = self.step(exact=True)(*args)
        return out


def with_fallback(programs: Programs, layout: PackedLayout, out: np.ndarray, inputs: np.ndarray, p) -> np.ndarray:
    """A copy of the output ``out`` with the deferred fallback's state and action (every row: a caller
    keeps the rows whose decision failed)."""
    fb = np.asarray(programs.fallback()(layout.fallback_inputs(inputs, out), p))
    patched = out.copy()
    layout.patch_fallback(patched, fb)
    return patched
