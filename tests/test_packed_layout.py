"""``PackedLayout`` (rta_service/filters/records.py) owns every offset of the object form's vectors: what
``pack`` and ``pack_fallback`` write in the graph, ``patch_fallback`` moves on the host and ``result`` /
``rows`` read back agree, field by field, for the layout as it is and for the flags in any other order
(``OUTPUT_FLAGS``, ``FALLBACK_FLAGS``: a layout change is a change there and nowhere else). The
vectors are built by the real ``pack`` functions (no filter, no compile beyond a few jnp ops)."""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import numpy as np
import pytest

from rta_service import status as S
from rta_service.filters import records as R

K, N_STATE, M = 3, 4, 2
ROWS = ("wall", "speed", "fuel")
CONSTRAINTS = ("wall", "speed")
STATE, U = [10.0, 11.0, 12.0], [0.25, -0.5]
STATE_FB, U_FB = [20.0, 21.0, 22.0], [-1.0, 1.0]


def step_info() -> R.FilterInfo:
    """A failed decision whose every flag differs from the fallback's and from each other."""
    return R.FilterInfo(intervening=jnp.bool_(False), active=jnp.array([True, False, True]),
                        h=jnp.array([0.5, -0.25]), phi=jnp.array([0.75, -0.125]), status=jnp.int32(S.VERIFY_FAILED),
                        fallback=jnp.bool_(True), mode=jnp.int32(R.MODE_QP), points=jnp.array([-1, 3, -1]),
                        source=jnp.int32(R.SOURCE_MODEL_FALLBACK))


def vectors(agents: int | None):
    """(layout, the step's output, the fallback vector): one decision, or ``agents`` rows of it."""
    L = R.PackedLayout(K, N_STATE, M, ROWS, CONSTRAINTS)
    out = np.array(L.pack(jnp.array(STATE), jnp.array(U), step_info()))
    fb = np.array(L.pack_fallback(jnp.array(STATE_FB), jnp.array(U_FB), jnp.int32(R.MODE_BACKUP), jnp.bool_(True)))
    if agents is not None:
        out, fb = np.tile(out, (agents, 1)), np.tile(fb, (agents, 1))
    return L, out, fb


def check_patched(L: R.PackedLayout, out: np.ndarray) -> None:
    """``out`` decodes as the failed decision with the fallback's state, action, mode and intervening."""
    res = L.result(out.tolist(), out[L.u].copy())
    assert res.u.tolist() == U_FB and out[L.state].tolist() == STATE_FB
    assert (res.mode, res.fallback, res.intervening) == ("backup", "backup", True)  # the fallback's
    assert (res.status, res.trajectory) == ("verify_failed", "model_fallback")  # the step's
    assert res.active == ("wall", "fuel") and res.values == {"wall": 0.5, "speed": -0.25}
    assert res.phi == {"wall": 0.75, "speed": -0.125}
    assert out[L.failed] == 1.0


def test_a_patched_decision_reads_back_field_by_field():
    L, out, fb = vectors(None)
    before = L.result(out.tolist(), out[L.u].copy())
    assert (before.mode, before.fallback, before.intervening, before.status) == ("qp", "qp", False, "verify_failed")
    L.patch_fallback(out, fb)
    check_patched(L, out)


def test_a_teams_patched_rows_read_back_field_by_field():
    L, out, fb = vectors(3)
    L.patch_fallback(out, fb)
    d = L.rows(out)
    assert d.mode == ["backup"] * 3 and d.fallback == ["backup"] * 3 and d.intervening == [True] * 3
    assert d.status == ["verify_failed"] * 3 and d.trajectory == ["model_fallback"] * 3 and d.u == [U_FB] * 3
    for row in out:
        check_patched(L, row)


def test_rows_without_phi_leave_only_phi_out():
    """``rows(out, phi=False)`` (the service's team replies) decodes every other field the same."""
    L, out, _ = vectors(3)
    full, lean = L.rows(out), L.rows(out, phi=False)
    assert full.phi == [[0.75, -0.125]] * 3 and lean.phi is None
    for field in ("u", "intervening", "active", "h", "status", "fallback", "mode", "trajectory", "finite"):
        assert getattr(lean, field) == getattr(full, field), field


def test_every_offset_is_one_of_the_vector_exactly_once():
    L, out, fb = vectors(None)
    flags = {L._flags.start + i for i in range(len(R.OUTPUT_FLAGS))}
    parts = [range(out.size)[s] for s in (L.state, L.u, L._active, L._points, L._h, L._phi)]
    taken = sorted(itertools.chain(flags, *parts))
    assert taken == list(range(out.size))
    decoded = np.arange(out.size)[L._decoded].tolist()  # the flag columns result/rows read, in _DECODED's order
    assert sorted(decoded) == sorted(flags) and L.failed == decoded[R._DECODED.index("fallback")]
    assert fb.size == L.u.stop + len(R.FALLBACK_FLAGS)
    assert sorted(to for to, _ in L._patched) == sorted(decoded[R._DECODED.index(n)] for n in R.FALLBACK_FLAGS)


@pytest.mark.parametrize("output_flags", [tuple(reversed(R.OUTPUT_FLAGS)), R.OUTPUT_FLAGS[2:] + R.OUTPUT_FLAGS[:2]])
@pytest.mark.parametrize("fallback_flags", [R.FALLBACK_FLAGS, tuple(reversed(R.FALLBACK_FLAGS))])
def test_a_layout_change_is_made_in_one_place(monkeypatch, output_flags, fallback_flags):
    """The flags in another order (the one declaration changed): packing, the fallback's patch, the
    failed flag and both decodes follow, and the flags do lie elsewhere than before."""
    _, default_out, _ = vectors(None)
    monkeypatch.setattr(R, "OUTPUT_FLAGS", output_flags)
    monkeypatch.setattr(R, "FALLBACK_FLAGS", fallback_flags)
    L, out, fb = vectors(None)
    assert not np.array_equal(out, default_out)  # the vector did change
    L.patch_fallback(out, fb)
    check_patched(L, out)
    L, team, fb = vectors(2)
    L.patch_fallback(team, fb)
    assert L.rows(team).mode == ["backup"] * 2 and L.rows(team).status == ["verify_failed"] * 2
