"""Fail closed in the explicit filters (issue 13, items 4, 5, 9).

4. a relative degree declared too low is refused at build;
5. without a backup, an infeasible QP gives the least-violating action (the QP
   relaxed with slack on its rows), not the constant fail-safe;
9. finite but huge commands and states never give an unflagged answer.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rta_service as rta
from conftest import double_integrator

DT = 0.05
BRAKE = rta.BackupController.stateless(lambda x, p: jnp.array([-1.0]), name="brake")


# -- 4. relative degree declared too low ------------------------------------------------------


def test_position_constraint_left_at_degree_one_is_refused():
    wall = rta.Constraint("wall", lambda x, p: 10.0 - x[0])  # L_g h ≡ 0: the control enters at order 2
    with pytest.raises(ValueError, match=r"use relative_degree=2"):
        rta.ExplicitASIF(double_integrator(), [wall])


def test_triple_integrator_degree_declared_too_low_names_the_measured_degree():
    sys3 = rta.ControlAffineSystem(
        lambda x, p: jnp.array([x[1], x[2], 0.0]), lambda x, p: jnp.array([[0.0], [0.0], [1.0]]),
        u_min=-1.0, u_max=1.0,
    )
    for declared in (1, 2):
        wall = rta.Constraint("wall", lambda x, p: 10.0 - x[0], relative_degree=declared)
        with pytest.raises(ValueError, match=r"use relative_degree=3"):
            rta.ExplicitASIF(sys3, [wall])
    rta.ExplicitASIF(sys3, [rta.Constraint("wall", lambda x, p: 10.0 - x[0], relative_degree=3)])


def test_degree_one_constraint_with_lg_zero_at_some_states_builds():
    # L_g h = -2|v| is zero at v = 0 (probed explicitly), but not everywhere: relative degree 1
    h = lambda x, p: 2.0 * (10.0 - x[0]) - x[1] * jnp.abs(x[1])  # noqa: E731
    asif = rta.ExplicitASIF(double_integrator(), [rta.Constraint("wall", h, alpha=0.5)],
                            probe_states=[[5.0, 0.0], [0.0, 0.0]])
    assert asif.filter(np.array([0.0, 0.0]), np.array([1.0]), DT).status == "ok"


def test_custom_row_constraint_is_exempt_from_the_lg_test():
    wall = rta.Constraint("wall", lambda x, p: 10.0 - x[0],
                          row=lambda x, p: (jnp.array([-1.0]), -(10.0 - x[0] - x[1])))
    res = rta.ExplicitASIF(double_integrator(), [wall]).filter(np.array([0.0, 0.0]), np.array([0.5]), DT)
    assert res.status == "ok"


def test_uncontrolled_constraint_is_not_refused():
    # h depends only on a clock the control never reaches: no order of derivative depends on u
    sys_ = rta.ControlAffineSystem(
        lambda x, p: jnp.array([x[1], 0.0, 1.0]), lambda x, p: jnp.array([[0.0], [1.0], [0.0]]),
        u_min=-1.0, u_max=1.0,
    )
    rta.ExplicitASIF(sys_, [rta.Constraint("deadline", lambda x, p: 100.0 - x[2])])


def test_constraint_nonfinite_at_every_probe_asks_for_probe_states():
    h = lambda x, p: jnp.log(x[0] - 1000.0) - x[1]  # noqa: E731  (NaN unless x0 > 1000)
    with pytest.raises(ValueError, match=r"probe_states"):
        rta.ExplicitASIF(double_integrator(), [rta.Constraint("far", h)])
    with pytest.raises(ValueError, match=r"probe_states"):
        rta.ExplicitASIF(double_integrator(), [rta.Constraint("far", h, relative_degree=2)])
    rta.ExplicitASIF(double_integrator(), [rta.Constraint("far", h)], probe_states=[[1001.0, 0.0]])


# -- 5. without a backup: the least-violating action ------------------------------------------

ZOH_CART = rta.LinearSystem(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), u_min=-1.0, u_max=1.0)


def _cart_asif(**kw):
    h = lambda x, p: 2.0 * (10.0 - x[0]) - x[1] * jnp.abs(x[1])  # noqa: E731
    return rta.ExplicitASIF(ZOH_CART, [rta.Constraint("wall", h, alpha=0.5)], **kw)


# safe starts (h ≥ 0), among them close to the wall at speed
CART_STARTS = [[0.0, 0.0], [9.0, 1.3], [8.0, 2.0], [9.5, 0.99], [5.0, 3.1], [9.99, 0.1], [9.9, -1.0]]


def _h_cart(x):
    return 2.0 * (10.0 - x[0]) - x[1] * abs(x[1])


@pytest.mark.parametrize("x0", CART_STARTS)
def test_no_backup_cart_stays_at_the_wall_object_form(x0):
    assert _h_cart(x0) >= 0
    asif = _cart_asif()
    x, relaxed, p_max = np.array(x0), 0, -np.inf
    for _ in range(300):
        res = asif.filter(x, np.array([1.0]), DT)
        assert -1.0 <= res.u[0] <= 1.0
        if res.status != "ok":
            assert (res.status, res.fallback, res.mode) == ("infeasible", "relaxed", "relaxed")
            assert res.intervening
            # the single row a·u ≥ b has a = -2|v| < 0 here: least violation is full braking
            np.testing.assert_allclose(res.u, [-1.0], atol=1e-7)
            relaxed += 1
        else:
            assert res.fallback is None and res.mode in ("primary", "qp")
        x = np.asarray(ZOH_CART.step(jnp.asarray(x), jnp.asarray(res.u), DT))
        p_max = max(p_max, x[0])
    assert p_max <= 10.0 + 0.01
    assert relaxed > 0  # the case under test happened


def _closed_loop(asif, x0, steps=300):
    def body(carry, _):
        x, s = carry
        u, s, info = asif.step(s, x, jnp.array([1.0]), DT)
        return (ZOH_CART.step(x, u, DT), s), (x[0], u[0], info.status, info.mode, info.fallback)

    _, out = jax.lax.scan(body, (x0, asif.init()), None, length=steps)
    return out


def test_no_backup_cart_stays_at_the_wall_functional_form():
    from rta_service.filters.records import MODE_NAMES

    asif = _cart_asif()
    X0 = jnp.asarray(CART_STARTS)
    batched = jax.jit(jax.vmap(lambda x0: _closed_loop(asif, x0)))(X0)
    single = [jax.jit(lambda x0: _closed_loop(asif, x0))(x0) for x0 in X0[:3]]  # unbatched: lax.cond
    for pos, u, status, mode, fallback in [batched] + single:
        pos, u, status, mode, fallback = map(np.asarray, (pos, u, status, mode, fallback))
        assert pos.max() <= 10.0 + 0.01
        assert np.all(np.abs(u) <= 1.0)
        failed = status != rta.status.OK
        assert failed.any()
        assert np.all(status[failed] == rta.status.INFEASIBLE)
        assert {MODE_NAMES[int(m)] for m in mode[failed]} == {"relaxed"}
        assert np.array_equal(fallback, failed)
    # the object form decides the same
    obj = _cart_asif()
    x = np.array(CART_STARTS[1])
    pos, u, status, mode, _ = map(np.asarray, single[1])
    for k in range(60):
        res = obj.filter(x, np.array([1.0]), DT)
        assert res.mode == MODE_NAMES[int(mode[k])] and res.status == rta.status.STATUS_NAMES[int(status[k])]
        np.testing.assert_allclose(res.u, [u[k]], atol=1e-9)
        x = np.asarray(ZOH_CART.step(jnp.asarray(x), jnp.asarray(res.u), DT))


def _single_integrator(m=2):
    return rta.ControlAffineSystem(lambda x, p: jnp.zeros(m), lambda x, p: jnp.eye(m), u_min=-1.0, u_max=1.0)


def test_relaxed_action_is_the_lexicographic_optimum():
    # rows u1 - u2 ≥ 1.5 and u1 + u2 ≥ 1.5 (so u1 ≥ 1.5: infeasible in the box). Least violation
    # (Σ s²): u = (1, 0), s = (0.5, 0.5); u_des does not pull u2 away from 0.
    cons = [rta.Constraint("a", lambda x, p: x[0] - x[1] - 1.5, alpha=1.0),
            rta.Constraint("b", lambda x, p: x[0] + x[1] - 1.5, alpha=1.0)]
    asif = rta.ExplicitASIF(_single_integrator(), cons)
    res = asif.filter(np.zeros(2), np.array([-0.3, 0.7]), DT)
    assert (res.status, res.fallback, res.mode) == ("infeasible", "relaxed", "relaxed")
    np.testing.assert_allclose(res.u, [1.0, 0.0], atol=1e-7)
    # a set of least-violating actions: u1 = 1 (row u1 ≥ 1 + 1e-3), then closest to u_des in u2
    edge = rta.ExplicitASIF(_single_integrator(), [rta.Constraint("e", lambda x, p: x[0] - (1.0 + 1e-3), alpha=1.0)])
    for u2 in (-0.9, 0.0, 0.45):
        res = edge.filter(np.zeros(2), np.array([0.2, u2]), DT)
        assert (res.status, res.mode) == ("infeasible", "relaxed")
        np.testing.assert_allclose(res.u, [1.0, u2], atol=1e-7)


def test_relaxed_only_without_a_backup_and_not_for_invalid_input():
    asif = _cart_asif(backup=BRAKE)
    res = asif.filter(np.array([9.99, 1.0]), np.array([1.0]), DT)
    assert (res.status, res.fallback, res.mode) == ("infeasible", "backup", "backup")
    # bad input in the functional form: the fail-safe, never the relaxed action
    nob = _cart_asif(fail_safe=[0.25])
    u, _, info = nob.step(nob.init(), jnp.array([jnp.nan, 1.0]), jnp.array([1.0]), DT)
    assert int(info.status) == rta.status.INVALID_INPUT and int(info.mode) == 3  # MODE_FAIL_SAFE
    np.testing.assert_allclose(np.asarray(u), [0.25])


# -- 9. finite but huge commands and states ---------------------------------------------------


def _ball_system():
    return _single_integrator(3)


def _ball():
    return rta.Constraint("ball", lambda x, p: 100.0 - x @ x, alpha=1.0)


HUGE_U = np.array([1e308, 0.0, 0.0])


def test_huge_desired_command_is_clipped_explicit_asif():
    asif = rta.ExplicitASIF(_ball_system(), [_ball()])
    res = asif.filter(np.zeros(3), HUGE_U, DT)
    np.testing.assert_allclose(res.u, [1.0, 0.0, 0.0])
    assert res.status == "ok" and res.intervening
    u, _, info = jax.jit(lambda s, x, ud: asif.step(s, x, ud, DT))(asif.init(), jnp.zeros(3), jnp.asarray(HUGE_U))
    np.testing.assert_allclose(np.asarray(u), [1.0, 0.0, 0.0])
    assert int(info.status) == rta.status.OK and bool(info.intervening)


def test_huge_desired_command_is_clipped_explicit_simplex():
    stop = rta.BackupController.stateless(lambda x, p: -x, name="stop")
    res = rta.ExplicitSimplex(_ball_system(), [_ball()], stop).filter(np.zeros(3), HUGE_U, DT)
    np.testing.assert_allclose(res.u, [1.0, 0.0, 0.0])
    assert res.status == "ok" and res.intervening


@pytest.mark.parametrize("kind", ["implicit_simplex", "implicit_asif"])
def test_huge_desired_command_is_clipped_implicit(kind):
    stop = rta.BackupController.stateless(lambda x, p: jnp.clip(-x, -1.0, 1.0), name="stop")
    cls = rta.ImplicitSimplex if kind == "implicit_simplex" else rta.ImplicitASIF
    filt = cls(_ball_system(), [_ball()], stop, backup_window=5)
    res = filt.filter(np.zeros(3), HUGE_U, DT)
    np.testing.assert_allclose(res.u, [1.0, 0.0, 0.0], atol=1e-9)
    assert res.status == "ok" and res.intervening


def _assert_failed_closed(res, u_des):
    assert res.status != "ok" and res.fallback is not None
    assert np.all(np.abs(res.u) <= 1.0)
    assert not np.allclose(res.u, u_des)


HUGE_X = np.array([1e300, 0.0, 0.0])
U_DES = np.array([0.5, 0.0, 0.0])


def test_huge_state_overflowing_the_row_is_flagged():
    # α(h) = h + h³ overflows to inf, so b = -inf: today that reads as a disabled row
    far = rta.Constraint("far", lambda x, p: x[0] + 5.0, alpha=(1.0, 1.0))
    res = rta.ExplicitASIF(_ball_system(), [far]).filter(HUGE_X, U_DES, DT)
    _assert_failed_closed(res, U_DES)
    assert res.status == "nonfinite" and res.fallback == "fail_safe"
    stop = rta.BackupController.stateless(lambda x, p: jnp.array([-1.0, 0.0, 0.0]), name="stop")
    res = rta.ExplicitASIF(_ball_system(), [far], backup=stop).filter(HUGE_X, U_DES, DT)
    _assert_failed_closed(res, U_DES)
    assert res.status == "nonfinite" and res.fallback == "backup"
    np.testing.assert_allclose(res.u, [-1.0, 0.0, 0.0])


def test_nonfinite_reported_value_is_flagged():
    # the row is finite, but the monitor φ = |x|² overflows at the state
    far = rta.Constraint("far", lambda x, p: x[0] + 5.0, alpha=1.0, phi=lambda x, p: x @ x)
    res = rta.ExplicitASIF(_ball_system(), [far]).filter(HUGE_X, U_DES, DT)
    _assert_failed_closed(res, U_DES)
    assert res.status == "nonfinite"
    # h itself non-finite with a custom (finite) row
    rowed = rta.Constraint("far", lambda x, p: x @ x, row=lambda x, p: (jnp.array([1.0, 0.0, 0.0]), -1.0))
    res = rta.ExplicitASIF(_ball_system(), [rowed]).filter(HUGE_X, U_DES, DT)
    _assert_failed_closed(res, U_DES)
    assert res.status == "nonfinite"


def test_disabled_constraint_with_nonfinite_numbers_is_ignored():
    far = rta.Constraint("far", lambda x, p: x[0] + 5.0, alpha=(1.0, 1.0), phi=lambda x, p: x @ x, enabled=False)
    ok = rta.Constraint("ok", lambda x, p: 5.0 - x[1], alpha=1.0)
    res = rta.ExplicitASIF(_ball_system(), [far, ok]).filter(HUGE_X, U_DES, DT)
    assert res.status == "ok"
    np.testing.assert_allclose(res.u, U_DES)


def test_huge_row_entries_do_not_drop_the_row():
    # a·u ≥ b with a = [1e308, -1e308, 0], b = 1e308 (u1 - u2 ≥ 1): the row's norm overflows
    row = rta.InequalityRow("huge", lambda x, p: jnp.array([1e308, -1e308, 0.0]), lambda x, p: jnp.float64(1e308))
    asif = rta.ExplicitASIF(_ball_system(), [_ball()], rows=[row])
    u_des = np.array([0.95, 0.95, 0.0])
    res = asif.filter(np.zeros(3), u_des, DT)
    assert np.all(np.abs(res.u) <= 1.0)
    assert res.status != "ok" or res.u[0] - res.u[1] >= 1.0 - 1e-7
    assert not np.allclose(res.u, u_des)


def test_huge_state_explicit_simplex_is_flagged():
    stop = rta.BackupController.stateless(lambda x, p: jnp.array([-1.0, 0.0, 0.0]), name="stop")
    res = rta.ExplicitSimplex(_ball_system(), [_ball()], stop).filter(HUGE_X, U_DES, DT)
    _assert_failed_closed(res, U_DES)
    assert res.status == "nonfinite" and res.fallback == "backup"
    np.testing.assert_allclose(res.u, [-1.0, 0.0, 0.0])


def _nan_when_far(x, p):
    """A wall constraint whose value is NaN beyond x = 5: a decision there cannot be checked."""
    return jnp.where(x[0] > 5.0, jnp.nan, 9.0 - x[0] - x[1])


@pytest.mark.parametrize("kind", ["asif", "asif-functional", "simplex"])
def test_a_fallback_is_an_intervention_even_when_it_equals_the_desired_command(kind):
    """The backup here commands exactly the desired command (-0.5): the decision failed, so it intervened."""
    di = double_integrator()
    c = rta.Constraint("wall", _nan_when_far, alpha=1.0)
    same = rta.BackupController.stateless(lambda x, p: jnp.array([-0.5]), name="same")
    x, u_des = np.array([6.0, 0.0]), np.array([-0.5])
    if kind == "simplex":
        f = rta.ExplicitSimplex(di, [c], same)
    else:
        f = rta.ExplicitASIF(di, [c], backup=same)
    if kind == "asif-functional":
        u, _, info = jax.jit(f.step)(f.init(), x, u_des, 0.1)
        assert int(info.status) == rta.status.NONFINITE and bool(info.fallback)
        assert np.array_equal(np.asarray(u), u_des) and bool(info.intervening) and not np.any(info.active)
        return
    r = f.filter(x, u_des, 0.1)
    assert r.status == "nonfinite" and r.fallback == "backup" and r.mode == "backup"
    assert np.array_equal(r.u, u_des)
    assert r.intervening is True and r.active == ()  # its rows did not decide
    ok = f.filter(np.array([0.0, 0.0]), u_des, 0.1)  # a checked decision that keeps u_des does not intervene
    assert ok.status == "ok" and ok.fallback is None and ok.intervening is False
