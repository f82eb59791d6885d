"""What a filter hands back and carries: the decision codes and records, and the object form's packed layout.

* ``MODE_*`` / ``SOURCE_*``: small integer codes, so they live inside jitted code;
* :class:`FilterInfo`: the functional ``step``'s decision record (a pytree of arrays);
* :class:`FilterResult`: ``rta.filter``'s decision record (Python values, names instead of codes);
* :class:`FilterState`: the state a filter carries between steps;
* :class:`PackedLayout`: where each of these lies in the object form's flat float64 vectors, the one
  place that knows the offsets (packing in the graph, unpacking on the host, the deferred fallback's
  patch, the "failed" flag).
"""

from __future__ import annotations

from dataclasses import dataclass
from operator import itemgetter
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import rta_service._x64  # noqa: F401
from rta_service import status as S

# Which action a decision used.
MODE_PRIMARY = 0  # the desired command (possibly clipped to the bounds)
MODE_QP = 1  # the QP's minimally modified command
MODE_BACKUP = 2  # the backup controller
MODE_FAIL_SAFE = 3  # the configured fail-safe action
MODE_RELAXED = 4  # no backup: the least-violating action (the QP relaxed with slack on its rows)
MODE_NAMES = {MODE_PRIMARY: "primary", MODE_QP: "qp", MODE_BACKUP: "backup", MODE_FAIL_SAFE: "fail_safe",
              MODE_RELAXED: "relaxed"}

# Where a backup trajectory came from.
SOURCE_NONE = 0  # the filter uses no trajectory
SOURCE_JAX = 1  # the JAX propagator
SOURCE_EXTERNAL = 2  # an external simulator (FMU, ...)
SOURCE_MODEL_FALLBACK = 3  # the external simulator failed; the JAX model was used for this call
SOURCE_NAMES = {SOURCE_NONE: None, SOURCE_JAX: "jax", SOURCE_EXTERNAL: "external", SOURCE_MODEL_FALLBACK: "model_fallback"}

# The flags and codes of the object form's vectors, in the order they lie there: PackedLayout derives
# every offset from these (pack, pack_fallback, patch_fallback, failed, result and rows), so a change
# here is the whole change. Names are FilterInfo's fields.
OUTPUT_FLAGS = ("intervening", "status", "fallback", "mode", "source")  # the output's, after u
FALLBACK_FLAGS = ("mode", "intervening")  # the deferred fallback's, after its u
_DECODED = ("intervening", "status", "fallback", "mode", "source")  # the order result/rows read them in


class InvalidInputError(ValueError):
    """Raised by ``rta.filter`` for a state or command of the wrong shape, or containing NaN/inf.

    The functional ``step`` reports the same condition as status
    ``"invalid_input"`` and returns the fail-safe action instead.
    """


class FilterInfo(NamedTuple):
    """The decision record of a functional ``step`` (a pytree of arrays).

    Attributes:
        intervening: ``‖u − u_des‖ > ε``, or a fallback replaced the decision (``fallback``).
        active: bool per reported QP row (see ``row_labels``); all false when a fallback replaced
            the decision (its rows were not what decided).
        h: each constraint's value h at ``x``.
        phi: each constraint's monitoring value φ at ``x``.
        status: a code from :mod:`rta_service.status`.
        fallback: the backup or fail-safe action replaced a failed decision.
        mode: which action was used (``MODE_*``).
        points: per reported row, the backup-trajectory point it was built
            at (implicit filters), or -1.
        source: for trajectory filters, where the backup trajectory came
            from (``SOURCE_*``); ``SOURCE_NONE`` otherwise.
    """

    intervening: jax.Array
    active: jax.Array
    h: jax.Array
    phi: jax.Array
    status: jax.Array
    fallback: jax.Array
    mode: jax.Array
    points: jax.Array
    source: jax.Array


@dataclass(slots=True)
class FilterResult:
    """One decision of ``rta.filter``.

    Attributes:
        u: the safe action (numpy); always within the control bounds.
        intervening: whether ``u`` differs from the desired command (by more than 1e-6), or a
            fallback replaced the filter's decision (then ``True`` even if the backup's action
            happens to equal the desired command).
        active: names of the active constraint rows; empty when a fallback replaced the decision.
        values: constraint name -> h at the current state.
        phi: constraint name -> φ (monitoring value) at the current state.
        status: ``"ok"`` when the filter's own answer was used; otherwise the
            reason it could not be (``"infeasible"``, ``"solver_failed"``,
            ``"nonfinite"``, ``"verify_failed"``, ``"invalid_input"``).
        fallback: ``None``, or ``"backup"`` / ``"relaxed"`` / ``"fail_safe"``:
            the action that replaced a failed decision. ``"relaxed"`` (explicit
            ASIF without a backup): the least-violating action, the QP with
            slack on its rows (least violation first, then closest to the
            desired command), within the bounds; ``status`` still names why
            the QP itself failed.
        mode: ``"primary"``, ``"qp"``, ``"backup"``, ``"relaxed"`` or ``"fail_safe"``.
        trajectory: for implicit filters, where the backup trajectory came
            from: ``"jax"``, ``"external"``, or ``"model_fallback"`` when an
            external simulator failed and the JAX model stood in; else ``None``.
    """

    u: np.ndarray
    intervening: bool
    active: tuple[str, ...]
    values: dict[str, float]
    phi: dict[str, float]
    status: str
    fallback: str | None
    mode: str
    trajectory: str | None = None

    def to_dict(self) -> dict:
        return {
            "u": self.u.tolist(),
            "intervening": self.intervening,
            "active": list(self.active),
            "values": self.values,
            "phi": self.phi,
            "status": self.status,
            "fallback": self.fallback,
            "mode": self.mode,
            "trajectory": self.trajectory,
        }


class FilterState(NamedTuple):
    """State a filter carries between steps (a pytree).

    Attributes:
        enabled: bool per constraint; disabled constraints are not enforced.
        c: the backup controller's state.
        latch: steps left on the backup (Simplex latching); unused by ASIF.
    """

    enabled: jax.Array
    c: Any
    latch: jax.Array


def initial_state(constraints, backup, c0=None) -> FilterState:
    """Constraints enabled as declared, the backup's initial state (or ``c0``), no latch."""
    enabled = jnp.asarray([c.enabled for c in constraints], dtype=bool).reshape(len(constraints))
    if c0 is None:
        c0 = backup.initial_state() if backup is not None else ()
    return FilterState(enabled=enabled, c=c0, latch=jnp.int32(0))


class PackedLayout:
    """The object form's flat float64 vectors, and every offset in them.

    The object form moves one vector each way per call (each device transfer
    costs microseconds)::

        inputs   [state (k) | x (n) | u_des (m) | dt]
        output   [state' (k) | u (m) | intervening, status, fallback, mode, source
                  | active (r) | points (r) | h (c) | φ (c)]
        fallback [state' (k) | u (m) | mode, intervening]

    (the flags in the order of ``OUTPUT_FLAGS`` and ``FALLBACK_FLAGS``) with
    ``k`` the flat filter state's size, ``r`` the reported rows and ``c`` the
    constraints. A team's vectors stack N agents' states, commands and
    outputs (:meth:`split_team_inputs`; outputs one row per agent). Flags and
    codes are exact small floats (bool/int -> float64), so ``== 1.0`` and a
    float key into ``MODE_NAMES`` (1.0 == 1) read them back exactly.
    """

    __slots__ = ("state_size", "n", "m", "row_labels", "constraint_names", "state", "u", "failed",
                 "_flags", "_decoded", "_get_flags", "_patched", "_active", "_points", "_h", "_phi")

    def __init__(self, state_size: int, n: int, m: int, row_labels, constraint_names):
        k, r, c = int(state_size), len(row_labels), len(constraint_names)
        self.state_size, self.n, self.m = k, int(n), int(m)
        self.row_labels, self.constraint_names = tuple(row_labels), tuple(constraint_names)
        o = k + m  # the flags and codes start here, in both the output and the fallback vector
        self.state = slice(0, k)
        self.u = slice(k, o)
        at = {name: o + i for i, name in enumerate(OUTPUT_FLAGS)}
        self.failed = at["fallback"]  # the fallback flag: 1.0 where the decision failed
        self._flags = slice(o, o + len(OUTPUT_FLAGS))
        cols = [at[name] for name in _DECODED]  # the output's flag columns, in _DECODED's order
        in_order = cols == list(range(o, o + len(cols)))  # as laid out now: a slice (faster than a list)
        self._decoded = slice(o, o + len(cols)) if in_order else cols
        self._get_flags = itemgetter(self._decoded) if in_order else itemgetter(*cols)
        # the deferred fallback's patch: (output index, fallback vector index) per fallback flag
        self._patched = tuple((at[name], o + i) for i, name in enumerate(FALLBACK_FLAGS))
        o += len(OUTPUT_FLAGS)
        self._active, self._points = slice(o, o + r), slice(o + r, o + 2 * r)
        o += 2 * r
        self._h, self._phi = slice(o, o + c), slice(o + c, o + 2 * c)

    # -- inputs (in the graph) ------------------------------------------------
    def split_inputs(self, inputs):
        """``inputs`` -> ``(flat state, x, u_des, dt)``."""
        k, n = self.state_size, self.n
        return inputs[:k], inputs[k : k + n], inputs[k + n : -1], inputs[-1]

    def split_team_inputs(self, inputs, agents: int):
        """``[N flat states, x, N u_des, dt]`` -> ``(states (N, k), x, u_des (N, m), dt)``."""
        N, k, n, m = agents, self.state_size, self.n, self.m
        return (inputs[: N * k].reshape(N, k), inputs[N * k : N * k + n], inputs[N * k + n : -1].reshape(N, m),
                inputs[-1])

    # -- outputs (in the graph) -----------------------------------------------
    @staticmethod
    def pack(flat_state, u, info: FilterInfo) -> jax.Array:
        """The output vector of one step."""
        flags = jnp.stack([getattr(info, name) for name in OUTPUT_FLAGS]).astype(jnp.float64)
        return jnp.concatenate([flat_state, u, flags, info.active.astype(jnp.float64), info.points.astype(jnp.float64),
                                info.h, info.phi])

    @staticmethod
    def pack_fallback(flat_state, u, mode, intervening) -> jax.Array:
        """The fallback program's vector: the state and action a failed decision gets instead."""
        given = {"mode": mode, "intervening": intervening}
        return jnp.concatenate([flat_state, u, jnp.stack([given[name] for name in FALLBACK_FLAGS]).astype(jnp.float64)])

    # -- the deferred fallback (host) -----------------------------------------
    def fallback_inputs(self, inputs: np.ndarray, out: np.ndarray) -> np.ndarray:
        """The fallback program's inputs: ``inputs`` with the state the step left (``out``'s, each agent's)."""
        fb = inputs.copy()
        states = out[..., self.state]
        fb[: states.size] = states.ravel()
        return fb

    def patch_fallback(self, out: np.ndarray, fb: np.ndarray) -> None:
        """Write a fallback vector ``fb`` over the output ``out``, in place (rows broadcast)."""
        o = self.u.stop
        out[..., :o] = fb[..., :o]  # state' and u
        for to, frm in self._patched:  # mode and intervening; status, fallback and source stay the step's
            out[..., to] = fb[..., frm]

    # -- the decision record (host) --------------------------------------------
    def result(self, vals: list, u: np.ndarray) -> FilterResult:
        """The :class:`FilterResult` of one output vector, given as a list, and its action ``u``."""
        # List slicing: per-element numpy access costs more than the rest together.
        intervening, status, fallback, mode, source = self._get_flags(vals)  # _DECODED's order
        act = vals[self._active]
        active = _active_labels(self.row_labels, act, vals[self._points]) if 1.0 in act else ()
        h, phi = vals[self._h], vals[self._phi]
        names = self.constraint_names
        values = dict(zip(names, h))
        mode_name = MODE_NAMES[mode]
        return FilterResult(
            u,
            intervening == 1.0,
            active,
            values,
            values.copy() if h == phi else dict(zip(names, phi)),  # φ defaults to h
            S.STATUS_NAMES[status],
            mode_name if fallback == 1.0 else None,
            mode_name,
            SOURCE_NAMES[source],
        )

    # -- a team's decision records, every row at once (host) ----------------------
    def rows(self, out: np.ndarray, phi: bool = True) -> "DecodedRows":
        """Every row of a team's output ``out`` (one row per agent) decoded at once: numpy over the
        batch and one ``tolist`` per field (a per-row decode costs ~15 µs an agent, most of a
        64-agent step's host time); Python per row only to name codes and active rows.
        ``phi=False``: φ is not decoded (``phi`` is None), for callers that read only ``h`` (the
        service's team replies: about 50 µs of a 64-agent decode)."""
        flags = out[:, self._decoded].tolist()  # per row, in _DECODED's order: intervening, status, fallback, mode, source
        rows, cols = np.nonzero(out[:, self._active] == 1.0)  # every active entry, row by row
        active: list[tuple[str, ...]] = [()] * len(flags)
        if rows.size:
            labels, pts = self.row_labels, out[:, self._points][rows, cols]
            if pts.max() < 0:  # no row built at a backup-trajectory point (explicit filters)
                named = [labels[c] for c in cols.tolist()]
            else:
                named = [labels[c] if p < 0 else f"{labels[c]}@{int(p)}" for c, p in zip(cols.tolist(), pts.tolist())]
            ends = np.searchsorted(rows, np.arange(len(flags) + 1)).tolist()  # row i's entries: ends[i]:ends[i+1]
            for i in range(len(flags)):
                if ends[i] != ends[i + 1]:
                    active[i] = tuple(named[ends[i]:ends[i + 1]])
        mode = [MODE_NAMES[f[3]] for f in flags]  # a code that is not one raises KeyError, as in result()
        h, phis = out[:, self._h], out[:, self._phi]
        finite = np.isfinite(out[:, self.u]).all(axis=1) & np.isfinite(h).all(axis=1)
        return DecodedRows(
            u=out[:, self.u].tolist(),
            intervening=[f[0] == 1.0 for f in flags],
            active=active,
            h=h.tolist(),
            phi=None if not phi or np.array_equal(h, phis) else phis.tolist(),  # φ defaults to h (NaN rows: listed)
            status=[S.STATUS_NAMES[f[1]] for f in flags],
            fallback=[md if f[2] == 1.0 else None for md, f in zip(mode, flags)],
            mode=mode,
            trajectory=[SOURCE_NAMES[f[4]] for f in flags],
            finite=finite.tolist(),
        )

    def results(self, out: np.ndarray) -> list[FilterResult]:
        """The :class:`FilterResult` of every row of ``out`` (what :meth:`result` gives row by row)."""
        d = self.rows(out, phi=True)  # φ decoded: None here means "φ equals h" (not "not decoded", DecodedRows.phi)
        names = self.constraint_names
        phis = d.h if d.phi is None else d.phi
        U = np.array(out[:, self.u])  # one copy; each result's ``u`` is its row of it
        results = []
        for i, h in enumerate(d.h):
            values = dict(zip(names, h))
            phi = phis[i]
            results.append(FilterResult(U[i], d.intervening[i], d.active[i], values,
                                        values.copy() if h == phi else dict(zip(names, phi)),
                                        d.status[i], d.fallback[i], d.mode[i], d.trajectory[i]))
        return results


class DecodedRows(NamedTuple):
    """A team's output decoded over the batch (:meth:`PackedLayout.rows`): one list per field, one
    entry per row, Python values (``u``, ``h``, ``phi``: lists of floats; ``finite``: the row's ``u``
    and ``h`` hold no NaN/inf).

    ``phi`` None has two meanings, told apart only by the call: from ``rows(out, phi=False)`` φ was
    not decoded at all (it may differ from ``h``: never read it as ``h``); from ``rows(out)``
    (``phi=True``) φ equals ``h`` in every row. So only a caller that asked for φ may take None as
    "φ is h" (:meth:`PackedLayout.results` does)."""

    u: list
    intervening: list
    active: list
    h: list
    phi: list | None
    status: list
    fallback: list
    mode: list
    trajectory: list
    finite: list


def _active_labels(labels: tuple, act: list, pts: list) -> tuple[str, ...]:
    """The names of a row's active QP rows (``act``: 1.0/True where active), with the backup-trajectory
    point each was built at when it has one (``label@point``)."""
    return tuple(labels[i] if pts[i] < 0 else f"{labels[i]}@{int(pts[i])}" for i, a in enumerate(act) if a == 1.0)
