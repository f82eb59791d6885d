"""Property tests of the service's codec (issue 15, "Reliability campaign"): what
``rta_service.service.protocol`` promises for *every* input, tried with hypothesis, plus the defects
the campaign found in it, each as an example that failed before its fix.

1. round trips: a filter request encoded and decoded (JSON, msgpack) gives the same float64 bits;
   a reply round-trips in JSON (NaN/Infinity literals), msgpack (NaN, ±inf natively) and strict JSON
   (non-finite numbers as ``null``, listed in ``nonfinite``; every finite one exact);
2. a non-finite number in a request is ``nonfinite``, in either codec;
3. any bytes, any field value, any encoding string: the decoders return a valid message or raise
   :class:`ProtocolError` with a documented code, never anything else, and an error reply's message
   is bounded (:data:`MESSAGE_MAX`) whatever was sent.
"""

from __future__ import annotations

import json
import math
import pathlib
import re

import msgpack
import numpy as np
import orjson
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rta_service.service import protocol as P

STATE_DIM, CONTROL_DIM = 7, 2  # the demo scenario's sizes (3 agents in the plane, 2 controls)
OWN_DIM, SHARED_DIM = 2, 1
DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "protocol.md"
# the codes docs/protocol.md's "Errors" table lists (read from the doc, not from the code under test)
DOCUMENTED_CODES = frozenset(re.findall(r"^\| `([a-z_]+)` \|", DOC.read_text().split("## Errors\n", 1)[1].split("\n## ", 1)[0],
                                        flags=re.M))
MESSAGE_MAX = 512  # docs/protocol.md, "Errors": the most characters an error message holds

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

finite = st.floats(allow_nan=False, allow_infinity=False)  # every float64 bit pattern but NaN/inf, -0.0 and subnormals included
nonfinite = st.sampled_from([math.nan, math.inf, -math.inf])
any_float = st.floats()
times = st.floats(min_value=-P.T_ABS_MAX, max_value=P.T_ABS_MAX, allow_nan=False)
periods = st.floats(min_value=5e-324, allow_nan=False, allow_infinity=False)
seqs = st.integers(min_value=0, max_value=2**53 - 1)


def bits(values) -> list[str]:
    return [float(v).hex() for v in np.ravel(values)]


def test_the_documented_codes_are_the_codes():
    assert DOCUMENTED_CODES == set(P.ERROR_CODES) and P.MESSAGE_MAX == MESSAGE_MAX


# ====================================================================== 1. round trips
@SETTINGS
@given(seq=seqs, t=times, x=st.lists(finite, min_size=STATE_DIM, max_size=STATE_DIM),
       u=st.lists(finite, min_size=CONTROL_DIM, max_size=CONTROL_DIM), dt=periods,
       enc=st.sampled_from([P.JSON, P.MSGPACK]))
def test_a_request_round_trips_bit_exactly(seq, t, x, u, dt, enc):
    body = P.encode_filter_request(seq, t, x, u, dt, enc)
    req = P.decode_filter_request(body, enc, STATE_DIM, CONTROL_DIM)
    assert (req.seq, bits([req.t, req.dt]), bits(req.x), bits(req.u_des)) == (seq, bits([t, dt]), bits(x), bits(u))
    assert req.x.dtype == np.float64 and req.strict_json is False


def _reply(u, values) -> dict:
    return {"v": 1, "seq": 3, "u": list(u), "intervening": True, "active": ["wall"],
            "values": {f"c{i}": v for i, v in enumerate(values)}, "status": "ok", "fallback": None, "latency_us": 12.5}


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or float(a).hex() == float(b).hex()


@SETTINGS
@given(u=st.lists(finite, min_size=2, max_size=2), values=st.lists(any_float, max_size=6))
def test_a_reply_round_trips_in_json_and_msgpack(u, values):
    reply = _reply(u, values)
    for enc, read in ((P.JSON, json.loads), (P.MSGPACK, lambda b: msgpack.unpackb(b, raw=False))):
        back = read(P.encode_reply(reply, enc))
        assert bits(back["u"]) == bits(u) and back["active"] == ["wall"]
        assert list(back["values"]) == list(reply["values"])
        assert all(_same(back["values"][k], v) for k, v in reply["values"].items())


@SETTINGS
@given(u=st.lists(any_float, min_size=2, max_size=2), values=st.lists(any_float, max_size=6))
def test_a_strict_json_reply_is_strict_exact_and_lists_every_nonfinite_field(u, values):
    reply = _reply(u, values)
    back = orjson.loads(P.encode_reply(reply, P.JSON, strict_json=True))  # orjson reads strict JSON only
    want_paths = [f"u[{i}]" for i, v in enumerate(u) if not math.isfinite(v)]
    want_paths += [f"values.{k}" for k, v in reply["values"].items() if not math.isfinite(v)]
    assert sorted(back["nonfinite"]) == sorted(want_paths)
    for got, sent in zip(back["u"] + list(back["values"].values()), u + values):
        assert (got is None) if not math.isfinite(sent) else float(got).hex() == float(sent).hex()
    # msgpack ignores the flag: the non-finite numbers travel as they are
    packed = msgpack.unpackb(P.encode_reply(reply, P.MSGPACK, strict_json=True), raw=False)
    assert "nonfinite" not in packed and all(_same(a, b) for a, b in zip(packed["u"], u))


# ====================================================================== 2. non-finite requests
@SETTINGS
@given(field=st.sampled_from(["t", "dt", "x", "u_des"]), index=st.integers(0, 1), bad=nonfinite,
       enc=st.sampled_from([P.JSON, P.MSGPACK]))
def test_a_nonfinite_number_in_a_request_is_nonfinite(field, index, bad, enc):
    msg = P.filter_request(1, 0.5, [0.0] * STATE_DIM, [0.1, 0.2], 0.05)
    if field in ("x", "u_des"):
        msg[field][index] = bad
    else:
        msg[field] = bad
    body = P.dumps(msg, enc)  # JSON: the NaN / Infinity / -Infinity literals
    with pytest.raises(P.ProtocolError) as ei:
        P.decode_filter_request(body, enc, STATE_DIM, CONTROL_DIM)
    assert ei.value.code == P.E_NONFINITE and field in ei.value.message


# ====================================================================== 3. anything in: a typed answer out
def _decoders(body: bytes, enc: str):
    """Every decoder the service runs on a received payload (filter, state, desired, reset)."""
    yield lambda: P.decode_filter_request(body, enc, STATE_DIM, CONTROL_DIM)
    yield lambda: P.parse_state_update(P.loads(body, enc), OWN_DIM, STATE_DIM, SHARED_DIM)
    yield lambda: P.parse_desired(P.loads(body, enc), CONTROL_DIM)
    yield lambda: P.check_version(P.loads(body, enc))


def _typed(body: bytes, enc: str) -> list[str]:
    """The outcome of each decoder: "ok" or a documented error code; anything else fails the test."""
    out = []
    for decode in _decoders(body, enc):
        try:
            decode()
            out.append("ok")
        except P.ProtocolError as exc:
            assert exc.code in DOCUMENTED_CODES, exc
            message = P.loads(P.error_payload(exc.code, exc.message, enc), enc)["message"]
            assert len(message) <= MESSAGE_MAX
            out.append(exc.code)
    return out


GOOD = P.dumps(P.filter_request(1, 0.5, [0.0] * STATE_DIM, [0.1, 0.2], 0.05))
GOOD_MSGPACK = P.dumps(P.filter_request(1, 0.5, [0.0] * STATE_DIM, [0.1, 0.2], 0.05), P.MSGPACK)


@SETTINGS
@given(body=st.binary(max_size=400), enc=st.sampled_from([P.JSON, P.MSGPACK]))
def test_any_bytes_decode_to_a_message_or_a_typed_error(body, enc):
    _typed(body, enc)


@st.composite
def mutated(draw):
    """A valid request's bytes, truncated, with bytes flipped, inserted or removed."""
    enc = draw(st.sampled_from([P.JSON, P.MSGPACK]))
    body = bytearray(GOOD if enc == P.JSON else GOOD_MSGPACK)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["cut", "flip", "insert", "delete"]))
        i = draw(st.integers(0, max(0, len(body) - 1)))
        if op == "cut":
            del body[i:]
        elif op == "flip" and body:
            body[i] = draw(st.integers(0, 255))
        elif op == "insert":
            body[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif body:
            del body[i]
    return bytes(body), enc


@SETTINGS
@given(case=mutated())
def test_a_mutated_request_decodes_to_a_message_or_a_typed_error(case):
    _typed(*case)


def test_a_prefix_of_a_request_is_never_a_request():
    """Every truncation (a message cut short on the wire) is refused, in both codecs."""
    for body, enc in ((GOOD, P.JSON), (GOOD_MSGPACK, P.MSGPACK)):
        for n in range(len(body)):
            assert _typed(body[:n], enc)[0] == P.E_DECODE, (enc, n)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=5), inner, max_size=5),
    max_leaves=20)


@SETTINGS
@given(field=st.sampled_from(["v", "seq", "t", "x", "u_des", "dt", "strict_json", "shared"]), value=json_values,
       enc=st.sampled_from([P.JSON, P.MSGPACK]))
def test_any_value_in_any_field_is_served_or_typed(field, value, enc):
    msg = P.filter_request(1, 0.5, [0.0] * STATE_DIM, [0.1, 0.2], 0.05)
    msg[field] = value
    try:
        body = P.dumps(msg, enc)
    except (OverflowError, TypeError, ValueError):  # msgpack holds no integer beyond 64 bits: not sendable
        return
    outcomes = _typed(body, enc)
    if outcomes[0] == "ok":  # accepted: then it is a request within every documented range
        req = P.decode_filter_request(body, enc, STATE_DIM, CONTROL_DIM)
        assert 0 <= req.seq <= 2**53 - 1 and abs(req.t) <= P.T_ABS_MAX and req.dt > 0
        assert np.isfinite(req.x).all() and np.isfinite(req.u_des).all()


@SETTINGS
@given(seq=st.integers(), t=st.floats() | st.integers())
def test_seq_and_t_outside_their_ranges_are_never_accepted(seq, t):
    msg = P.filter_request(0, 0.0, [0.0] * STATE_DIM, [0.1, 0.2], 0.05)
    msg["seq"], msg["t"] = seq, t
    outcome = _typed(P.dumps(msg), P.JSON)[0]
    in_range = 0 <= seq <= 2**53 - 1 and abs(t) <= 1e10 and math.isfinite(float(t) if abs(t) < 2**1000 else math.inf)
    assert (outcome == "ok") == in_range, (seq, t, outcome)


@SETTINGS
@given(name=st.text(max_size=40) | st.none())
def test_any_encoding_string_is_in_the_table_or_unsupported(name):
    table = {None: P.JSON, "application/json": P.JSON, "zenoh/bytes": P.JSON, "text/plain": P.JSON,
             "application/msgpack": P.MSGPACK}  # docs/protocol.md, "Encodings"
    if name in table:
        assert P.normalize_encoding(name) == table[name]
    else:
        with pytest.raises(P.ProtocolError) as ei:
            P.normalize_encoding(name)
        assert ei.value.code == P.E_ENCODING


# ====================================================================== defects the campaign found (each failed before its fix)
def _code_and_message(body: bytes, enc: str = P.JSON) -> tuple[str, str]:
    with pytest.raises(P.ProtocolError) as ei:
        P.decode_filter_request(body, enc, STATE_DIM, CONTROL_DIM)
    return ei.value.code, P.loads(P.error_payload(ei.value.code, ei.value.message, enc), enc)["message"]


def _with(field: str, literal: str) -> bytes:
    return re.sub(rf'"{field}":(\[[^,\]]+|[^,}}]+)', lambda m: f'"{field}":' + ("[" if m.group(1).startswith("[") else "") + literal,
                  GOOD.decode(), count=1).encode()


@pytest.mark.parametrize("field", ["seq", "t", "x", "dt"])
def test_an_integer_literal_of_thousands_of_digits_is_bad_type(field):
    """Was ``decode_error`` with Python's advice "use sys.set_int_max_str_digits()" (over 4300 digits)."""
    code, message = _code_and_message(_with(field, "7" * 5000))
    assert code == P.E_TYPE and "beyond" in message and "sys." not in message, message


@pytest.mark.parametrize("field,literal", [("t", "1e400"), ("dt", "-1e400"), ("x", "2.5e999"), ("u_des", "1" * 400 + ".5")])
def test_a_float_literal_beyond_float64_is_bad_type_like_an_integer_one(field, literal):
    """Was read as infinity and refused as ``nonfinite``, while the integer literal 10**400 was ``bad_type``."""
    code, message = _code_and_message(_with(field, literal))
    assert code == P.E_TYPE and "beyond float64" in message, message


def test_the_nan_and_infinity_literals_stay_nonfinite():
    assert _code_and_message(_with("t", "Infinity"))[0] == P.E_NONFINITE
    assert _code_and_message(_with("x", "NaN"))[0] == P.E_NONFINITE


@pytest.mark.parametrize("body,enc", [
    (msgpack.packb({"v": "x" * 5_000_000}), P.MSGPACK),
    (P.dumps({"v": ["y" * 1000] * 1000}), P.JSON),
    (b'{"v":' + b"[" * 900 + b"]" * 900 + b"}", P.JSON),
])
def test_an_error_message_never_echoes_a_huge_value(body, enc):
    """Was the whole value's repr: a 5 MB string sent as ``v`` came back as a 5 MB error reply."""
    code, message = _code_and_message(body, enc)
    assert code == P.E_VERSION and len(message) <= MESSAGE_MAX, len(message)


def test_every_error_payload_is_bounded():
    message = P.loads(P.error_payload(P.E_INTERNAL, "z" * 100_000))["message"]
    assert len(message) <= MESSAGE_MAX and message.endswith("more characters)") and message.startswith("zzz")


def test_a_decoder_failure_without_text_still_names_what_failed():
    """msgpack's nesting limit raises an exception with no text: the message was "payload is not valid msgpack: "."""
    code, message = _code_and_message(b"\x91" * 100_000, P.MSGPACK)
    assert code == P.E_DECODE and message.rstrip().endswith("StackError"), message


# ====================================================================== documented, found undocumented by the campaign
@pytest.mark.parametrize("enc", [P.JSON, P.MSGPACK])
def test_unknown_fields_are_ignored_and_a_repeated_key_counts_last(enc):
    msg = P.filter_request(4, 0.5, [0.0] * STATE_DIM, [0.1, 0.2], 0.05)
    msg["client_note"] = {"any": ["thing", 1]}
    assert P.decode_filter_request(P.dumps(msg, enc), enc, STATE_DIM, CONTROL_DIM).seq == 4
    twice = b'{"v":2,"v":1}' if enc == P.JSON else b"\x82\xa1v\x02\xa1v\x01"
    P.check_version(P.loads(twice, enc))  # version 1: the last "v"
    with pytest.raises(P.ProtocolError) as ei:
        P.check_version(P.loads(b'{"v":1,"v":2}' if enc == P.JSON else b"\x82\xa1v\x01\xa1v\x02", enc))
    assert ei.value.code == P.E_VERSION


# ====================================================================== the client side: a reply is checked before it is used
@SETTINGS
@given(u=st.lists(finite, min_size=1, max_size=4), values=st.lists(any_float, max_size=4),
       codec=st.sampled_from(["json", "strict", "msgpack"]), fail_safe=st.booleans())
def test_every_reply_the_service_builds_passes_the_client_check(u, values, codec, fail_safe):
    reply = P.fail_safe_reply(-1, u, P.FALLBACK_WATCHDOG, stale=["agent1"]) if fail_safe else _reply(u, values)
    enc = P.MSGPACK if codec == "msgpack" else P.JSON
    back = P.parse_reply(P.loads(P.encode_reply(reply, enc, strict_json=codec == "strict"), enc))
    assert bits(back["u"]) == bits(u)


@pytest.mark.parametrize("field,value,code", [
    ("u", [math.nan, 0.0], P.E_NONFINITE), ("u", [math.inf], P.E_NONFINITE), ("u", [None, 0.0], P.E_TYPE),
    ("u", ["0.1"], P.E_TYPE), ("u", [True], P.E_TYPE), ("u", [], P.E_TYPE), ("u", 0.5, P.E_TYPE), ("u", None, P.E_TYPE),
    ("intervening", "false", P.E_TYPE), ("intervening", 0, P.E_TYPE), ("active", "wall", P.E_TYPE),
    ("active", [1], P.E_TYPE), ("values", {"wall": "1"}, P.E_TYPE), ("values", [1.0], P.E_TYPE),
    ("status", None, P.E_TYPE), ("fallback", 1, P.E_TYPE), ("seq", "3", P.E_TYPE), ("latency_us", "1", P.E_TYPE),
    ("v", 2, P.E_VERSION),
])
def test_a_malformed_reply_is_refused_before_its_command_is_used(field, value, code):
    """Was: any object with the nine fields passed, so a reply with u = [NaN, 0] (or strings, or a strict-JSON
    null) reached the caller as its command (``FilterReply.u``)."""
    reply = _reply([0.1, 0.0], [1.0])
    reply[field] = value
    with pytest.raises(P.ProtocolError) as ei:
        P.parse_reply(json.loads(json.dumps(reply, allow_nan=True)))
    assert ei.value.code == code, ei.value
