"""The audit log's file format: msgpack frames, each checked by a CRC, one header frame per file.

A file is a sequence of frames. A frame is ``MAGIC`` (4 bytes), the payload length and the payload's
CRC-32 (big-endian unsigned 32-bit each), then the payload: one msgpack map. The first frame of a
file is the header (``{"kind": "header", "format": 3, ...}``: what replay needs to rebuild the
filters); every other frame is a block of the records the writer flushed together, stored by
column (formats 2 and 3)::

    {"kind": "block", "n": records, "columns": {field: column}, "names": [[constraint names], ...],
     "instance": zid, "replica": {...} | None, "dropped": {agent: n}}

``columns`` holds every field of :data:`FIELDS`: a scalar field (:data:`SCALARS`, and ``record``)
as a list of ``n`` values; a vector field (``x``, ``u_des``, ``u``) as ``[lengths, bytes]``, the
block's vectors concatenated as raw little-endian float64 (length -1: None); ``values`` as
``[name indices, bytes]``, record i's values being ``len(names[idx[i]])`` float64s of the bytes
in order (index None: no values); format 3 adds the ``team`` column (None but for a ``team``
record: one call of a group's vmapped team program, its members and group, :func:`team_payload`).
Why msgpack and not JSON lines: a float64 is carried as its 8
bytes, so NaN, ±inf and every finite value round-trip bit for bit (JSON has no NaN, and orjson
writes it as null). Why columns: the writer thread shares the GIL with the deciding threads, so its
CPU per record is taken from them; a column block is built by a few C loops a block (one
``zip(*records)``, one ``np.concatenate`` or ``struct.pack`` a vector field, one msgpack list a
column) instead of Python work a record. The frame length makes a torn last frame (SIGKILL in the
middle of a write) recognisable as a *truncated tail*, the CRC makes a damaged complete frame
recognisable as *corrupt* instead of being decoded into wrong numbers, and a whole frame whose
columns disagree (lengths, counts, name indices) is refused as not a block of audit records.

Formats 2 (no team column) and 1 (an array a record, :func:`to_wire` / :func:`from_wire`) are still
read, no longer written. :func:`read_log` turns every record, of any format, into a map of
:data:`FIELDS` (plus its block's ``instance`` and ``replica``, and ``team``: None, or
:func:`team_members`), vectors as lists of floats.

Nothing here holds a thread or a file open: :func:`frame` builds bytes, :func:`read_log` reads one
file whole.
"""

from __future__ import annotations

import itertools
import operator
import struct
import sys
import zlib
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

FORMAT_VERSION = 3  # 3: column blocks with the team column; 2: the same without it; 1: record arrays (both still read)
READS = (1, 2, 3)
MAGIC = b"RTAA"
_FRAME = struct.Struct(">4sII")  # magic, payload length, CRC-32 of the payload
FRAME_OVERHEAD = _FRAME.size

# Record kinds (a record's "kind"): what the service decided.
DECIDE = "decide"  # the filter decided (request/reply, or a streamed desired command): inputs and reply
RETRY = "retry"  # an identical retry of the last accepted request, answered with the cached reply
FAIL_SAFE = "fail_safe"  # streaming: the service's fail-safe instead of a decision (no_state, watchdog, stale_state)
WATCHDOG = "watchdog"  # the watchdog's fail-safe publish (the agent's own state part is stale)
RESET = "reset"  # the agent's filter state and seq/t bookkeeping were reset
REFUSED = "refused"  # a request (filter, desired, reset) refused with an error code
TEAM = "team"  # one call of a group's vmapped team program: its members' inputs and replies (format 3, "team")
KINDS = (DECIDE, RETRY, FAIL_SAFE, WATCHDOG, RESET, REFUSED, TEAM)

# The ops a record came from (its "op"): which message was answered.
OP_FILTER, OP_DESIRED, OP_WATCHDOG, OP_RESET = "filter", "desired", "watchdog", "reset"
OP_TEAM = "team"  # a team request's records (team_requests records its decisions under it)

# The fields of a record, in this order (format 1: its wire array; format 2: the columns; docs/audit.md, "Format").
FIELDS = ("kind", "record", "op", "agent", "seq", "t", "at", "dt", "x", "u_des", "u", "values", "active", "status",
          "fallback", "intervening", "latency_us", "stale", "code", "message")
VECTORS = ("x", "u_des", "u")
TEAM_FIELD = "team"  # format 3: a column beside FIELDS, None but for a team record (team_payload, read as team_members)
TEAM_MEMBER_FIELDS = ("agent", "seq", "u_des", "u", "values", "active", "status", "fallback", "intervening")
_LITTLE = sys.byteorder == "little"


_F64 = np.dtype(np.float64)
_PACKERS: dict[int, struct.Struct] = {}  # one compiled "<nd" per vector length (the writer's hot loop)


def f64_bytes(a) -> bytes | None:
    """A float64 vector (numpy array or list of floats) as little-endian bytes; None stays None."""
    if a is None:
        return None
    if type(a) is np.ndarray:
        return a.tobytes() if _LITTLE and a.dtype == _F64 else a.astype("<f8").tobytes()
    n = len(a)
    packer = _PACKERS.get(n)
    if packer is None:
        packer = _PACKERS.setdefault(n, struct.Struct(f"<{n}d"))
    return packer.pack(*a)


def f64_list(b: bytes | None) -> list[float] | None:
    if b is None:
        return None
    if len(b) % 8:
        raise ValueError(f"a float64 vector of {len(b)} bytes")
    return list(struct.unpack(f"<{len(b) // 8}d", b))


def to_wire(rec: dict, names: dict[tuple, int]) -> list:
    """A record map as its format-1 wire array (``names``: the block's table of constraint-name sets, extended)."""
    out = []
    for f in FIELDS:
        v = rec.get(f)
        if f in VECTORS:
            v = f64_bytes(v)
        elif f == "values" and v is not None:
            v = [names.setdefault(tuple(v), len(names)), f64_bytes(list(v.values()))]
        out.append(v)
    return out


def from_wire(arr: list, names: list, instance=None, replica=None) -> dict:
    """A format-1 wire array as a record map (raises ValueError / IndexError / TypeError when it is not one)."""
    if not isinstance(arr, (list, tuple)) or len(arr) != len(FIELDS):
        raise ValueError(f"a record of {len(arr) if isinstance(arr, (list, tuple)) else type(arr).__name__} fields")
    rec = dict(zip(FIELDS, arr))
    for f in VECTORS:
        rec[f] = f64_list(rec[f])
    if rec["values"] is not None:
        idx, data = rec["values"]
        rec["values"] = dict(zip(names[idx], f64_list(data), strict=True))
    rec["instance"], rec["replica"] = instance, replica
    return rec


def block(records: list[dict], dropped: dict | None = None, instance=None, replica=None) -> dict:
    """A block payload (the current format, column-wise) from record maps (the slow path, for tools
    and tests; the writer hands its queued tuples to :func:`columns` directly)."""
    tuples = []
    for r in records:
        reply = None
        if any(r.get(f) is not None for f in _REPLY_FIELDS + ("stale",)):
            reply = {f: r.get(f) for f in _REPLY_FIELDS}
            reply["stale"] = r.get("stale")
        tuples.append((r.get("kind"), r.get("op"), r.get("agent"), r.get("seq"), r.get("t"), r.get("x"),
                       r.get("u_des"), r.get("dt"), reply, r.get("code"), r.get("message"), r.get("at")))
    return dict(columns(tuples, [r.get("record") for r in records]), kind="block", instance=instance,
                replica=replica, dropped=dict(dropped or {}))


# ---------------------------------------------------------------- format 2: a block as columns
# The writer's cost is per *record* Python work under the interpreter lock the deciding threads
# need; a column block moves it into C loops: one zip(*) transposes the queued tuples, one
# itemgetter map takes the reply fields, one np.concatenate per vector field packs a block's x (or
# u_des, u) into one float64 buffer, and msgpack packs each column as one list.
_REPLY_FIELDS = ("u", "values", "active", "status", "fallback", "intervening", "latency_us")
_reply_fields = operator.itemgetter(*_REPLY_FIELDS)
_NO_REPLY = (None,) * len(_REPLY_FIELDS)
SCALARS = ("kind", "op", "agent", "seq", "t", "at", "dt", "active", "status", "fallback", "intervening",
           "latency_us", "stale", "code", "message")  # a column each: a list, one entry a record


def _le(a: np.ndarray) -> bytes:
    return a.tobytes() if _LITTLE else a.astype("<f8").tobytes()


def _floats(flat: list) -> bytes:
    """Python floats (or anything float() takes) as little-endian float64: one struct call for a block."""
    return struct.pack(f"<{len(flat)}d", *flat)


def _vector_column(col: tuple) -> list:
    """``[lengths, bytes]``: every record's vector, concatenated as float64; length -1 for None."""
    try:  # every entry a 1-D vector (the usual block): a few C loops
        lens = list(map(len, col))
        if col and type(col[0]) is np.ndarray:  # the request's arrays: one copy
            data = np.concatenate(col, dtype=np.float64)
            if data.ndim != 1 or data.size != sum(lens):
                raise ValueError("not a column of 1-D vectors")
            return [lens, _le(data)]
        flat = list(itertools.chain.from_iterable(col))  # the reply's lists of floats (a 0-d array: TypeError)
        if len(flat) != sum(lens):
            raise ValueError("not a column of 1-D vectors")
        return [lens, _floats(flat)]
    except (TypeError, ValueError, struct.error):  # a None (a refusal, a reset), a 0-d or 2-D array: one by one
        parts = [f64_bytes(v) for v in col]
        return [[-1 if b is None else len(b) // 8 for b in parts], b"".join(b for b in parts if b is not None)]


def _values_column(col: tuple) -> tuple[list, list]:
    """(``[name indices, bytes]``, names): each record's values as float64, their names once a block."""
    try:
        keys = list(map(tuple, col))  # a dict's keys (TypeError on None)
        index = {k: i for i, k in enumerate(dict.fromkeys(keys))}
        data = _floats(list(itertools.chain.from_iterable(map(dict.values, col))))
        return [list(map(index.__getitem__, keys)), data], [list(k) for k in index]
    except (TypeError, ValueError, struct.error):  # a record without values (or not a dict): one by one
        index = {}
        idx, parts = [], []
        for v in col:
            if v is None:
                idx.append(None)
                continue
            idx.append(index.setdefault(tuple(v), len(index)))
            parts.append(f64_bytes(list(v.values())))
        return [idx, b"".join(parts)], [list(k) for k in index]


def columns(recs: list[tuple], records: list) -> dict:
    """A format-2 block's ``n``, ``columns`` and ``names`` from queued record tuples
    (:data:`~rta_service.service.audit.Record` order) and their record numbers."""
    n = len(recs)
    if n == 0:
        cols: dict = {f: [] for f in SCALARS}
        cols.update({f: [[], b""] for f in VECTORS}, values=[[], b""], record=[])
        cols[TEAM_FIELD] = []
        return {"n": 0, "columns": cols, "names": []}
    kind, op, agent, seq, t, x, u_des, dt, reply, code, message, at = zip(*recs)
    team = [None] * n
    if TEAM in kind:  # a team record's "reply" is its team payload (or what it is built from): the team column
        team = [None if k != TEAM else team_payload(*r) if type(r) is TeamDecision else r for k, r in zip(kind, reply)]
        reply = tuple(None if k == TEAM else r for k, r in zip(kind, reply))
    try:  # every record with a reply (the usual block)
        u, values, active, status, fallback, intervening, latency = zip(*map(_reply_fields, reply))
        stale = list(map(dict.get, reply, itertools.repeat("stale")))
    except TypeError:  # a refusal or a reset among them: no reply
        u, values, active, status, fallback, intervening, latency = zip(
            *[_NO_REPLY if r is None else _reply_fields(r) for r in reply])
        stale = [None if r is None else r.get("stale") for r in reply]
    vals, names = _values_column(values)
    cols = {"record": list(records), "kind": kind, "op": op, "agent": agent, "seq": seq, "t": t, "at": at, "dt": dt,
            "x": _vector_column(x), "u_des": _vector_column(u_des), "u": _vector_column(u), "values": vals,
            "active": active, "status": status, "fallback": fallback, "intervening": intervening,
            "latency_us": latency, "stale": stale, "code": code, "message": message, TEAM_FIELD: team}
    if team.count(None) != n:
        cols["latency_us"] = [p["latency_us"] if p is not None else v for p, v in zip(team, latency)]
    return {"n": n, "columns": cols, "names": names}


def _split(lens: list, data: bytes, n: int, what: str) -> list:
    """The per-record float lists of a ``[lengths, bytes]`` column (ValueError when they disagree)."""
    if not isinstance(lens, (list, tuple)) or len(lens) != n:
        raise ValueError(f"column {what!r}: {len(lens) if isinstance(lens, (list, tuple)) else type(lens).__name__} "
                         f"lengths for {n} records")
    if not isinstance(data, bytes) or any(type(k) is not int or k < -1 for k in lens):
        raise ValueError(f"column {what!r}: not [lengths, float64 bytes]")
    if sum(k for k in lens if k > 0) * 8 != len(data):
        raise ValueError(f"column {what!r}: lengths for {sum(k for k in lens if k > 0)} floats, {len(data)} bytes")
    flat = np.frombuffer(data, dtype="<f8").tolist()
    out, off = [], 0
    for k in lens:
        if k < 0:
            out.append(None)
        else:
            out.append(flat[off:off + k])
            off += k
    return out


def from_columns(blk: dict, instance=None, replica=None, version: int = FORMAT_VERSION) -> list[dict]:
    """A format-2 or -3 block's record maps (raises ValueError / TypeError / IndexError when it is not
    one). Format 3 has the ``team`` column (each record's ``team``: None, or :func:`team_members`)."""
    n, cols, names = blk.get("n"), blk.get("columns"), blk.get("names") or []
    if type(n) is not int or n < 0 or not isinstance(cols, dict):
        raise ValueError("a column block without its record count or columns")
    missing = [f for f in FIELDS + ((TEAM_FIELD,) if version >= 3 else ()) if f not in cols]
    if missing:
        raise ValueError(f"a column block without the columns {missing}")
    out = {}
    for f in SCALARS + ("record",):
        if not isinstance(cols[f], (list, tuple)) or len(cols[f]) != n:
            raise ValueError(f"column {f!r}: {len(cols[f]) if isinstance(cols[f], (list, tuple)) else type(cols[f]).__name__}"
                             f" entries for {n} records")
        out[f] = cols[f]
    for f in VECTORS:
        lens, data = cols[f]
        out[f] = _split(lens, data, n, f)
    idx, data = cols["values"]
    if not isinstance(idx, (list, tuple)) or len(idx) != n or any(i is not None and type(i) is not int for i in idx):
        raise ValueError(f"column 'values': not {n} name indices")
    sets = [None if i is None else names[i] for i in idx]  # IndexError: a name set the block does not hold
    if any(i is not None and i < 0 for i in idx):
        raise ValueError("column 'values': a negative name index")
    flat = _split([-1 if s is None else len(s) for s in sets], data, n, "values")
    out["values"] = [None if s is None else dict(zip(s, v, strict=True)) for s, v in zip(sets, flat)]
    team = cols.get(TEAM_FIELD) if version >= 3 else None
    if team is not None and (not isinstance(team, (list, tuple)) or len(team) != n):
        raise ValueError(f"column 'team': not {n} entries")
    recs = [dict(zip(FIELDS, row)) for row in zip(*(out[f] for f in FIELDS))]
    for i, r in enumerate(recs):
        r["instance"], r["replica"] = instance, replica
        r[TEAM_FIELD] = None if team is None or team[i] is None else team_members(team[i])
    return recs


# ---------------------------------------------------------------- format 3: team records
# One call of a group's vmapped team program (team_requests.py) is one ``team`` record: the shared
# inputs in the record's own fields (seq, t, x, dt, at, latency_us; agent: the members' names joined
# by ","), and in the ``team`` column the members in the request's order, each as a single decision
# record holds it, plus the group (the team program's agents, in its order), so that replay can
# rebuild the same TeamFilter and recompute the whole team decision.
def team_payload(group, members, latency_us: float) -> dict:
    """A team record's ``team`` entry from ``members`` = ``[(agent, seq, u_des, reply), ...]`` (the
    request's order): built by the deciding thread, bytes and tuples only (nothing of the replies is
    held: a reply may be cached and sent again). The wire form::

        {"group": [agents], "agents": [agents], "seq": [ints], "u_des": [lengths, f64 bytes],
         "u": [lengths, f64 bytes], "values": [name indices, f64 bytes], "names": [[constraint names], ...],
         "active": [[rows], ...], "status": [...], "fallback": [...], "intervening": [...], "latency_us": float}
    """
    replies = list(map(operator.itemgetter(3), members))
    us = list(map(operator.itemgetter("u"), replies))
    values = list(map(operator.itemgetter("values"), replies))
    keys = list(map(tuple, values))  # each member's constraint names (one set for a group, but a fail-safe's none)
    index = {k: i for i, k in enumerate(dict.fromkeys(keys))}
    u_des = list(map(operator.itemgetter(2), members))  # each a 1-D float64 array (team_requests' checked u_des)
    # a few C loops for the whole team, not Python work a member (the deciding thread pays this)
    return {"group": tuple(group), "agents": tuple(map(operator.itemgetter(0), members)),
            "seq": tuple(map(operator.itemgetter(1), members)),
            "u_des": (tuple(map(len, u_des)), _le(np.concatenate(u_des, dtype=np.float64))),
            "u": (tuple(map(len, us)), _floats(list(itertools.chain.from_iterable(us)))),
            "values": (tuple(map(index.__getitem__, keys)),
                       _floats(list(itertools.chain.from_iterable(map(dict.values, values))))),
            "names": tuple(map(list, index)), "active": tuple(map(tuple, map(operator.itemgetter("active"), replies))),
            "status": tuple(map(operator.itemgetter("status"), replies)),
            "fallback": tuple(map(operator.itemgetter("fallback"), replies)),
            "intervening": tuple(map(operator.itemgetter("intervening"), replies)), "latency_us": float(latency_us)}


class TeamDecision(tuple):
    """A queued team record's ``(group, members, latency_us)``, ``members`` as :func:`team_payload`
    takes them: the writer builds the payload (:func:`columns`), not the deciding thread. Why: in
    the served loop the payload's few dozen C calls cost the deciding thread about 30 µs a 5-agent
    team request (each 0.5 to 1.5 µs there), on its reply's latency; holding the members' replies
    until the writer came is safe because nothing changes a reply once it is decided (it may be
    cached and sent again, as it is)."""

    __slots__ = ()


def put_team_records(record, members, req, latency_us: float) -> None:
    """Hand one team record per team program call to ``record`` (the host's ``_record``): of
    ``members`` (team_requests' checked members, the caller holding their locks) those a team
    program decided (``.team``: the group's agents), grouped by group, in the request's order."""
    parts: dict[tuple, list] = {}
    for m in members:
        if m.team is not None:
            parts.setdefault(m.team, []).append(m)
    order = {a: i for i, a in enumerate(req.entries)}
    for group, part in parts.items():
        part.sort(key=lambda m: order[m.name])
        team = TeamDecision((group, tuple([(m.name, m.seq, m.u_des, m.entry) for m in part]), latency_us))
        record(TEAM, OP_TEAM, ",".join(m.name for m in part), req.seq, req.t, req.x, None, req.dt, team)


def team_members(payload: Any) -> dict:
    """A team record's ``team`` entry as read: ``{"group": [...], "agents": [{member}, ...],
    "latency_us"}``, each member a map of :data:`TEAM_MEMBER_FIELDS` (vectors as lists of floats);
    ``{"error": why}`` for an entry that is not whole (cut short, lengths that disagree): replay
    reports it at its record instead of recomputing it."""
    try:
        if not isinstance(payload, dict):
            raise TypeError(f"a {type(payload).__name__}, not a map")
        agents, group = payload["agents"], payload["group"]
        if not isinstance(agents, list) or not agents or not all(isinstance(a, str) for a in agents):
            raise ValueError("'agents' is not a list of agent names")
        if not isinstance(group, list) or not all(isinstance(a, str) for a in group):
            raise ValueError("'group' is not a list of agent names")
        n = len(agents)
        cols = {"agent": agents}
        for f in ("seq", "active", "status", "fallback", "intervening"):
            col = payload[f]
            if not isinstance(col, list) or len(col) != n:
                raise ValueError(f"'{f}' has {len(col) if isinstance(col, list) else type(col).__name__} entries "
                                 f"for {n} agents")
            cols[f] = col
        cols["u_des"] = _split(*payload["u_des"], n, "team.u_des")
        cols["u"] = _split(*payload["u"], n, "team.u")
        idx, data = payload["values"]
        names = payload["names"]
        if not isinstance(idx, list) or len(idx) != n or any(type(i) is not int or not 0 <= i < len(names) for i in idx):
            raise ValueError(f"'values': not {n} name indices into {len(names)} name sets")
        flat = _split([len(names[i]) for i in idx], data, n, "team.values")
        cols["values"] = [dict(zip(names[i], v, strict=True)) for i, v in zip(idx, flat)]
        members = [dict(zip(TEAM_MEMBER_FIELDS, row)) for row in zip(*(cols[f] for f in TEAM_MEMBER_FIELDS))]
        return {"group": group, "agents": members, "latency_us": payload.get("latency_us")}
    except (ValueError, TypeError, KeyError, IndexError, AttributeError) as exc:
        return {"error": f"a team record that is not whole ({type(exc).__name__}: {exc})"}


class AuditFormatError(ValueError):
    """A log that is not a readable audit log (bad magic, CRC, payload, header): the file and byte offset."""


def _plain(obj: Any) -> Any:
    """msgpack's fallback for values it does not pack itself (numpy arrays and scalars, anything else as text)."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return str(obj)


def pack(obj: Any) -> bytes:
    """One payload (a float is always float64: never narrowed)."""
    return msgpack.packb(obj, use_bin_type=True, default=_plain)


def frame(obj: Any) -> bytes:
    """One frame: header, then the msgpack payload."""
    body = pack(obj)
    return _FRAME.pack(MAGIC, len(body), zlib.crc32(body)) + body


@dataclass
class LogFile:
    """One audit file as read: its header, its records in file order, and how it ended."""

    path: str
    header: dict
    records: list[dict] = field(default_factory=list)
    dropped: dict[str, int] = field(default_factory=dict)  # records the service counted as lost, per agent
    truncated_at: int | None = None  # byte offset of an incomplete last frame (None: the file ends on a frame)
    truncated_bytes: int = 0


def read_frames(data: bytes, path: str) -> tuple[list[dict], int | None]:
    """Every complete frame's payload, and the offset of an incomplete last frame (None if none).
    Raises AuditFormatError for a complete frame that is damaged."""
    out, off, n = [], 0, len(data)
    while off < n:
        if n - off < FRAME_OVERHEAD:
            return out, off
        magic, length, crc = _FRAME.unpack_from(data, off)
        if magic != MAGIC:
            raise AuditFormatError(f"{path}: byte {off}: not an audit frame (magic {magic!r}, expected {MAGIC!r})")
        start = off + FRAME_OVERHEAD
        if start + length > n:
            return out, off
        body = data[start:start + length]
        if zlib.crc32(body) != crc:
            raise AuditFormatError(f"{path}: byte {off}: the frame's CRC does not match its {length} bytes (damaged)")
        try:
            obj = msgpack.unpackb(body, raw=False, strict_map_key=False)
        except Exception as exc:  # noqa: BLE001 - any decoder failure is a bad log
            raise AuditFormatError(f"{path}: byte {off}: the frame is not msgpack: {exc}") from None
        if not isinstance(obj, dict) or obj.get("kind") not in ("header", "block"):
            raise AuditFormatError(f"{path}: byte {off}: a frame is neither a header nor a block")
        out.append(obj)
        off = start + length
    return out, None


def read_log(path: str) -> LogFile:
    """Read one audit file; raises AuditFormatError (or OSError) for a file that is not a readable log.
    An incomplete last frame is no error: it is reported in ``truncated_at``."""
    with open(path, "rb") as fh:
        data = fh.read()
    frames, cut = read_frames(data, path)
    if not frames:
        raise AuditFormatError(f"{path}: no complete header frame (empty or truncated before its header)")
    header = frames[0]
    if header.get("kind") != "header":
        raise AuditFormatError(f"{path}: the first frame is not a header")
    version = header.get("format")
    if version not in READS:
        raise AuditFormatError(f"{path}: audit format {version!r}; this replay reads {', '.join(map(str, READS))}")
    log = LogFile(path, header, truncated_at=cut, truncated_bytes=0 if cut is None else len(data) - cut)
    for i, blk in enumerate(frames[1:], 1):
        if blk.get("kind") != "block" or (version == 1 and not isinstance(blk.get("records"), list)):
            raise AuditFormatError(f"{path}: frame {i} is not a block of records")
        if version == 1:
            recs = _read_v1_block(blk, path, i)
        else:
            try:
                recs = from_columns(blk, blk.get("instance"), blk.get("replica"), version)
            except (ValueError, IndexError, TypeError, KeyError) as exc:
                raise AuditFormatError(f"{path}: frame {i} is not a block of audit records ({exc})") from None
        for rec in recs:
            if rec["kind"] not in KINDS or type(rec["record"]) is not int:
                raise AuditFormatError(f"{path}: frame {i} holds a record of unknown kind or number: "
                                       f"{rec['kind']!r}, {rec['record']!r}")
        log.records.extend(recs)
        for agent, n in (blk.get("dropped") or {}).items():
            log.dropped[str(agent)] = log.dropped.get(str(agent), 0) + int(n)
    return log


def _read_v1_block(blk: dict, path: str, i: int) -> list[dict]:
    """A format-1 block (an array a record): still read, no longer written."""
    names = blk.get("names") or []
    out = []
    for arr in blk["records"]:
        try:
            out.append(dict(from_wire(arr, names, blk.get("instance"), blk.get("replica")), team=None))
        except (ValueError, IndexError, TypeError, struct.error) as exc:
            raise AuditFormatError(f"{path}: frame {i} holds a record that is not an audit record ({exc}): "
                                   f"{arr!r:.200}") from None
    return out
