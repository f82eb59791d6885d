"""The audit log's queue: a preallocated ring of rows that the deciding threads fill and the writer empties.

Why not a queue of the records themselves (the previous design): a queued record kept the
request's arrays and the reply's dict, lists and floats alive until the writer came by. The
deciding thread's garbage collector then found thousands of live containers a block (a
collection every few hundred requests, each promoting them), and the writer read every one of
them back from memory gone cold, then freed them: 5 to 10 µs of CPU a record, taken from the
deciding threads through the interpreter lock. Here the deciding thread copies what it decided,
while it is still in cache, into one flat tuple a row in a preallocated ring: ``x`` and ``u_des``
as their float64 bytes (``tobytes``: one ``memcpy`` each), the reply's ``u`` and constraint
values together as little-endian float64 bytes (one ``struct.pack``; the writer splits them a
block at a time), its ``active`` rows' and its values' and its stale parts' names as interned
tuples (one object a distinct set), the scalars as they are. A row's
own objects are its tuple and its bytes: it holds no container the collector has to follow (bytes,
strings and numbers are not tracked; the row is untracked at its first collection that finds it),
so nothing reaches the oldest generation, and the reply dict is garbage as soon as the reply is
sent, as with the log off.

The writer takes a whole run of consecutive rows at once: one transposition of the tuples, one
``bytes.join`` a vector field: the columns of
:func:`~rta_service.service.audit_format.columns`'s format-2 block, the same bytes
(``tests/test_audit_rows.py`` compares them frame for frame).

A record that does not fit (a refusal with no ``x``, a watchdog record with no ``u_des``, a team
record, a vector that is not 1-D float64, anything unusual) is kept as its original record tuple
(:class:`Slow`), and a run holding one is encoded by
:func:`~rta_service.service.audit_format.columns` (the slower path, for rare records).

No lock on the hot path: a row is claimed with ``next()`` on an ``itertools.count`` (one C call,
atomic under the interpreter lock), filled, and published by storing its tuple in the row list,
last. The writer takes the rows in claim order up to the first one not yet published (a thread
preempted between its claim and its store: it is taken at the next pass). A claim more than
``capacity`` ahead of the writer is **dropped** (the queue is full): its number is kept in
``holes`` so the writer steps over it, and the caller counts it.
"""

from __future__ import annotations

import itertools
import operator
import struct
import sys
from typing import Any

import numpy as np

from rta_service.service import audit_format as F

_F64 = np.dtype(np.float64)
_SCALARS = F.SCALARS  # a fast row: these, in this order, then names, values, u, x bytes, u_des bytes
_N_SCALARS = len(_SCALARS)


RECORD_LEN = 12  # (kind, op, agent, seq, t, x, u_des, dt, reply, code, message, at): audit.Record
FULL = "full"  # put's answers when a record is not kept
NOT_A_RECORD = "not a record"
CLOSED = "closed"


class Slow(tuple):
    """A row kept as its original record tuple (:data:`~rta_service.service.audit.Record` order)."""

    __slots__ = ()


class RowRing:
    """``capacity`` rows (a power of two), filled by the deciding threads, emptied by the writer."""

    def __init__(self, capacity: int, wake: Any = None, wake_at: int = 1, on_drop: Any = None):
        """``wake`` (a ``threading.Event``, optional): set by :meth:`put` once ``wake_at`` rows are
        pending. ``on_drop(rec, why)`` (optional): called for a record :meth:`put` does not keep."""
        if capacity <= 0 or capacity & (capacity - 1):
            raise ValueError(f"capacity {capacity}: a power of two is needed")
        self.capacity = capacity
        self.closed = False  # set by the log's close(): every later put is refused (CLOSED)
        self._wake, self._wake_at, self._on_drop = wake, wake_at, on_drop
        self._mask = capacity - 1
        self._rows: list = [None] * capacity
        self._claims = itertools.count()
        self.claimed = 0  # about the claims made (drops included): a gauge for pending(), never used for order
        self.taken = 0  # claims the writer has taken (rows and drops alike); only the writer moves it
        self.holes: dict[int, bool] = {}  # the dropped claims the writer has not stepped over yet

    def pending(self) -> int:
        return max(0, self.claimed - self.taken)

    # ------------------------------------------------------------------ the deciding threads
    def put(self, rec: tuple) -> str | None:
        """Copy one record into a row: None, or why it was not kept (also handed to ``on_drop``).

        Written as one function on purpose (the log's ``put`` *is* this bound method, and the row is
        built here, not in a helper): the deciding thread runs it just after the filter, its caches
        full of the filter's data, where each Python call level or C function costs several times
        what it costs in a loop (about 0.3 to 0.5 µs each, measured in the served loop). So the
        reply's fields come out in one ``itemgetter`` call, ``u`` and the constraint values go into
        one ``struct.pack`` (one bytes object; the writer splits them a block at a time), ``x`` and
        ``u_des`` are one ``tobytes`` each, and the name tuples are interned by one dict lookup."""
        if self.closed:
            return self._refused(rec, CLOSED)
        k = next(self._claims)
        self.claimed = k + 1  # a racing thread may store an older k: a gauge only
        pending = k - self.taken
        if pending >= self.capacity:
            self.holes[k] = True
            return self._refused(rec, FULL)
        try:  # the fast row (the module docstring: its fields)
            kind, op, agent, seq, t, x, u_des, dt, reply, code, message, at = rec
            if u_des is None or reply is None:  # a team record, a watchdog's, a refusal: the record path (no raise:
                self._rows[k & self._mask] = Slow(rec)  # an exception costs microseconds here)
                return self._woken(pending)
            if x.dtype is not _F64 or u_des.dtype is not _F64 or x.ndim != 1 or u_des.ndim != 1:
                raise TypeError("not 1-D float64 vectors")  # (None: AttributeError) the record path
            u, values, active, status, fallback, intervening, latency = _REPLY(reply)
            nu = len(u)
            n = nu + len(values)
            packer = _PACKERS.get(n)
            if packer is None:
                packer = _PACKERS.setdefault(n, struct.Struct(f"<{n}d"))
            names, active = tuple(values), tuple(active)
            got, act = _INTERNED.get(names), _INTERNED.get(active)
            stale = reply.get("stale")
            row = (kind, op, agent, seq, t, at, dt, _interned(active) if act is None else act, status, fallback,
                   intervening, latency, None if stale is None else _interned(tuple(stale)), code, message,
                   _interned(names) if got is None else got, nu, packer.pack(*u, *values.values()), x.tobytes(),
                   u_des.tobytes())
        except Exception:  # noqa: BLE001 - anything unusual: kept as it is, encoded the slow way
            if type(rec) is not tuple or len(rec) != RECORD_LEN:
                self.holes[k] = True
                return self._refused(rec, NOT_A_RECORD)
            row = Slow(rec)
        self._rows[k & self._mask] = row  # last: the row is published (the writer takes it from now on)
        wake = self._wake
        if pending >= self._wake_at - 1 and wake is not None and not wake.is_set():  # is_set: a read; set(): a lock
            wake.set()
        return None

    def _woken(self, pending: int) -> None:
        """put's wake-up of the writer (once ``wake_at`` are pending), for a record put on the record path."""
        wake = self._wake
        if pending >= self._wake_at - 1 and wake is not None and not wake.is_set():
            wake.set()

    def _refused(self, rec, why: str) -> str:
        if self._on_drop is not None:
            self._on_drop(rec, why)
        return why

    # ------------------------------------------------------------------ the writer thread
    def take(self, final: bool = False) -> tuple[list, int]:
        """Every published row from the writer's position on, in claim order: ``(rows, lost)``.

        ``rows``: the fast rows' tuples or :class:`Slow` records. Dropped claims (``put`` returned
        False: the caller counted them) are stepped over. The pass stops at the first claim not yet
        published (or not yet made). ``final`` (at close, no deciding thread left): every claim made
        is stepped over; ``lost`` counts those never published (0 otherwise)."""
        rows, cap, lost = self._rows, self.capacity, 0
        k = self.taken
        # final: up to the exact claim count (that claim itself is never used). Otherwise up to the first
        # claim not published: past taken + capacity a slot can only be empty (its claim was a drop, as
        # ``taken`` moves only at the end), so the scan also steps over a whole burst of drops.
        end = next(self._claims) if final else None
        taken_rows: list = []
        while end is None or k < end:
            # the run of published rows from k (three C loops: a slice, list.index, a slice store), within
            # this lap of the ring and up to the claims made (the gauge; at close the exact count): a
            # slice to the ring's end would copy up to 16384 slots a pass
            slot = k & self._mask
            run = rows[slot:min(cap, slot + max((self.claimed if end is None else end) - k, 1))]
            try:
                n = run.index(None)
            except ValueError:
                n = len(run)
            if n:
                taken_rows += run if n == len(run) else run[:n]
                rows[slot:slot + n] = [None] * n
                k += n
                continue
            # an empty slot at k: a drop to step over, or the end of this pass
            if self.holes.pop(k, None) is None:
                if not final:
                    break  # not yet published, or not yet claimed: the next pass
                lost += 1
            k += 1
        self.taken = k
        return taken_rows, lost


_PACKERS: dict[int, struct.Struct] = {}  # "<nd" by length: a row's u and values as little-endian float64 bytes
_INTERNED: dict[tuple, tuple] = {}  # name tuples (active rows, values' names): one object a distinct tuple
INTERNED_MAX = 4096  # beyond this many distinct tuples, a row keeps its own
_REPLY = operator.itemgetter("u", "values", "active", "status", "fallback", "intervening", "latency_us")


def _interned(names: tuple) -> tuple:
    got = _INTERNED.setdefault(names, names) if len(_INTERNED) < INTERNED_MAX else _INTERNED.get(names)
    return names if got is None else got


def columns(rows: list, records: range) -> dict:
    """A format-2 block's ``n``, ``columns`` and ``names`` from taken rows: the same block
    :func:`~rta_service.service.audit_format.columns` makes from the records they came from."""
    if not rows or any(type(r) is not tuple for r in rows):
        return F.columns([_as_record(r) for r in rows], records)
    fields = list(zip(*rows))  # one transposition: a tuple a field
    s = dict(zip(_SCALARS, fields))
    names, nus, nums, x, u_des = fields[_N_SCALARS:]
    index = {k: i for i, k in enumerate(dict.fromkeys(names))}
    u, values = _split_numbers(nus, nums)
    cols = {"record": list(records), "kind": s["kind"], "op": s["op"], "agent": s["agent"], "seq": s["seq"],
            "t": s["t"], "at": s["at"], "dt": s["dt"], "x": [_lengths(x, 8), _joined(x)],
            "u_des": [_lengths(u_des, 8), _joined(u_des)], "u": [list(nus), u],
            "values": [list(map(index.__getitem__, names)), values],
            "active": s["active"], "status": s["status"], "fallback": s["fallback"],
            "intervening": s["intervening"], "latency_us": s["latency_us"], "stale": s["stale"], "code": s["code"],
            "message": s["message"], F.TEAM_FIELD: [None] * len(rows)}  # audit_format.columns' order: the same bytes
    return {"n": len(rows), "columns": cols, "names": [list(k) for k in index]}


def _split_numbers(nus: tuple, nums: tuple) -> tuple[bytes, bytes]:
    """The block's ``u`` bytes and constraint-value bytes from each row's one run of both (``nus``:
    each row's ``u`` length): one reshape and two strided copies when every row has the same shape
    (the usual block), else a slice a row."""
    if len(set(nus)) == 1 and len(set(map(len, nums))) == 1:
        width = len(nums[0]) // 8
        both = np.frombuffer(b"".join(nums), dtype="<f8").reshape(len(nums), width)
        return both[:, :nus[0]].tobytes(), both[:, nus[0]:].tobytes()
    return (b"".join(b[:8 * k] for b, k in zip(nums, nus)), b"".join(b[8 * k:] for b, k in zip(nums, nus)))


_LITTLE = sys.byteorder == "little"


def _lengths(parts: tuple, size: int) -> list:
    """Each part's length in float64s (``size``: bytes an entry): one list, a C loop when all agree (the usual block)."""
    lens = set(map(len, parts))
    if len(lens) == 1:
        return [lens.pop() // size] * len(parts)
    return [n // size for n in map(len, parts)]


def _joined(parts: tuple) -> bytes:
    """The rows' native float64 bytes as one little-endian run."""
    data = b"".join(parts)
    return data if _LITTLE else np.frombuffer(data, dtype=_F64).astype("<f8").tobytes()


def _as_record(row) -> tuple:
    """A taken row as the record tuple it came from (a :class:`Slow` row is one already)."""
    if type(row) is not tuple:
        return tuple(row)
    (kind, op, agent, seq, t, at, dt, active, status, fallback, intervening, latency, stale, code, message,
     names, nu, nums, x, u_des) = row
    both = np.frombuffer(nums, dtype="<f8").tolist()
    reply = {"u": both[:nu], "values": dict(zip(names, both[nu:], strict=True)), "active": active,
             "status": status, "fallback": fallback, "intervening": intervening, "latency_us": latency, "stale": stale}
    return (kind, op, agent, seq, t, np.frombuffer(x, dtype=_F64), np.frombuffer(u_des, dtype=_F64), dt, reply, code,
            message, at)
