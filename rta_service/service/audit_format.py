"""The audit log's file format: msgpack frames, each checked by a CRC, one header frame per file.

A file is a sequence of frames. A frame is ``MAGIC`` (4 bytes), the payload length and the payload's
CRC-32 (big-endian unsigned 32-bit each), then the payload: one msgpack map. The first frame of a
file is the header (``{"kind": "header", ...}``: what replay needs to rebuild the filters); every
other frame is a block (``{"kind": "block", "records": [...], "dropped": {agent: n}}``) of the
records the writer flushed together. Why msgpack and not JSON lines: a float64 is carried as its 8
bytes, so NaN, ±inf and every finite value round-trip bit for bit (JSON has no NaN, and orjson
writes it as null), and packing is C code on the writer thread, which shares the GIL with the
deciding threads, so the cheaper the encoding the less a decision waits. The frame length makes a
torn last frame (SIGKILL in the middle of a write) recognisable as a *truncated tail*, the CRC makes
a damaged complete frame recognisable as *corrupt* instead of being decoded into wrong numbers.

Nothing here holds a thread or a file open: :func:`frame` builds bytes, :func:`read_log` reads one
file whole.
"""

from __future__ import annotations

import struct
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
    for i, block in enumerate(frames[1:], 1):
        if block.get("kind") != "block" or not isinstance(block.get("records"), list):
            raise AuditFormatError(f"{path}: frame {i} is not a block of records")
        for rec in block["records"]:
            if not isinstance(rec, dict) or rec.get("kind") not in KINDS or type(rec.get("record")) is not int:
                raise AuditFormatError(f"{path}: frame {i} holds a record that is not an audit record: {rec!r:.200}")
            log.records.append(rec)
        for agent, n in (block.get("dropped") or {}).items():
            log.dropped[str(agent)] = log.dropped.get(str(agent), 0) + int(n)
    return log
