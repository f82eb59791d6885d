"""The filter request's fast path (``protocol._plain_filter_request``) accepts exactly what the full
field checks accept, with the same values: a request it lets through unchecked, or a changed error
code, would be a hole in the decode validation the service relies on (docs/protocol.md).

Every message is parsed twice, by ``parse_filter_request`` as served (fast path first) and by the
field checks alone (the fast path switched off); the outcomes must be identical: the same request
(seq, t, x, u_des, dt, strict_json; float64 arrays) or the same error code. The messages mix valid
fields with every kind of wrong one (types, bools, ints, NaN/inf, out of range, lengths, missing).
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rta_service.service import protocol as P

N, M = 5, 2
MISSING = object()
X_OK = [0.5, -1.0, 2.25, 0.0, 10.0]


def _parse(obj, fast: bool):
    """(request or None, error code or None)."""
    plain = P._plain_filter_request
    try:
        if not fast:
            P._plain_filter_request = lambda *a: None
        return P.parse_filter_request(obj, N, M), None
    except P.ProtocolError as exc:
        return None, exc.code
    finally:
        P._plain_filter_request = plain


def _same(a: P.FilterRequest, b: P.FilterRequest) -> bool:
    return ((a.seq, a.t, a.dt, a.strict_json) == (b.seq, b.t, b.dt, b.strict_json)
            and type(a.seq) is type(b.seq) is int and type(a.t) is type(b.t) is float
            and a.x.dtype == b.x.dtype == a.u_des.dtype == b.u_des.dtype == np.float64
            and np.array_equal(a.x, b.x) and np.array_equal(a.u_des, b.u_des))


def _check(obj) -> None:
    fast, fast_code = _parse(obj, fast=True)
    full, full_code = _parse(obj, fast=False)
    assert fast_code == full_code, obj
    assert (fast is None) == (full is None), obj
    if fast is not None:
        assert _same(fast, full), obj
    plain = P._plain_filter_request(obj, N, M)
    assert plain is None or (full is not None and _same(plain, full)), obj  # it never accepts what the checks refuse


def _vec(n):
    num = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-2**70, 2**70),
                    st.sampled_from([True, False, None, "1.0", P.BEYOND_FLOAT64, 1e308, -1e308]))
    return st.one_of(st.lists(st.floats(-1e6, 1e6), min_size=n, max_size=n),
                     st.lists(num, min_size=n, max_size=n), st.lists(st.floats(-1e6, 1e6), max_size=n + 2),
                     st.tuples(*[st.floats(-10, 10)] * n), st.just(MISSING), st.just("x"), st.just(None))


FIELDS = {
    "v": st.one_of(st.just(1), st.sampled_from([0, 2, 1.0, True, "1", None, MISSING])),
    "seq": st.one_of(st.integers(0, 2**53 + 2), st.sampled_from([-1, 2**53 - 1, 2**63, 2**64 - 1, 2**64, 1.0, True, "3",
                                                                 None, P.BEYOND_FLOAT64, MISSING])),
    "t": st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-2e10, 2e10), st.integers(-2**65, 2**65),
                   st.sampled_from([True, None, "0.1", 1e10, -1e10, 1e10 + 1.0, P.BEYOND_FLOAT64, MISSING])),
    "x": _vec(N),
    "u_des": _vec(M),
    "dt": st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(1e-6, 10.0), st.integers(-3, 3),
                    st.sampled_from([0.0, -0.0, -0.1, True, None, "0.1", 1e308, P.BEYOND_FLOAT64, MISSING])),
    "strict_json": st.sampled_from([MISSING, True, False, None, 0, 1, "true"]),
}


@settings(max_examples=2000, deadline=None)
@given(st.fixed_dictionaries(FIELDS))
def test_the_fast_path_accepts_exactly_what_the_field_checks_accept(fields):
    _check({k: v for k, v in fields.items() if v is not MISSING})


@pytest.mark.parametrize("obj", [
    [1, 2], "text", None, 3.0,  # not an object
    {"v": 1, "seq": 1, "t": 0.1, "x": X_OK, "u_des": [0.1, 0.2], "dt": 0.05, "extra": [1, 2]},  # a client's own key
    {"v": 1, "seq": 1, "t": 1e308, "x": [1e308] * N, "u_des": [0.1, 0.2], "dt": 1e308},  # sums overflow: full checks
    {"v": 1, "seq": 1, "t": 0.1, "x": [1e308, 1e308, -1e308, 0.0, 0.0], "u_des": [0.1, 0.2], "dt": 0.05},
    {"v": 1, "seq": 1, "t": 0.1, "x": [1.0, 2.0, 3.0, 4.0, 2**1030], "u_des": [0.1, 0.2], "dt": 0.05},  # int beyond float64
    {"v": 1, "seq": 1, "t": 0.1, "x": X_OK, "u_des": [math.nan, 0.2], "dt": 0.05},
    {"v": 1, "seq": 1, "t": -1e10, "x": X_OK, "u_des": [0.1, 0.2], "dt": 5e-324},
])
def test_edge_messages_have_one_outcome(obj):
    _check(obj)


def test_the_usual_request_takes_the_fast_path():
    """Without this the property above would hold for a fast path that never runs."""
    body = P.dumps(P.filter_request(7, 0.35, X_OK, [0.1, -0.2], 0.05), P.MSGPACK)
    obj = msgpack.unpackb(body, raw=False)
    plain = P._plain_filter_request(obj, N, M)
    assert plain is not None and plain.seq == 7 and plain.t == 0.35 and plain.x.tolist() == X_OK
    assert P._plain_filter_request(P.loads(P.dumps(P.filter_request(7, 0.35, X_OK, [0.1, -0.2], 0.05))), N, M) is not None
