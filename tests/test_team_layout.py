"""A team's output decoded over the whole batch (``PackedLayout.rows`` / ``results``, issue 17) says
exactly what the per-row decode (``PackedLayout.result``, the single filter's) says, row by row, for
every kind of row: active rows with and without backup-trajectory points, fallbacks, every mode,
status and source code, NaN and inf constraint values, φ apart from h. No JAX program: synthetic
output matrices in the packed layout, so the test is fast and reaches rows a real filter rarely makes.
"""

from __future__ import annotations

import struct
from types import SimpleNamespace

import numpy as np
import pytest

from rta_service import status as S
from rta_service.filters.records import MODE_NAMES, SOURCE_NAMES, FilterResult, PackedLayout
from rta_service.service import protocol as P
from rta_service.service.team_requests import _replies

K, N_STATE, M = 6, 4, 3
ROWS = ("keep_out", "speed", "fuel", "sun")
CONSTRAINTS = ("keep_out", "speed", "fuel")


def layout() -> PackedLayout:
    return PackedLayout(K, N_STATE, M, ROWS, CONSTRAINTS)


def bits(v):
    """Every float as its 8 bytes (NaN == NaN, -0.0 != 0.0): a bit-for-bit comparison."""
    if isinstance(v, float):
        return struct.pack(">d", v)
    if isinstance(v, np.ndarray):
        return bits(v.tolist())
    if isinstance(v, dict):
        return {k: bits(e) for k, e in v.items()}
    if isinstance(v, (list, tuple)):
        return type(v)(bits(e) for e in v)
    return v


def random_out(rng, n: int, points: bool, phi_is_h: bool) -> np.ndarray:
    """``n`` output rows in ``layout()``'s packing: random state, action, codes, active rows, values."""
    L = layout()
    out = rng.normal(size=(n, L._phi.stop))
    flags = np.column_stack([rng.integers(0, 2, n), rng.choice(sorted(S.STATUS_NAMES), n), rng.integers(0, 2, n),
                             rng.choice(sorted(MODE_NAMES), n), rng.choice(sorted(SOURCE_NAMES), n)])
    out[:, L._flags] = flags
    act = rng.random((n, len(ROWS))) < 0.4
    act[0] = False  # a row with no active entry
    act[-1] = True  # a row with every entry active
    out[:, L._active] = act
    out[:, L._points] = rng.integers(-1, 7, (n, len(ROWS))) if points else -1.0
    out[1, L._h] = [np.nan, np.inf, -np.inf]
    out[:, L._phi] = out[:, L._h] if phi_is_h else rng.normal(size=(n, len(CONSTRAINTS)))
    return out


def per_row(out: np.ndarray) -> list[FilterResult]:
    L = layout()
    return [L.result(vals, np.array(vals[L.u])) for vals in out.tolist()]


@pytest.mark.parametrize("points", [False, True], ids=["explicit", "trajectory_points"])
@pytest.mark.parametrize("phi_is_h", [True, False], ids=["phi_is_h", "phi_apart"])
def test_batch_decode_equals_the_per_row_decode(points, phi_is_h):
    out = random_out(np.random.default_rng(7), 40, points, phi_is_h)
    want, got = per_row(out), layout().results(out)
    assert len(got) == len(want) == 40
    for g, w in zip(got, want):
        assert type(g) is FilterResult
        assert bits(g.to_dict()) == bits(w.to_dict())
        assert type(g.active) is tuple and g.u.dtype == np.float64 and g.u.shape == (M,)
    assert got[0].active == () and got[-1].active[0].startswith("keep_out")
    assert any(a for r in got for a in r.active if "@" in a) == points  # the points reached the labels


@pytest.mark.parametrize("points", [False, True], ids=["explicit", "trajectory_points"])
def test_batch_replies_equal_the_single_request_replies(points):
    """The service's reply of each row (team_requests._replies) is ``result_to_reply`` of its FilterResult."""
    out = random_out(np.random.default_rng(11), 30, points, phi_is_h=True)
    L = layout()
    d = L.rows(out)
    members = [SimpleNamespace(seq=100 + j) for j in range(len(out))]
    replies = _replies(members, d, L.constraint_names)
    assert len(replies) == len(out)
    for j, (r, got) in enumerate(zip(per_row(out), replies)):
        want = P.result_to_reply(100 + j, r, 0.0)
        assert bits(got) == bits(want)
        assert got.keys() == want.keys()
    assert {"trajectory" in got for got in replies} == {True, False}  # both kinds of row were there


def test_an_unknown_code_is_refused_as_by_the_per_row_decode():
    """A mode code no decision has (a broken program's output) raises, it is never named something."""
    out = random_out(np.random.default_rng(3), 5, False, True)
    out[2, layout()._flags.start + 3] = 99.0
    with pytest.raises(KeyError):
        per_row(out)
    with pytest.raises(KeyError):
        layout().rows(out)


def test_results_do_not_share_their_action_arrays():
    out = random_out(np.random.default_rng(5), 4, False, True)
    got = layout().results(out)
    got[0].u[:] = 123.0
    assert got[1].u.tolist() == out[1, layout().u].tolist() and out[0, layout().u].tolist() != [123.0] * M
