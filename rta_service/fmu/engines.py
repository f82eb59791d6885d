"""The two rollout engines of :class:`~rta_service.fmu.FMUPropagator`: the per-step loop, in Python or in XLA.

Both run inside the propagator's *session* (``FMUPropagator._session``:
place the FMU at ``x0``, run the loop, undo it; see the propagator's module
docstring) and make the same FMI calls with the same control values, so their
trajectories are bit-identical:

- :func:`python_rollout`: a Python loop, one jitted backup call
  (:func:`rollout_stepper`) and one :meth:`FMUInstance.step
  <rta_service.fmu.instance.FMUInstance.step>` per step;
- :func:`xla_rollout`: the whole loop as one jitted ``lax.scan`` whose body
  calls the FMU through an XLA FFI custom call (:mod:`.xla_rollout`).

What an FMI call reported as OK is checked all the same, once per
trajectory and alike in both engines (:func:`raise_nonfinite`): a
non-finite state, or a state after a non-finite command, fails the rollout
there (:class:`~rta_service.fmu.errors.FMUNonFiniteError`) and nothing from
that row on is trusted.

Compiled backup code lives in the one cache shared with every host-side
propagator (:func:`rta_service.propagators.backup_cache`): keyed on the
backup object, weakly where it can be, and the compiled code holds the backup
through a weak proxy only. The keys here are tuples tagged ``"fmu-python"`` /
``"fmu-xla"`` (``jitted_backup`` uses ``"jit"``), so nothing collides.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from rta_service.propagators import Trajectory, backup_cache, weak_callable

from . import xla_rollout as _xla
from .errors import FMUCallError, FMUError, FMUNonFiniteError
from .instance import FMUInstance

Session = Callable[[np.ndarray, float, Any, Callable[[float, int, float], None]], bool]


# ------------------------------------------------------ compiled backups ---
def _bounds_key(lo, hi):
    return None if lo is None else (lo.tobytes(), hi.tobytes())


def rollout_stepper(backup, stateless: bool, lo: np.ndarray | None, hi: np.ndarray | None) -> Callable:
    """The jitted per-step backup call of a Python rollout: ``(x, c, p) -> u`` (stateless) or ``(u, c')``.

    Clipping to ``[lo, hi]`` happens inside the jitted call, with the bounds
    compiled in as constants, and a stateless backup returns ``u`` alone:
    each saves host work or an argument transfer on every rollout step.
    """
    per = backup_cache(backup)
    clip = lo is not None
    key = ("fmu-python", bool(stateless), _bounds_key(lo, hi))
    fn = per.get(key)
    if fn is None:
        import jax
        import jax.numpy as jnp

        call = weak_callable(backup)  # the cache entry must not keep its own key alive

        def core(x, c, p):
            u, c2 = call(x, c, p)
            if clip:
                u = jnp.minimum(jnp.maximum(u, lo), hi)
            return u if stateless else (u, c2)

        fn = per[key] = jax.jit(core)
    return fn


def xla_program(backup, stateless: bool, lo, hi, H: int, n: int, m: int) -> Callable:
    """The jitted XLA-engine rollout for one backup, bounds, horizon and shape (cached per backup)."""
    per = backup_cache(backup)
    key = ("fmu-xla", bool(stateless), _bounds_key(lo, hi), int(H), int(n), int(m))
    fn = per.get(key)
    if fn is None:
        fn = per[key] = _xla.make_program(weak_callable(backup), stateless, lo, hi, H, n, m)
    return fn


# ------------------------------------------------------------- pytrees ---
def to_device_tree(p):
    """Convert the leaves of ``p`` once per call (not once per step)."""
    if p is None:
        return None
    try:
        import jax
        import jax.numpy as jnp

        return jax.tree_util.tree_map(jnp.asarray, p)
    except Exception:
        return p


def stack_trees(trees: list):
    """Stack a list of equally shaped pytrees leaf by leaf (numpy)."""
    import jax

    leaves0, treedef = jax.tree_util.tree_flatten(trees[0])
    if not leaves0:
        return trees[0]
    cols = [jax.tree_util.tree_leaves(t) for t in trees]
    stacked = [np.stack([np.asarray(c[i]) for c in cols]) for i in range(len(leaves0))]
    return jax.tree_util.tree_unflatten(treedef, stacked)


# ------------------------------------------------- the FMU's word checked ---
def first_nonfinite(xs: np.ndarray, us: np.ndarray, steps: int) -> int | None:
    """The first trajectory row not to be trusted among the first ``steps`` steps: a non-finite state
    ``xs[j]`` (j >= 1) or the state after a non-finite command ``us[j-1]``; ``None`` when all are finite."""
    if steps <= 0:
        return None
    bad_x = ~np.isfinite(xs[1 : steps + 1]).all(axis=1)
    bad_u = ~np.isfinite(us[:steps]).all(axis=1) if us.shape[1] else np.zeros(steps, bool)
    bad = np.flatnonzero(bad_x | bad_u)
    return None if bad.size == 0 else int(bad[0]) + 1


def raise_nonfinite(inst: FMUInstance, xs, us, steps: int, bad: dict) -> None:
    """Raise :class:`FMUNonFiniteError` when a state (or a command) of the first ``steps`` steps of a
    rollout is not finite: the FMU said OK, but what it returned is not a trajectory. Records the
    first untrusted row in ``bad["row"]``."""
    j = first_nonfinite(xs, us, steps)
    if j is None:
        return
    bad["row"] = j
    api = inst.api
    if us.shape[1] and not np.isfinite(us[j - 1]).all():
        raise FMUNonFiniteError(
            f"non-finite backup command {us[j - 1].tolist()} at step {j - 1} accepted with an OK status; "
            "the state after it is not trusted", api.SET)
    vals = ", ".join(f"{nm}={v!r}" for nm, v in zip(inst.state_names, xs[j].tolist()))
    raise FMUNonFiniteError(f"{api.GET} returned a non-finite state with an OK status at step {j - 1} "
                            f"({vals})", api.GET)


# ---------------------------------------------------------- the engines ---
def rollout(engine: str, session: Session, inst: FMUInstance, x0, backup, c0, H: int, dt, p, lo, hi) -> Trajectory:
    """``FMUPropagator.rollout`` from a finite ``x0`` on ``engine`` (``"xla"`` or ``"python"``), commands
    clipped to ``[lo, hi]`` (``None``: not clipped)."""
    import jax

    pd = to_device_tree(p)
    stateless = not jax.tree_util.tree_leaves(c0)
    if engine == "xla":
        return xla_rollout(session, inst, x0, backup, c0, H, dt, p, pd, stateless, lo, hi)
    bk = rollout_stepper(backup, stateless, lo, hi)

    if stateless:

        def control(k, x, c):
            return np.asarray(bk(x, c, pd)), c

    else:

        def control(k, x, c):
            u, c2 = bk(x, c, pd)
            return np.asarray(u), c2

    xs, cs, us, ok = python_rollout(session, inst, x0, H, dt, p, control, c0)
    return Trajectory(xs=xs, cs=stack_trees(cs), us=us, ok=bool(ok))


def python_rollout(session: Session, inst: FMUInstance, x0, H: int, dt: float, p,
                   control: Callable[[int, np.ndarray, Any], tuple[np.ndarray, Any]], c0):
    """The Python rollout loop (``FMUPropagator.step`` and ``rollout_engine="python"``).

    ``control(k, x, c) -> (u, c')`` gives each step's command. Returns
    ``(xs, cs_list, us, ok)``; after a failure ``xs``/``us`` are NaN from the
    failed (or first untrusted) row on and ``cs`` holds its last value.
    """
    n, m = inst.n, inst.m
    x0 = np.asarray(x0, dtype=np.float64).reshape(n)
    xs = np.full((H + 1, n), np.nan)
    us = np.full((H, m), np.nan)
    xs[0] = x0
    cs = [c0]
    bad: dict[str, int] = {}

    def loop(t, nsub, h):
        bu, bx = inst.input_buf, inst.state_buf
        c = c0
        x = x0
        k = 0
        try:
            for k in range(H):
                u, c = control(k, x, c)
                bu[:] = u
                us[k] = bu
                cs.append(c)
                t = inst.step(t, nsub, h, check_finite=False)  # checked below, for the whole trajectory
                xs[k + 1] = bx
                x = xs[k + 1]
        except FMUCallError:  # a non-finite state or command before the failing call is the first failure
            raise_nonfinite(inst, xs, us, k, bad)
            raise
        raise_nonfinite(inst, xs, us, H, bad)

    ok = session(x0, dt, p, loop)
    if "row" in bad:
        j = bad["row"]
        xs[j:] = np.nan
        us[j:] = np.nan
        del cs[j + 1 :]
    while len(cs) < H + 1:
        cs.append(cs[-1])
    return xs, cs, us, ok


def xla_rollout(session: Session, inst: FMUInstance, x0, backup, c0, H: int, dt, p, pd, stateless: bool,
                lo, hi) -> Trajectory:
    """The XLA engine: the whole per-step loop as one jitted ``lax.scan`` (see :mod:`.xla_rollout`)."""
    import jax

    if not jax.config.read("jax_enable_x64"):  # the pointers are 64-bit operands
        raise FMUError("the XLA rollout engine needs jax_enable_x64 (rta_service enables it on import)")
    x0 = np.asarray(x0, dtype=np.float64).reshape(inst.n)
    prog = xla_program(backup, stateless, lo, hi, H, inst.n, inst.m)
    out = {}
    bad: dict[str, int] = {}

    def loop(t, nsub, h):
        api = inst.api
        ptrs = np.array(
            [inst.comp or 0, _xla.fn_address(api.raw_set), _xla.fn_address(api.raw_step), _xla.fn_address(api.raw_get)],
            dtype=np.uint64,
        )
        cfg = np.array([api.major, nsub], dtype=np.int64)
        res = prog(x0, c0, pd, np.array([t, t]), np.float64(h), ptrs, cfg, inst.vr_u_np, inst.vr_x_np)
        st = _xla.status_vector(res[4])
        out["res"] = res
        steps = H
        if st[0]:
            if st[3]:  # FMI 3: terminateSimulation / early return, logged as the Python adapter does
                inst.log.append((2, api.stop_message(st[3] == 1, float(np.asarray(res[3])[1]))))
            # The handler's clock stopped at the failing call: steps before it completed.
            done = int(round((float(np.asarray(res[3])[0]) - t) / h)) if h > 0 else 0
            steps = max(0, min(H, done // max(1, nsub) - (1 if int(st[1]) == 3 else 0)))
        raise_nonfinite(inst, np.asarray(res[0]), np.asarray(res[1]), steps, bad)
        if st[0]:
            fn = {1: api.SET, 2: api.STEP, 3: api.GET}[int(st[1])]
            raise FMUCallError(fn, int(st[2]), inst.log_tail())

    ok = session(x0, dt, p, loop)
    res = out.get("res")
    if res is None:  # placing x0 failed: nothing was stepped
        xs = np.full((H + 1, inst.n), np.nan)
        xs[0] = x0
        us = np.full((H, inst.m), np.nan)
        cs = stack_trees([c0] * (H + 1))
    else:
        xs, us = np.array(res[0]), np.array(res[1])
        cs = c0 if stateless else res[2]
        if not stateless:
            cs = jax.tree_util.tree_map(np.array, cs)
        if "row" in bad:  # as the Python loop leaves it: nothing trusted from the first bad row on
            j = bad["row"]
            xs[j:] = np.nan
            us[j:] = np.nan
            if not stateless:
                def hold(a, j=j):
                    a[j + 1 :] = a[j]
                    return a

                cs = jax.tree_util.tree_map(hold, cs)
    return Trajectory(xs=xs, cs=cs, us=us, ok=bool(ok))
