"""The wire protocol of the RTA service: pure message parsing, validation and codecs.

Nothing here touches Zenoh, threads or clocks: every function maps bytes (or
Python values) to values or raises :class:`ProtocolError` with a stable error
code. The service (``host.py``) and the client (``rta_service.service.client``)
share these functions, so both sides agree on the format by construction.
See ``docs/protocol.md`` for the normative description.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import orjson

from rta_service.filters.object_form import any_nonfinite as _any_nonfinite
from rta_service.filters.records import FilterResult

try:  # optional compact binary encoding
    import msgpack as _msgpack
except ImportError:  # pragma: no cover - msgpack is normally installed
    _msgpack = None

PROTOCOL_VERSION = 1

JSON = "application/json"
MSGPACK = "application/msgpack"
ENCODINGS = (JSON, MSGPACK) if _msgpack is not None else (JSON,)

# ---------------------------------------------------------------------------
# Error codes (stable strings; documented in docs/protocol.md)
# ---------------------------------------------------------------------------
E_DECODE = "decode_error"  # payload is not valid JSON / msgpack, or empty
E_ENCODING = "unsupported_encoding"  # request encoding is neither JSON nor msgpack
E_NOT_OBJECT = "not_an_object"  # payload decodes, but not to a map/object
E_VERSION = "unsupported_version"  # "v" missing-handled separately; v != 1
E_MISSING = "missing_field"  # a required field is absent
E_TYPE = "bad_type"  # a field has the wrong type
E_LENGTH = "wrong_length"  # x / u_des has the wrong number of entries
E_NONFINITE = "nonfinite"  # NaN or inf in x, u_des, t or dt
E_DT = "bad_dt"  # dt <= 0
E_UNKNOWN_AGENT = "unknown_agent"  # the key names an agent this service does not serve
E_SEQ = "seq_regression"  # seq is lower than (or equal to, with a different payload) the last one
E_TIME = "time_regression"  # t is older than the last accepted request's t
E_INVALID_INPUT = "invalid_input"  # the filter rejected the input (InvalidInputError)
E_INTERNAL = "internal_error"  # an unexpected failure inside the service (never a crash)

ERROR_CODES = (
    E_DECODE,
    E_ENCODING,
    E_NOT_OBJECT,
    E_VERSION,
    E_MISSING,
    E_TYPE,
    E_LENGTH,
    E_NONFINITE,
    E_DT,
    E_UNKNOWN_AGENT,
    E_SEQ,
    E_TIME,
    E_INVALID_INPUT,
    E_INTERNAL,
)

# Statuses the service itself sets (besides the filter's own statuses).
STATUS_FAIL_SAFE = "fail_safe"
FALLBACK_WATCHDOG = "watchdog"
FALLBACK_INTERNAL = "internal_error"
FALLBACK_NO_STATE = "no_state"
FALLBACK_STALE = "stale_state"  # streaming: a state part other than the agent's own is past its deadline

REPLY_FIELDS = ("v", "seq", "u", "intervening", "active", "values", "status", "fallback", "latency_us")


class ProtocolError(ValueError):
    """A request that cannot be served; ``code`` is one of :data:`ERROR_CODES`."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


# ---------------------------------------------------------------------------
# Codecs
# ---------------------------------------------------------------------------
def normalize_encoding(encoding: Any) -> str:
    """Map a Zenoh encoding (or its string, or None) to JSON / MSGPACK.

    No encoding, ``zenoh/bytes``, ``text/plain`` and ``application/json``
    all mean JSON (the default); ``application/msgpack`` (and
    ``application/x-msgpack``) mean msgpack. Anything else raises
    ``unsupported_encoding``.
    """
    if encoding is None:
        return JSON
    s = str(encoding).split(";", 1)[0].strip().lower()
    if s in ("", "application/json", "zenoh/bytes", "text/plain", "text/json", "zenoh/string"):
        return JSON
    if s in ("application/msgpack", "application/x-msgpack"):
        if _msgpack is None:
            raise ProtocolError(E_ENCODING, "msgpack is not installed on the service")
        return MSGPACK
    raise ProtocolError(E_ENCODING, f"unsupported encoding {s!r}; use application/json or application/msgpack")


def dumps(obj: Mapping[str, Any], encoding: str = JSON, *, finite: bool = False) -> bytes:
    """Serialize a message (plain Python values) in the given encoding.

    ``finite=True`` promises that no float in ``obj`` is NaN/inf and takes the
    fast encoder (orjson, ~15x faster here); it would write such a float as
    ``null``, whereas this protocol writes the ``NaN``/``Infinity`` literals.
    """
    if encoding == MSGPACK:
        return _msgpack.packb(obj, use_bin_type=True)
    if finite:
        return orjson.dumps(obj)
    return json.dumps(obj, separators=(",", ":"), allow_nan=True).encode()


def _finite_sum(values) -> bool:
    # Overflow to inf only sends a finite message down the slower (still exact) path.
    return math.isfinite(sum(values))


def loads(payload: bytes, encoding: str = JSON) -> Any:
    """Deserialize a message; raises ``decode_error``."""
    if not payload:
        raise ProtocolError(E_DECODE, "empty payload")
    try:
        if encoding == MSGPACK:
            return _msgpack.unpackb(payload, raw=False, strict_map_key=False)
        try:
            return orjson.loads(payload)
        except orjson.JSONDecodeError:  # strict JSON only: NaN/Infinity literals are rejected later, with their own code
            return json.loads(payload)
    except Exception as exc:  # noqa: BLE001 - any decoder failure is a decode error
        name = "msgpack" if encoding == MSGPACK else "JSON"
        raise ProtocolError(E_DECODE, f"payload is not valid {name}: {exc}") from None


def error_payload(code: str, message: str, encoding: str = JSON) -> bytes:
    """The body of an error reply: ``{"error": code, "message": text}``."""
    return dumps({"v": PROTOCOL_VERSION, "error": code, "message": message}, encoding)


def parse_error(payload: bytes, encoding: Any = None) -> tuple[str, str]:
    """Inverse of :func:`error_payload`, lenient (for clients)."""
    try:
        obj = loads(payload, normalize_encoding(encoding))
        return str(obj.get("error", E_INTERNAL)), str(obj.get("message", ""))
    except Exception:  # noqa: BLE001
        return E_INTERNAL, payload.decode(errors="replace") if payload else ""


# ---------------------------------------------------------------------------
# Field validation
# ---------------------------------------------------------------------------
def _require(obj: Mapping[str, Any], name: str) -> Any:
    if name not in obj:
        raise ProtocolError(E_MISSING, f"missing field {name!r}")
    return obj[name]


_PLAIN_NUMBER_TYPES = frozenset((float, int))  # exact types: bool (an int subclass) is not a number here


def _is_number(v: Any) -> bool:
    return type(v) in (float, int) or (isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool))


def check_version(obj: Any) -> None:
    if not isinstance(obj, dict):
        raise ProtocolError(E_NOT_OBJECT, f"message must be an object/map, got {type(obj).__name__}")
    v = _require(obj, "v")
    if type(v) is not int or v != PROTOCOL_VERSION:
        raise ProtocolError(E_VERSION, f"unsupported protocol version {v!r}; this service speaks v={PROTOCOL_VERSION}")


def get_int(obj: Mapping[str, Any], name: str) -> int:
    v = _require(obj, name)
    if type(v) is not int:
        raise ProtocolError(E_TYPE, f"field {name!r} must be an integer, got {type(v).__name__}")
    return v


def get_float(obj: Mapping[str, Any], name: str) -> float:
    v = _require(obj, name)
    if not _is_number(v):
        raise ProtocolError(E_TYPE, f"field {name!r} must be a number, got {type(v).__name__}")
    f = float(v)
    if not math.isfinite(f):
        raise ProtocolError(E_NONFINITE, f"field {name!r} is not finite ({f})")
    return f


def get_vector(obj: Mapping[str, Any], name: str, lengths: int | tuple[int, ...]) -> np.ndarray:
    """A finite float64 vector of one of the allowed lengths."""
    v = _require(obj, name)
    if not isinstance(v, (list, tuple)):
        raise ProtocolError(E_TYPE, f"field {name!r} must be an array of numbers, got {type(v).__name__}")
    allowed = (lengths,) if isinstance(lengths, int) else tuple(lengths)
    if len(v) not in allowed:
        want = " or ".join(str(n) for n in allowed)
        raise ProtocolError(E_LENGTH, f"field {name!r} has {len(v)} entries, expected {want}")
    if not _PLAIN_NUMBER_TYPES.issuperset(map(type, v)):  # one C-level pass for the usual all-float case
        for i, e in enumerate(v):
            if not _is_number(e):
                raise ProtocolError(E_TYPE, f"{name}[{i}] must be a number, got {type(e).__name__}")
    try:
        arr = np.array(v, dtype=np.float64)
    except OverflowError:  # an integer beyond float64
        bad = next(i for i, e in enumerate(v) if not _fits_float(e))
        raise ProtocolError(E_NONFINITE, f"{name}[{bad}] is too large for a float64") from None
    if _any_nonfinite(arr):
        bad = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise ProtocolError(E_NONFINITE, f"{name}[{bad}] is not finite ({arr[bad]})")
    return arr


def _fits_float(e) -> bool:
    try:
        float(e)
        return True
    except OverflowError:
        return False


# ---------------------------------------------------------------------------
# Messages
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class FilterRequest:
    seq: int
    t: float
    x: np.ndarray
    u_des: np.ndarray
    dt: float


def parse_filter_request(obj: Any, state_dim: int, control_dim: int) -> FilterRequest:
    """Validate a decoded filter request (``{"v","seq","t","x","u_des","dt"}``)."""
    check_version(obj)
    seq = get_int(obj, "seq")
    t = get_float(obj, "t")
    x = get_vector(obj, "x", state_dim)
    u_des = get_vector(obj, "u_des", control_dim)
    dt = get_float(obj, "dt")
    if dt <= 0.0:
        raise ProtocolError(E_DT, f"dt must be > 0, got {dt}")
    return FilterRequest(seq, t, x, u_des, dt)


def decode_filter_request(payload: bytes, encoding: str, state_dim: int, control_dim: int) -> FilterRequest:
    return parse_filter_request(loads(payload, encoding), state_dim, control_dim)


def filter_request(seq: int, t: float, x, u_des, dt: float) -> dict:
    """Build a filter request message (client side)."""
    return {
        "v": PROTOCOL_VERSION,
        "seq": int(seq),
        "t": float(t),
        "x": np.asarray(x, dtype=np.float64).ravel().tolist(),
        "u_des": np.asarray(u_des, dtype=np.float64).ravel().tolist(),
        "dt": float(dt),
    }


def encode_filter_request(seq: int, t: float, x, u_des, dt: float, encoding: str = JSON) -> bytes:
    """:func:`filter_request`, serialized (the fast encoder whenever every number is finite)."""
    msg = filter_request(seq, t, x, u_des, dt)
    return dumps(msg, encoding, finite=_finite_sum(msg["x"] + msg["u_des"] + [msg["t"], msg["dt"]]))


def encode_reply(reply: Mapping[str, Any], encoding: str = JSON) -> bytes:
    """A reply or ``safe`` message, serialized (the fast encoder whenever every number is finite)."""
    return dumps(reply, encoding, finite=_finite_sum(list(reply["u"]) + list(reply["values"].values()) + [reply["latency_us"]]))


@dataclass(frozen=True)
class StateUpdate:
    t: float
    x: np.ndarray  # own part (len of the agent slice) or the full state
    shared: np.ndarray | None


def parse_state_update(obj: Any, own_dim: int, state_dim: int, shared_dim: int) -> StateUpdate:
    """``{"v":1, "t":float, "x":[own part | full state], "shared":[...]?}``."""
    check_version(obj)
    t = get_float(obj, "t")
    x = get_vector(obj, "x", (own_dim, state_dim) if own_dim != state_dim else state_dim)
    shared = None
    if obj.get("shared") is not None:
        shared = get_vector(obj, "shared", shared_dim)
    return StateUpdate(t, x, shared)


@dataclass(frozen=True)
class DesiredCommand:
    seq: int
    t: float
    u_des: np.ndarray
    dt: float


def parse_desired(obj: Any, control_dim: int) -> DesiredCommand:
    """``{"v":1, "seq":int, "t":float, "u_des":[...], "dt":float}``."""
    check_version(obj)
    seq = get_int(obj, "seq")
    t = get_float(obj, "t")
    u_des = get_vector(obj, "u_des", control_dim)
    dt = get_float(obj, "dt")
    if dt <= 0.0:
        raise ProtocolError(E_DT, f"dt must be > 0, got {dt}")
    return DesiredCommand(seq, t, u_des, dt)


def _tolist(a) -> list[float]:
    return np.asarray(a, dtype=np.float64).ravel().tolist()


def result_to_reply(seq: int, result: Any, latency_us: float) -> dict:
    """A reply (and ``safe`` stream) message from a filter result object."""
    if type(result) is FilterResult:  # the library's own result: its fields already have the wire types
        u, active, values = result.u.tolist(), list(result.active), result.values
        intervening, status, fallback = result.intervening, result.status, result.fallback
    else:
        u = _tolist(result.u)
        active = [str(a) for a in (getattr(result, "active", None) or ())]
        values = {str(k): float(v) for k, v in (getattr(result, "values", None) or {}).items()}
        intervening, status = bool(result.intervening), str(result.status)
        fallback = None if result.fallback is None else str(result.fallback)
    return {
        "v": PROTOCOL_VERSION,
        "seq": int(seq),
        "u": u,
        "intervening": intervening,
        "active": active,
        "values": values,
        "status": status,
        "fallback": fallback,
        "latency_us": float(latency_us),
    }


def fail_safe_reply(seq: int, u, reason: str, latency_us: float = 0.0, stale: list[str] | None = None) -> dict:
    """A service-generated fail-safe command (watchdog, internal error, no state, stale state).

    ``stale`` (streaming): the state parts past their deadline, added as the ``stale`` field."""
    reply = {
        "v": PROTOCOL_VERSION,
        "seq": int(seq),
        "u": _tolist(u),
        "intervening": True,
        "active": [],
        "values": {},
        "status": STATUS_FAIL_SAFE,
        "fallback": reason,
        "latency_us": float(latency_us),
    }
    if stale is not None:
        reply["stale"] = list(stale)
    return reply


def parse_reply(obj: Any) -> dict:
    """Light validation of a reply (client side); raises ProtocolError."""
    if not isinstance(obj, dict):
        raise ProtocolError(E_NOT_OBJECT, "reply is not an object")
    for f in REPLY_FIELDS:
        if f not in obj:
            raise ProtocolError(E_MISSING, f"reply lacks field {f!r}")
    return obj
