"""The wire protocol of the RTA service: pure message parsing, validation and codecs.

Nothing here touches Zenoh, threads or clocks: every function maps bytes (or
Python values) to values or raises :class:`ProtocolError` with a stable error
code. The service (``host.py``) and the client (``rta_service.service.client``)
share these functions, so both sides agree on the format by construction.
See ``docs/protocol.md`` for the normative description.

Why one file over 500 lines: it is the wire format, read beside docs/protocol.md by whoever writes
a client; the codecs, the field checks and the messages change together (a number the JSON reader
marks is refused by the field checks, a reply built here is encoded here), and splitting them
would put one rule in two places.
"""

from __future__ import annotations

import json
import math
import reprlib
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

# The request encodings, exactly as docs/protocol.md's "Encodings" table lists them: the Zenoh
# encoding string (None: the sender set none) -> the codec. Matched exactly (Zenoh's encodings are
# case-sensitive ids); anything else, a schema suffix (";charset=...") included, is refused.
ENCODING_TABLE = {
    None: JSON,
    JSON: JSON,
    "zenoh/bytes": JSON,  # Zenoh's default when a sender gives a payload and no encoding
    "text/plain": JSON,
    MSGPACK: MSGPACK,
}

# The documented ranges of the sequencing fields (docs/protocol.md, "Filter request / reply").
SEQ_MAX = 2**53 - 1  # seq in [0, SEQ_MAX]: every language's float64 carries it exactly
T_ABS_MAX = 1e10  # s; |t| <= T_ABS_MAX (Unix time in seconds to the year 2286, or any simulation clock)
T_STEP_MAX = 3600.0  # s; t may run ahead of the last accepted t by this plus the service's elapsed time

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
E_RANGE = "out_of_range"  # seq outside [0, SEQ_MAX], |t| > T_ABS_MAX, or t too far ahead of the last accepted t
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
    E_RANGE,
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
NONFINITE_FIELD = "nonfinite"  # strict-JSON replies: the fields whose non-finite value was written as null
# A reply's optional "trajectory" field, present only when the filter's backup trajectory did not come from
# its configured propagator for this decision: an external simulator (an FMU) failed mid-rollout and the
# filter's JAX model stood in. Without it such a decision looked exactly like one the FMU's trajectory made.
TRAJECTORY_FIELD = "trajectory"
TRAJECTORY_MODEL_FALLBACK = "model_fallback"


MESSAGE_MAX = 512  # characters: the most an error reply's "message" holds (the rest is cut, and says so)

# How an error message shows a bad value: bounded, whatever the sender put there (a 10 MB string or
# a deeply nested array is not echoed back whole).
_SHOW = reprlib.Repr()
_SHOW.maxstring = _SHOW.maxother = 60
_SHOW.maxlevel = 3


def show(value: Any) -> str:
    """A short, bounded ``repr`` of a received value, for an error message."""
    return _SHOW.repr(value)


def bounded(message: str) -> str:
    """``message`` cut to :data:`MESSAGE_MAX` characters (a cut one ends by saying how much was cut)."""
    if len(message) <= MESSAGE_MAX:
        return message
    keep = MESSAGE_MAX - 40  # the tail below is at most 32 characters (a cut count of up to 10 digits)
    return f"{message[:keep]}... ({len(message) - keep} more characters)"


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
    """Map a Zenoh encoding (or its string, or None) to JSON / MSGPACK (:data:`ENCODING_TABLE`).

    Anything not in the table, e.g. ``text/json``, ``APPLICATION/JSON``,
    ``application/json;charset=utf-16`` or ``application/x-msgpack``, raises
    ``unsupported_encoding``.
    """
    key = None if encoding is None else str(encoding)
    codec = ENCODING_TABLE.get(key)
    if codec is None:
        raise ProtocolError(E_ENCODING, f"unsupported encoding {key!r}; use application/json or application/msgpack")
    if codec == MSGPACK and _msgpack is None:
        raise ProtocolError(E_ENCODING, "msgpack is not installed on the service")
    return codec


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


class _BeyondFloat64:
    """What the JSON reader makes of a number literal float64 cannot hold: an integer of more than
    400 digits (Python refuses to convert over 4300 and would raise) or a float literal that
    rounds to infinity (``1e400``). The field checks refuse it as ``bad_type``, naming the field."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "<number literal beyond float64>"


BEYOND_FLOAT64 = _BeyondFloat64()
_INT_DIGITS_MAX = 400  # digits: past float64's range (1.8e308) long before, and far below Python's 4300 limit


def _json_int(literal: str):
    return BEYOND_FLOAT64 if len(literal) > _INT_DIGITS_MAX else int(literal)


def _json_float(literal: str):
    f = float(literal)
    return f if math.isfinite(f) else BEYOND_FLOAT64  # NaN/Infinity literals come via parse_constant, not here


def _finite_sum(values) -> bool:
    # Overflow to inf only sends a finite message down the slower (still exact) path.
    return math.isfinite(sum(values))


def loads(payload: bytes, encoding: str = JSON) -> Any:
    """Deserialize a message; raises ``decode_error``.

    JSON is UTF-8 without a byte-order mark (UTF-16/32 and BOM-prefixed bodies are refused);
    the ``NaN``/``Infinity`` literals are read (and rejected later, as ``nonfinite``)."""
    if not payload:
        raise ProtocolError(E_DECODE, "empty payload")
    try:
        if encoding == MSGPACK:
            return _msgpack.unpackb(payload, raw=False, strict_map_key=False)
        try:
            return orjson.loads(payload)
        except orjson.JSONDecodeError:  # strict JSON only: NaN/Infinity literals are rejected later, with their own code
            text = payload.decode("utf-8")  # strict: json.loads would guess UTF-16/32 from the bytes
            if text.startswith("\ufeff"):
                raise ValueError("a byte-order mark is not allowed (UTF-8 JSON without BOM)") from None
            return json.loads(text, parse_int=_json_int, parse_float=_json_float)
    except Exception as exc:  # noqa: BLE001 - any decoder failure is a decode error
        name = "msgpack" if encoding == MSGPACK else "UTF-8 JSON"
        raise ProtocolError(E_DECODE, bounded(f"payload is not valid {name}: {str(exc) or type(exc).__name__}")) from None


def error_payload(code: str, message: str, encoding: str = JSON) -> bytes:
    """The body of an error reply: ``{"error": code, "message": text}`` (at most :data:`MESSAGE_MAX` characters)."""
    return dumps({"v": PROTOCOL_VERSION, "error": code, "message": bounded(message)}, encoding)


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
        raise ProtocolError(E_VERSION, f"unsupported protocol version {show(v)}; this service speaks v={PROTOCOL_VERSION}")


_INT64_MIN, _UINT64_MAX = -(2**63), 2**64 - 1  # what msgpack (and orjson) carry as an integer


def get_int(obj: Mapping[str, Any], name: str) -> int:
    v = _require(obj, name)
    if v is BEYOND_FLOAT64:
        raise ProtocolError(E_TYPE, f"field {name!r} is an integer literal beyond 64 bits")
    if type(v) is not int:
        raise ProtocolError(E_TYPE, f"field {name!r} must be an integer, got {type(v).__name__}")
    if not _INT64_MIN <= v <= _UINT64_MAX:  # only the JSON fallback parser builds such an int
        raise ProtocolError(E_TYPE, f"field {name!r} is an integer literal beyond 64 bits")
    return v


def get_seq(obj: Mapping[str, Any]) -> int:
    """``seq``: an integer in ``[0, SEQ_MAX]`` (``out_of_range`` otherwise)."""
    seq = get_int(obj, "seq")
    if not 0 <= seq <= SEQ_MAX:
        raise ProtocolError(E_RANGE, f"seq {seq} is outside [0, 2**53 - 1]")
    return seq


def get_float(obj: Mapping[str, Any], name: str) -> float:
    v = _require(obj, name)
    if v is BEYOND_FLOAT64:
        raise ProtocolError(E_TYPE, f"field {name!r} is a number literal beyond float64")
    if not _is_number(v):
        raise ProtocolError(E_TYPE, f"field {name!r} must be a number, got {type(v).__name__}")
    if type(v) is not float and not _fits_float(v):
        raise ProtocolError(E_TYPE, f"field {name!r} is an integer literal beyond float64")
    f = float(v)
    if not math.isfinite(f):
        raise ProtocolError(E_NONFINITE, f"field {name!r} is not finite ({f})")
    return f


def get_time(obj: Mapping[str, Any]) -> float:
    """``t``: a finite number with ``|t| <= T_ABS_MAX`` (``out_of_range`` otherwise). How far it may
    run ahead of the last accepted ``t`` is the rule of :func:`rta_service.service.agent.check_time`."""
    t = get_float(obj, "t")
    if abs(t) > T_ABS_MAX:
        raise ProtocolError(E_RANGE, f"t {t} is outside [-{T_ABS_MAX:g}, {T_ABS_MAX:g}] s")
    return t


def get_flag(obj: Mapping[str, Any], name: str) -> bool:
    """An optional boolean field (absent: False)."""
    v = obj.get(name, False)
    if type(v) is not bool:
        raise ProtocolError(E_TYPE, f"field {name!r} must be true or false, got {type(v).__name__}")
    return v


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
            if e is BEYOND_FLOAT64:
                raise ProtocolError(E_TYPE, f"{name}[{i}] is a number literal beyond float64")
            if not _is_number(e):
                raise ProtocolError(E_TYPE, f"{name}[{i}] must be a number, got {type(e).__name__}")
    try:
        arr = np.array(v, dtype=np.float64)
    except OverflowError:  # an integer literal beyond float64
        bad = next(i for i, e in enumerate(v) if not _fits_float(e))
        raise ProtocolError(E_TYPE, f"{name}[{bad}] is an integer literal beyond float64") from None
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
    strict_json: bool = False  # reply in strict JSON (non-finite numbers as null, listed in "nonfinite")


_FLOATS_ONLY = frozenset((float,))  # exact: an int entry (maybe beyond float64) takes the full checks


def _plain_filter_request(obj: Any, state_dim: int, control_dim: int) -> FilterRequest | None:
    """The usual request (version 1; an int ``seq`` in range; float ``t`` and ``dt``; ``x`` and
    ``u_des`` lists of floats of the right lengths, every number finite, ``|t| <= T_ABS_MAX``,
    ``dt > 0``; ``strict_json`` absent or a bool) in a few C-level passes; None for anything
    else, which :func:`parse_filter_request`'s field checks then refuse with its code (or accept:
    an int entry, a sum that overflows). It accepts only what those checks accept."""
    if type(obj) is not dict:
        return None
    get = obj.get
    v, seq, t, x, u, dt, strict = get("v"), get("seq"), get("t"), get("x"), get("u_des"), get("dt"), get("strict_json", False)
    if not (type(v) is int and v == PROTOCOL_VERSION and type(seq) is int and 0 <= seq <= SEQ_MAX
            and type(t) is float and type(dt) is float and type(strict) is bool
            and type(x) is list and len(x) == state_dim and type(u) is list and len(u) == control_dim
            and _FLOATS_ONLY.issuperset(map(type, x)) and _FLOATS_ONLY.issuperset(map(type, u))):
        return None
    # a NaN or inf anywhere makes its sum non-finite (and so does an overflow: the full checks then decide)
    if not (math.isfinite(t + dt + sum(x) + sum(u)) and abs(t) <= T_ABS_MAX and dt > 0.0):
        return None
    return FilterRequest(seq, t, np.fromiter(x, np.float64, state_dim), np.fromiter(u, np.float64, control_dim), dt, strict)


def parse_filter_request(obj: Any, state_dim: int, control_dim: int) -> FilterRequest:
    """Validate a decoded filter request (``{"v","seq","t","x","u_des","dt"}``, ``"strict_json"`` optional)."""
    plain = _plain_filter_request(obj, state_dim, control_dim)
    if plain is not None:
        return plain
    check_version(obj)
    seq = get_seq(obj)
    t = get_time(obj)
    x = get_vector(obj, "x", state_dim)
    u_des = get_vector(obj, "u_des", control_dim)
    dt = get_float(obj, "dt")
    if dt <= 0.0:
        raise ProtocolError(E_DT, f"dt must be > 0, got {dt}")
    return FilterRequest(seq, t, x, u_des, dt, get_flag(obj, "strict_json"))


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


def encode_reply(reply: Mapping[str, Any], encoding: str = JSON, *, strict_json: bool = False) -> bytes:
    """A reply or ``safe`` message, serialized (the fast encoder whenever every number is finite).

    ``strict_json`` (JSON only; msgpack carries NaN and ±inf as float64): every non-finite number is
    written as ``null`` and the message gets ``"nonfinite"``, the list of those fields' paths."""
    if strict_json and encoding == JSON:
        return dumps_strict(reply, listed=True)
    return dumps(reply, encoding, finite=_finite_sum(list(reply["u"]) + list(reply["values"].values()) + [reply["latency_us"]]))


def strict_copy(obj: Any, path: str = "", found: list[str] | None = None) -> tuple[Any, list[str]]:
    """``obj`` with every non-finite float replaced by None, and the paths of those floats
    (``values.wall``, ``u[1]``, ``layout.agents.a1.control_upper[0]``)."""
    found = [] if found is None else found
    if isinstance(obj, float):
        if math.isfinite(obj):
            return float(obj), found  # a numpy float64 too (orjson writes only plain floats)
        found.append(path)
        return None, found
    if isinstance(obj, Mapping):
        return {k: strict_copy(v, f"{path}.{k}" if path else str(k), found)[0] for k, v in obj.items()}, found
    if isinstance(obj, (list, tuple)):
        return [strict_copy(v, f"{path}[{i}]", found)[0] for i, v in enumerate(obj)], found
    return obj, found


def dumps_strict(obj: Mapping[str, Any], *, listed: bool = False) -> bytes:
    """Strict JSON (RFC 8259: no NaN/Infinity literals): non-finite numbers as null; ``listed``
    adds the field ``"nonfinite"`` with their paths (empty when there were none)."""
    clean, found = strict_copy(obj)
    if listed:
        clean[NONFINITE_FIELD] = found
    return orjson.dumps(clean)


@dataclass(frozen=True)
class StateUpdate:
    t: float
    x: np.ndarray  # own part (len of the agent slice) or the full state
    shared: np.ndarray | None


def parse_state_update(obj: Any, own_dim: int, state_dim: int, shared_dim: int) -> StateUpdate:
    """``{"v":1, "t":float, "x":[own part | full state], "shared":[...]?}``."""
    check_version(obj)
    t = get_time(obj)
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
    strict_json: bool = False  # publish the safe command in strict JSON


def parse_desired(obj: Any, control_dim: int) -> DesiredCommand:
    """``{"v":1, "seq":int, "t":float, "u_des":[...], "dt":float}`` (``"strict_json"`` optional)."""
    check_version(obj)
    seq = get_seq(obj)
    t = get_time(obj)
    u_des = get_vector(obj, "u_des", control_dim)
    dt = get_float(obj, "dt")
    if dt <= 0.0:
        raise ProtocolError(E_DT, f"dt must be > 0, got {dt}")
    return DesiredCommand(seq, t, u_des, dt, get_flag(obj, "strict_json"))


def _tolist(a) -> list[float]:
    return np.asarray(a, dtype=np.float64).ravel().tolist()


def result_to_reply(seq: int, result: Any, latency_us: float) -> dict:
    """A reply (and ``safe`` stream) message from a filter result object.

    ``intervening`` (docs/protocol.md, "Filter request / reply"): the command is not the desired one passed through,
    i.e. the filter moved it (``‖u − u_des‖ > ε``) **or** its own decision was not used (``fallback``
    set, or ``status`` not ``"ok"``), even when the replacement happens to equal ``u_des``.
    ``active``: the rows the filter reports binding for its own decision, whatever ``intervening``
    is; empty when a fallback replaced that decision. ``trajectory`` (optional): ``"model_fallback"``
    when the filter's external propagator failed and its JAX model made this decision's trajectory."""
    if type(result) is FilterResult:  # the library's own result: wire types, and these definitions already
        u, active, values = result.u.tolist(), list(result.active), result.values
        intervening, status, fallback = result.intervening, result.status, result.fallback
    else:  # another filter's result object: the definitions are applied here
        u = _tolist(result.u)
        active = [str(a) for a in (getattr(result, "active", None) or ())]
        values = {str(k): float(v) for k, v in (getattr(result, "values", None) or {}).items()}
        intervening, status = bool(result.intervening), str(result.status)
        fallback = None if result.fallback is None else str(result.fallback)
        if fallback is not None or status != "ok":
            intervening = True
            if fallback is not None:
                active = []
    reply = {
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
    if getattr(result, "trajectory", None) == TRAJECTORY_MODEL_FALLBACK:
        reply[TRAJECTORY_FIELD] = TRAJECTORY_MODEL_FALLBACK
    return reply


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


_REPLY_FIELD_SET = frozenset(REPLY_FIELDS)
_STR_TYPE = frozenset((str,))
_VALUE_TYPES = frozenset((float, int, type(None)))  # a constraint value's usual exact types (bool is not one)


def parse_reply(obj: Any) -> dict:
    """Validate a reply or ``safe`` message (client side) before anything of it is used; raises
    ProtocolError. Fail closed: a command ``u`` that is not a list of finite numbers (a non-finite
    entry, a strict-JSON ``null``, a string) is refused, never handed on to be applied."""
    check_version(obj)
    if not _REPLY_FIELD_SET.issubset(obj.keys()):  # one C-level pass; the loop names the first missing
        for f in REPLY_FIELDS:
            if f not in obj:
                raise ProtocolError(E_MISSING, f"reply lacks field {f!r}")
    get_int(obj, "seq")
    u = obj["u"]
    if not isinstance(u, list) or not u:
        raise ProtocolError(E_TYPE, f"reply field 'u' must be a non-empty array of numbers, got {show(u)}")
    # the usual command (plain floats, a finite sum: every entry finite) in one C-level pass;
    # anything else (an int, a NaN, a sum that overflows) by get_vector's full check
    if not (_FLOATS_ONLY.issuperset(map(type, u)) and math.isfinite(sum(u))):
        get_vector(obj, "u", len(u))  # every entry a finite number
    if type(obj["intervening"]) is not bool:
        raise ProtocolError(E_TYPE, f"reply field 'intervening' must be true or false, got {show(obj['intervening'])}")
    active = obj["active"]
    if not isinstance(active, list) or not (_STR_TYPE.issuperset(map(type, active))
                                            or all(isinstance(a, str) for a in active)):
        raise ProtocolError(E_TYPE, f"reply field 'active' must be an array of names, got {show(active)}")
    values = obj["values"]  # constraint values may be non-finite (or null, in strict JSON)
    if not isinstance(values, dict) or not (_VALUE_TYPES.issuperset(map(type, values.values()))
                                            or all(v is None or _is_number(v) for v in values.values())):
        raise ProtocolError(E_TYPE, f"reply field 'values' must map names to numbers, got {show(values)}")
    if not isinstance(obj["status"], str) or not (obj["fallback"] is None or isinstance(obj["fallback"], str)):
        raise ProtocolError(E_TYPE, "reply fields 'status' (a name) and 'fallback' (a name or null) have wrong types")
    if not _is_number(obj["latency_us"]):
        raise ProtocolError(E_TYPE, f"reply field 'latency_us' must be a number, got {show(obj['latency_us'])}")
    return obj
