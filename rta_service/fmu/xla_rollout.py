"""The XLA rollout engine of :class:`~rta_service.fmu.FMUPropagator`: a whole rollout as one XLA program.

``FMUPropagator.rollout`` with ``rollout_engine="xla"`` runs ``jax.jit`` of a
``lax.scan`` over the horizon. Each scan step evaluates the backup controller
(clipped to the propagator's bounds, exactly as the Python loop's jitted
stepper does) and then calls the FMU through an XLA FFI custom call
(``rta_fmu_cosim_step``, C++ in ``fmu/_xla/rta_fmu_ffi.cc``): ``set-real(u)``,
``doStep`` x ``nsub``, ``get-real(state)``. The FMI version, the raw FMI
function pointers, the component pointer, the value references, the time and
the substep size are runtime operands, so re-instantiating an FMU (or loading
another one with the same dimensions) reuses the compiled program.

The handler carries a status vector through the scan (see the C++ source);
once a call has failed, later steps make no FMI call and produce NaN states,
so the trajectory ends exactly where the Python loop stops. Placing ``x0``
(rewind or reinit, live setters) and undoing the rollout stay in Python
(``FMUPropagator._session``).

The shared library is compiled on first use with the system C++ compiler
(:func:`rta_service.fmu.build.build_ffi_library`, cached by fingerprint) and
registered with XLA once per process.

Threads and the GIL: the handler runs on whichever thread executes the XLA
program (the calling thread with synchronous dispatch, which
``rta_service._x64`` configures; a worker thread otherwise). It makes no
Python call itself. An FMU's logger callback is a ctypes callback that takes
the GIL; jaxlib releases the GIL while it executes or waits for a program, so
an FMU that logs during ``doStep`` does not deadlock on either kind of thread
(``tests/test_fmu.py`` checks both dispatch modes).
"""

from __future__ import annotations

import ctypes
import threading
from typing import Any, Callable

import numpy as np

TARGET = "rta_fmu_cosim_step"
N_STATUS = 5  # failed, which call (1 set, 2 doStep, 3 get), that call's status, FMI 3 doStep reason, worst status

_lock = threading.Lock()
_state: tuple[str, Any] | None = None  # ("ok", library path) or ("error", reason)
_libs: list = []  # the loaded handler library, kept for the life of the process


def _load() -> tuple[str, Any]:
    try:
        import jax
        import jax.ffi

        from .build import build_ffi_library

        path = build_ffi_library()
        lib = ctypes.cdll.LoadLibrary(str(path))
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.RtaFmuCosimStep), platform="cpu")
    except Exception as exc:  # noqa: BLE001 - any failure means: use the Python loop
        return "error", f"{type(exc).__name__}: {exc}"
    _libs.append(lib)
    return "ok", path


def availability() -> tuple[bool, str]:
    """``(True, library path)`` when the engine can run, else ``(False, why)``; builds and registers once per process."""
    global _state
    with _lock:
        if _state is None:
            _state = _load()
        kind, info = _state
    return kind == "ok", str(info)


def fn_address(fn) -> int:
    """The address of a ctypes function object."""
    return ctypes.cast(fn, ctypes.c_void_p).value or 0


def make_program(backup, stateless: bool, lo, hi, H: int, n: int, m: int) -> Callable:
    """``jax.jit`` of the rollout program for one backup, bounds and shape, run on the CPU device.

    The program is ``(x0, c0, p, tt0, h, ptrs, cfg, vr_u, vr_x) -> (xs, us, cs, tt, st)``
    with ``xs (H+1, n)``, ``us (H, m)`` (NaN after a failed step), ``cs``
    stacked with ``cs[0] = c0`` (held at its last value after a failure),
    ``tt = [t, last successful time]`` and ``st`` the final status vector.
    """
    import jax
    import jax.numpy as jnp
    from jax import lax

    f64 = jnp.float64
    call = jax.ffi.ffi_call(
        TARGET,
        (jax.ShapeDtypeStruct((n,), f64), jax.ShapeDtypeStruct((2,), f64), jax.ShapeDtypeStruct((N_STATUS,), jnp.int32)),
        has_side_effect=True,
    )
    clip = lo is not None

    def program(x0, c0, p, tt0, h, ptrs, cfg, vr_u, vr_x):
        def body(carry, _):
            x, c, tt, st = carry
            u, c2 = backup(x, c, p)
            if clip:
                u = jnp.minimum(jnp.maximum(u, lo), hi)
            u = jnp.asarray(u, f64)  # as the Python loop's ``buffer[:] = u``: broadcast to (m,)
            u = jnp.broadcast_to(u.reshape(u.shape[-1:]) if u.ndim > 1 else u, (m,))
            failed = st[0] != 0
            x1, tt1, st1 = call(ptrs, cfg, vr_u, vr_x, tt, h, u, st)
            u_rec = jnp.where(failed, jnp.nan, u)
            if stateless:
                c1 = c
            else:
                c1 = jax.tree_util.tree_map(lambda a, b: jnp.where(failed, a, jnp.asarray(b, jnp.result_type(a))), c, c2)
            return (x1, c1, tt1, st1), (x1, u_rec, c1)

        x0 = jnp.asarray(x0, f64)
        init = (x0, c0, tt0, jnp.zeros((N_STATUS,), jnp.int32))
        (_, _, tt, st), (xs, us, cs) = lax.scan(body, init, None, length=H)
        xs = jnp.concatenate([x0[None], xs])
        cs = jax.tree_util.tree_map(lambda a0, a: jnp.concatenate([jnp.asarray(a0)[None].astype(a.dtype), a]), c0, cs)
        return xs, us, cs, tt, st

    jitted = jax.jit(program)
    cpu = jax.devices("cpu")[0]

    def run(*args):
        # The handler is registered for the CPU and calls the FMU on the host: run there even
        # when the default device is an accelerator.
        with jax.default_device(cpu):
            return jitted(*args)

    run._cache_size = jitted._cache_size  # how many compilations (tests check there is one)
    return run


def status_vector(st) -> np.ndarray:
    """The handler's status vector as numpy int32 (see the C++ source)."""
    return np.asarray(st, dtype=np.int32).reshape(N_STATUS)
