"""The audit log's file format: msgpack frames, each checked by a CRC, one header frame per file.

A file is a sequence of frames. A frame is ``MAGIC`` (4 bytes), the payload length and the payload's
CRC-32 (big-endian unsigned 32-bit each), then the payload: one msgpack map. The first frame of a
file is the header (``{"kind": "header", ...}``: what replay needs to rebuild the filters); every
other frame is a block of the records the writer flushed together::

    {"kind": "block", "records": [[...], ...], "names": [[constraint names], ...],
     "instance": zid, "replica": {...} | None, "dropped": {agent: n}}

A record on the wire is an array in :data:`FIELDS` order; its vectors (``x``, ``u_des``, ``u``,
the ``values``) are raw little-endian float64 bytes, and ``values`` is ``[i, bytes]`` with the
names in the block's ``names[i]`` (a block names each set of constraints once). Why msgpack and not
JSON lines: a float64 is carried as its 8 bytes, so NaN, ±inf and every finite value round-trip
bit for bit (JSON has no NaN, and orjson writes it as null); and the writer thread shares the GIL
with the deciding threads, so its encoding must be cheap: raw vectors and positional records cost
it a few microseconds a record where a map of Python floats cost several times that. The frame
length makes a torn last frame (SIGKILL in the middle of a write) recognisable as a *truncated
tail*, the CRC makes a damaged complete frame recognisable as *corrupt* instead of being decoded
into wrong numbers. :func:`read_log` turns every record into a map of :data:`FIELDS` (plus its
block's ``instance`` and ``replica``), vectors as lists of floats.

Nothing here holds a thread or a file open: :func:`frame` builds bytes, :func:`read_log` reads one
file whole.
"""

from __future__ import annotations

import struct
import sys
import zlib
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

FORMAT_VERSION = 1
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
KINDS = (DECIDE, RETRY, FAIL_SAFE, WATCHDOG, RESET, REFUSED)

# The ops a record came from (its "op"): which message was answered.
OP_FILTER, OP_DESIRED, OP_WATCHDOG, OP_RESET = "filter", "desired", "watchdog", "reset"

# A record on the wire: an array in this order (docs/audit.md, "Format").
FIELDS = ("kind", "record", "op", "agent", "seq", "t", "at", "dt", "x", "u_des", "u", "values", "active", "status",
          "fallback", "intervening", "latency_us", "stale", "code", "message")
VECTORS = ("x", "u_des", "u")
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
    """A record map as its wire array (``names``: the block's table of constraint-name sets, extended)."""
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
    """A wire array as a record map (raises ValueError / IndexError / TypeError when it is not one)."""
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
    """A block payload from record maps (the slow path, for tools and tests; the writer builds its own)."""
    names: dict[tuple, int] = {}
    wire = [to_wire(r, names) for r in records]
    return {"kind": "block", "records": wire, "names": [list(k) for k in names], "instance": instance,
            "replica": replica, "dropped": dict(dropped or {})}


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
    if header.get("format") != FORMAT_VERSION:
        raise AuditFormatError(f"{path}: audit format {header.get('format')!r}; this replay reads {FORMAT_VERSION}")
    log = LogFile(path, header, truncated_at=cut, truncated_bytes=0 if cut is None else len(data) - cut)
    for i, blk in enumerate(frames[1:], 1):
        if blk.get("kind") != "block" or not isinstance(blk.get("records"), list):
            raise AuditFormatError(f"{path}: frame {i} is not a block of records")
        names = blk.get("names") or []
        for arr in blk["records"]:
            try:
                rec = from_wire(arr, names, blk.get("instance"), blk.get("replica"))
            except (ValueError, IndexError, TypeError, struct.error) as exc:
                raise AuditFormatError(f"{path}: frame {i} holds a record that is not an audit record ({exc}): "
                                       f"{arr!r:.200}") from None
            if rec["kind"] not in KINDS or type(rec["record"]) is not int:
                raise AuditFormatError(f"{path}: frame {i} holds a record of unknown kind: {arr!r:.200}")
            log.records.append(rec)
        for agent, n in (blk.get("dropped") or {}).items():
            log.dropped[str(agent)] = log.dropped.get(str(agent), 0) + int(n)
    return log
