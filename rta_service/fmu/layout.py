"""Variables as flat float64 vectors: FMI 2 scalars, FMI 3 scalars and arrays, sizes from structural parameters.

The propagator's state ``x`` and command ``u`` are flat float64 vectors; an
FMI 3 array variable (``<Float64 name="x"><Dimension .../></Float64>``)
contributes all its elements to them, in the FMI's own serialisation order:
**row-major** (the last index varies fastest), which is the order
``fmi3GetFloat64`` / ``fmi3SetFloat64`` use for ``nValues > nValueReferences``.
So ``state=["x"]`` with ``x`` of shape ``(3,)`` is ``x[1], x[2], x[3]``, and a
parameter ``A`` of shape ``(2, 2)`` is written from ``[[a11, a12], [a21, a22]]``
(or its row-major flattening). Element names are 1-based: ``x[1]``,
``A[1,2]``.

An array's size comes from its ``<Dimension>`` elements: a fixed ``start``, or
the value reference of a *structural parameter* (``causality=
"structuralParameter"``). A structural parameter given in ``parameters=``
counts with the given value (it is written in Configuration Mode before
initialisation, see :class:`~rta_service.fmu.instance.FMUInstance`); one not
given counts with its start value.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Mapping

import numpy as np

from .errors import FMUVariableError

INTEGER_TYPES = ("Int8", "UInt8", "Int16", "UInt16", "Int32", "UInt32", "Int64", "UInt64")


def is_array(v) -> bool:
    return bool(getattr(v, "dimensions", None))


def shape_of(v, structural: Mapping[str, float], by_vr: Mapping[int, object], label: str) -> tuple[int, ...]:
    """The shape of ``v`` (``()`` for a scalar) with the structural parameter values ``structural`` (by name)."""
    shape = []
    for d in getattr(v, "dimensions", None) or []:
        if d.start is not None:
            shape.append(int(d.start))
            continue
        sv = d.variable if d.variable is not None else by_vr.get(d.valueReference)
        if sv is None:
            raise FMUVariableError(f"{label}: a dimension of {v.name!r} refers to value reference "
                                   f"{d.valueReference}, which no variable has")
        value = structural.get(sv.name, sv.start)
        try:
            k = int(value)
        except (TypeError, ValueError):
            raise FMUVariableError(f"{label}: the size of {v.name!r} is the structural parameter {sv.name!r}, "
                                   f"which has no value; give it in parameters={{{sv.name!r}: ...}}") from None
        if k < 0 or k != float(value):
            raise FMUVariableError(f"{label}: structural parameter {sv.name!r} = {value!r} is not a size "
                                   "(a non-negative integer)")
        shape.append(k)
    return tuple(shape)


def size_of(shape: tuple[int, ...]) -> int:
    return int(math.prod(shape)) if shape else 1


def element_names(name: str, shape: tuple[int, ...]) -> list[str]:
    """``[name]`` for a scalar, else the 1-based element names in row-major order (``x[1]``, ``A[1,2]``)."""
    if not shape:
        return [name]
    return [f"{name}[{','.join(str(i + 1) for i in idx)}]" for idx in np.ndindex(*shape)]


def flat_value(name: str, value, shape: tuple[int, ...], label: str, role: str = "parameter") -> np.ndarray:
    """``value`` as a flat float64 vector of ``size_of(shape)`` entries (row-major); FMUVariableError otherwise."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FMUVariableError(f"{label}: {role} {name!r} = {value!r} is not a number or an array of numbers") from None
    want = size_of(shape)
    if a.size != want or (a.ndim > 1 and tuple(a.shape) != tuple(shape)):
        raise FMUVariableError(f"{label}: {role} {name!r} has shape {tuple(shape)} ({want} value(s)); "
                               f"got shape {tuple(a.shape)} ({a.size} value(s))")
    return a.reshape(-1)


def vr_array(variables, nvalues: int) -> ctypes.Array:
    """The value references of ``variables`` as a ctypes array carrying ``nvalues`` (the FMI 3 ``nValues``:
    the total number of elements, larger than the number of references when arrays are among them)."""
    arr = (ctypes.c_uint * max(1, len(variables)))(*[v.valueReference for v in variables])
    arr.nvalues = int(nvalues)
    return arr
