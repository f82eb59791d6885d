"""Explicit filters: decisions, fail-safe rules, bad input, functional form under jit/vmap/scan."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rta_service as rta
from conftest import WALL, braking_h, double_integrator

BRAKE = rta.BackupController.stateless(lambda x, p: jnp.array([-1.0]), name="brake")


def wall_asif(**kw):
    return rta.ExplicitASIF(double_integrator(), [rta.Constraint("wall", braking_h, alpha=(1.0, 0.0))], **kw)


def test_asif_passes_a_safe_command_and_reports_values():
    res = wall_asif().filter(np.array([0.0, 1.0]), np.array([0.5]), 0.1)
    assert isinstance(res, rta.FilterResult)
    np.testing.assert_allclose(res.u, [0.5])
    assert not res.intervening and res.status == "ok" and res.fallback is None and res.mode == "primary"
    assert res.active == ()
    assert res.values["wall"] == pytest.approx(float(braking_h(np.array([0.0, 1.0]), None)))
    assert set(res.phi) == {"wall"}


def test_asif_minimally_modifies_an_unsafe_command():
    x = np.array([9.0, 1.3])
    res = wall_asif().filter(x, np.array([1.0]), 0.1)
    assert res.intervening and res.mode == "qp" and res.active == ("wall",)
    # the row is tight at the answer: ∇h·(f + g u) + h = 0
    grad = jax.grad(lambda z: braking_h(z, None))(jnp.asarray(x))
    assert float(grad @ jnp.array([x[1], res.u[0]]) + braking_h(x, None)) == pytest.approx(0.0, abs=1e-7)


def test_osqp_backend_agrees_with_jax_backend():
    x, u = np.array([9.0, 1.3]), np.array([1.0])
    a = wall_asif(backend="jax").filter(x, u, 0.1)
    b = wall_asif(backend="osqp").filter(x, u, 0.1)
    np.testing.assert_allclose(a.u, b.u, atol=1e-6)
    assert b.status == "ok" and b.active == a.active


def test_infeasible_qp_returns_backup_never_the_desired_command():
    # needs u ≥ 2 but |u| ≤ 1: infeasible by construction
    c = rta.Constraint("impossible", lambda x, p: x[1] - 2.0 * 0.0, alpha=1.0)
    asif = rta.ExplicitASIF(double_integrator(), [c], backup=BRAKE)
    x = np.array([0.0, -3.0])
    res = asif.filter(x, np.array([1.0]), 0.1)
    assert res.status == "infeasible" and res.fallback == "backup" and res.mode == "backup"
    np.testing.assert_allclose(res.u, [-1.0])
    # without a backup: the least-violating action (u ≥ 3 wanted, u = 1 the closest in the bounds)
    res2 = rta.ExplicitASIF(double_integrator(), [c], fail_safe=[0.25]).filter(x, np.array([1.0]), 0.1)
    assert res2.status == "infeasible" and res2.fallback == "relaxed" and res2.mode == "relaxed"
    np.testing.assert_allclose(res2.u, [1.0])
    # and the configured fail-safe when that cannot be computed either (non-finite row)
    nan_row = rta.InequalityRow("nan", lambda x, p: jnp.array([1.0]), lambda x, p: jnp.log(-1.0 - x[1] ** 2))
    res3 = rta.ExplicitASIF(double_integrator(), [c], rows=[nan_row], fail_safe=[0.25]).filter(x, np.array([1.0]), 0.1)
    assert res3.status == "nonfinite" and res3.fallback == "fail_safe"
    np.testing.assert_allclose(res3.u, [0.25])


def test_object_form_runs_the_backup_as_a_second_program_with_the_same_result():
    # The object form leaves the ASIF's backup out of the per-call program; when the QP fails it
    # runs it separately. Action, mode, intervening flag and backup state must match the
    # functional step's in-graph fallback.
    c = rta.Constraint("impossible", lambda x, p: x[1] - 2.0 * 0.0, alpha=1.0)

    def counting_brake(x, k, p):
        return jnp.array([-0.5 - 0.1 * k]), k + 1.0

    backup = rta.BackupController(counting_brake, init=jnp.float64(0.0))
    asif = rta.ExplicitASIF(double_integrator(), [c], backup=backup)
    step = jax.jit(asif.step, static_argnums=3)
    st = asif.init()
    for x, u_des in [([0.0, -3.0], [1.0]), ([0.0, -3.0], [-0.5]), ([0.0, 1.0], [0.3]), ([0.0, -2.0], [0.0])]:
        x, u_des = np.array(x), np.array(u_des)
        u, st, info = step(st, x, u_des, 0.1)
        res = asif.filter(x, u_des, 0.1)
        np.testing.assert_allclose(res.u, u, atol=1e-12)
        assert res.mode == rta.filters.records.MODE_NAMES[int(info.mode)]
        assert res.intervening == bool(info.intervening)
        assert res.status == rta.status.STATUS_NAMES[int(info.status)]
        assert (res.fallback is not None) == bool(info.fallback)
        np.testing.assert_allclose(np.asarray(asif.state.c), np.asarray(st.c))
    assert float(st.c) == 3.0  # the backup ran (and advanced its state) on the three failed calls


def test_team_filter_matches_separate_filters_including_deferred_fallbacks():
    # Agent i must keep its velocity >= p["v_min"]; u in [-1, 1] and α(h) = h, so v = -3.5 with
    # v_min = -2 needs u >= 1.5: infeasible (the counting backup acts) while the others get the QP.
    def need(x, p):
        return x[1] - p["v_min"]

    c = rta.Constraint("v_floor", need, alpha=1.0)
    backup = rta.BackupController(lambda x, k, p: (jnp.array([0.5 + 0.1 * k]), k + 1.0), init=jnp.float64(0.0))
    base = rta.ExplicitASIF(double_integrator(), [c], backup=backup, params={"v_min": jnp.float64(0.0)})
    params = [{"v_min": jnp.float64(v)} for v in (-2.0, -10.0, -3.5)]
    team = rta.TeamFilter(base, params, names=["a", "b", "c"])
    solo = [base.with_params(p) for p in params]
    for x, U in [([0.0, -3.5], [[-1.0], [-1.0], [-1.0]]), ([0.0, -3.5], [[0.2], [0.0], [-0.7]]), ([1.0, 0.5], [[0.0], [1.0], [-1.0]])]:
        x, U = np.array(x), np.array(U)
        got = team.filter(x, U, 0.1)
        for r, f, u in zip(got, solo, U):
            want = f.filter(x, u, 0.1)
            np.testing.assert_allclose(r.u, want.u, atol=1e-12)
            assert (r.mode, r.status, r.fallback, r.intervening, r.active) == (
                want.mode, want.status, want.fallback, want.intervening, want.active)
            assert r.values == pytest.approx(want.values)
    assert [float(s.c) for s in team.states] == [float(f.state.c) for f in solo]
    assert [float(f.state.c) for f in solo] == [2.0, 0.0, 0.0]
    with pytest.raises(rta.InvalidInputError, match=r"shape \(3, 1\)"):
        team.filter(np.zeros(2), np.zeros(3), 0.1)
    with pytest.raises(rta.InvalidInputError, match="u_des contains NaN"):
        team.filter(np.zeros(2), np.array([[0.0], [np.nan], [0.0]]), 0.1)
    with pytest.raises(rta.InvalidInputError, match="state contains NaN"):
        team.filter(np.array([np.inf, 0.0]), np.zeros((3, 1)), 0.1)
    with pytest.raises(ValueError, match="2 names for 3"):
        rta.TeamFilter(base, params, names=["a", "b"])


def test_bad_input_raises_in_object_form():
    asif = wall_asif()
    with pytest.raises(rta.InvalidInputError, match=r"shape \(2,\)"):
        asif.filter(np.zeros(3), np.array([0.0]), 0.1)
    with pytest.raises(rta.InvalidInputError, match="NaN/inf at indices \\[1\\]"):
        asif.filter(np.array([0.0, np.nan]), np.array([0.0]), 0.1)
    with pytest.raises(rta.InvalidInputError, match="u_des contains NaN"):
        asif.filter(np.zeros(2), np.array([np.inf]), 0.1)
    with pytest.raises(rta.InvalidInputError, match="dt must be positive"):
        asif.filter(np.zeros(2), np.zeros(1), -0.1)
    with pytest.raises(rta.InvalidInputError, match="numeric"):
        asif.filter(["a", "b"], np.zeros(1), 0.1)
    assert issubclass(rta.InvalidInputError, ValueError)


def test_object_form_input_edge_cases():
    asif = wall_asif()
    first = asif.filter(np.zeros(2), np.zeros(1), 0.1)
    # a compiled dt given as another numeric type is the same dt
    assert asif.filter(np.zeros(2), np.zeros(1), np.float64(0.1)).u == first.u
    for bad in ([0.1], "x", None, float("nan"), float("inf"), 0.0):
        with pytest.raises(rta.InvalidInputError, match="dt must be"):
            asif.filter(np.zeros(2), np.zeros(1), bad)
    # huge but finite values are not mistaken for NaN/inf (the cheap sum check overflows)
    res = asif.filter(np.array([-1e308, -1e308]), np.array([0.0]), 0.1)
    assert res.status in {"ok", "infeasible", "solver_failed", "nonfinite", "verify_failed"}
    # a rejected call leaves the filter state alone
    before = asif._flat.copy()
    with pytest.raises(rta.InvalidInputError):
        asif.filter(np.array([np.nan, 0.0]), np.zeros(1), 0.1)
    np.testing.assert_array_equal(asif._flat, before)


def test_importing_rta_service_turns_off_async_cpu_dispatch():
    # A filter call is tiny: a hand-off to a worker thread costs more than the work.
    import subprocess
    import sys

    code = "import rta_service, jax; print(jax.config.read('jax_cpu_enable_async_dispatch'))"
    env = {k: v for k, v in os.environ.items() if k != "JAX_CPU_ENABLE_ASYNC_DISPATCH"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
    assert "RuntimeWarning" not in out.stderr
    late = "import jax, jax.numpy as jnp; jnp.ones(1).block_until_ready(); import rta_service"
    out = subprocess.run([sys.executable, "-W", "always", "-c", late], env=env, capture_output=True, text=True, check=True)
    assert "imported after JAX created its CPU client" in out.stderr  # too late to apply: say so
    env["JAX_CPU_ENABLE_ASYNC_DISPATCH"] = "true"  # the user's explicit choice wins
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


def test_bad_input_gives_a_status_in_functional_form():
    asif = wall_asif(backup=BRAKE)
    step = jax.jit(asif.step, static_argnums=3)
    st = asif.init()
    u, _, info = step(st, jnp.array([0.0, 1.0]), jnp.array([jnp.nan]), 0.1)
    assert int(info.status) == rta.status.INVALID_INPUT and bool(info.fallback)
    np.testing.assert_allclose(u, [-1.0])  # the state is fine, so the backup acts
    u, _, info = step(st, jnp.array([jnp.nan, 1.0]), jnp.array([0.5]), 0.1)
    assert int(info.status) == rta.status.INVALID_INPUT
    np.testing.assert_allclose(u, [0.0])  # no trustworthy state: the fail-safe
    with pytest.raises(rta.InvalidInputError):
        asif.step(st, jnp.zeros(3), jnp.zeros(1), 0.1)


def test_out_of_bounds_desired_command_is_clipped_and_reported():
    res = wall_asif().filter(np.array([0.0, 0.0]), np.array([5.0]), 0.1)
    np.testing.assert_allclose(res.u, [1.0])
    assert res.intervening


def test_enable_disable_at_run_time_does_not_recompile():
    asif = wall_asif()
    x, u = np.array([9.0, 1.3]), np.array([1.0])
    assert asif.filter(x, u, 0.1).intervening
    asif.set_enabled("wall", False)
    res = asif.filter(x, u, 0.1)
    assert not res.intervening and res.active == ()
    asif.set_enabled("wall", True)
    assert asif.filter(x, u, 0.1).intervening
    assert len([key for key in asif._compiled if key != "fallback"]) == 1  # one step program (and its fallback)
    with pytest.raises(KeyError, match="unknown constraint"):
        asif.set_enabled("nope", True)


def test_direct_rows_and_soft_constraints():
    # direct row: u ≥ -0.2 (a rate/thrust limit), and a soft constraint that conflicts with it
    row = rta.InequalityRow("min_thrust", lambda x, p: jnp.array([1.0]), lambda x, p: -0.2)
    soft = rta.Constraint("soft_stop", lambda x, p: -x[1], alpha=100.0, slack_weight=10.0)
    asif = rta.ExplicitASIF(double_integrator(), [soft], rows=[row])
    res = asif.filter(np.array([0.0, 1.0]), np.array([1.0]), 0.1)
    assert res.status == "ok"
    # the hard row wins: u = -0.2 exactly although the soft constraint wants u ≤ -100
    np.testing.assert_allclose(res.u, [-0.2], atol=1e-7)
    assert "min_thrust" in res.active


def test_higher_slack_weight_means_higher_priority():
    s = double_integrator(u_max=10.0)
    lo = rta.Constraint("lo", lambda x, p: x[1] - 1.0, alpha=1.0, slack_weight=1.0)  # wants u ≥ 1 - ... (push up)
    hi = rta.Constraint("hi", lambda x, p: -x[1] - 1.0, alpha=1.0, slack_weight=100.0)  # wants u ≤ ...
    # at v = 0: lo needs u ≥ 1, hi needs u ≤ -1; the heavier one is violated less
    res = rta.ExplicitASIF(s, [lo, hi]).filter(np.zeros(2), np.zeros(1), 0.1)
    assert res.status == "ok"
    assert res.u[0] < -0.9


def test_simplex_switches_and_latches():
    sx = rta.ExplicitSimplex(double_integrator(), [rta.Constraint("wall", braking_h)], BRAKE, latch_steps=2)
    safe_x = np.array([0.0, 0.0])
    assert sx.filter(safe_x, np.array([0.3]), 0.1).mode == "primary"
    res = sx.filter(np.array([9.0, 1.3]), np.array([1.0]), 0.1)
    assert res.mode == "backup" and res.intervening and res.status == "ok" and res.fallback is None
    assert res.active == ("wall",)
    # latched for two more steps although the command is now safe
    assert [sx.filter(safe_x, np.array([0.3]), 0.1).mode for _ in range(3)] == ["backup", "backup", "primary"]


def test_stateful_backup_jits_and_its_state_survives_between_calls():
    count = rta.BackupController(lambda x, c, p: (jnp.array([-1.0]), c + 1), init=jnp.int32(0))
    sx = rta.ExplicitSimplex(double_integrator(), [rta.Constraint("wall", braking_h)], count)
    for _ in range(3):
        sx.filter(np.array([9.0, 1.3]), np.array([1.0]), 0.1)
    assert int(sx.state.c) == 3
    sx.reset()
    assert int(sx.state.c) == 0


def test_cascade_applies_filters_in_order():
    cap = rta.ExplicitASIF(double_integrator(), [rta.Constraint("speed", lambda x, p: 0.5 - x[1], alpha=1.0)])
    cas = rta.Cascade([cap, wall_asif()])
    res = cas.filter(np.array([9.0, 1.3]), np.array([1.0]), 0.1)
    assert set(res.values) == {"0.speed", "1.wall"}
    assert res.intervening
    # the wall filter (highest priority) acted last on the speed filter's output
    inner = cap.filter(np.array([9.0, 1.3]), np.array([1.0]), 0.1).u
    np.testing.assert_allclose(res.u, wall_asif().filter(np.array([9.0, 1.3]), inner, 0.1).u)
    cas.set_enabled("1.wall", False)
    np.testing.assert_allclose(cas.filter(np.array([9.0, 1.3]), np.array([1.0]), 0.1).u, inner)


def test_state_converter_accepts_user_objects():
    class Cart:
        def __init__(self, pos, vel):
            self.pos, self.vel = pos, vel

    asif = wall_asif(state_converter=lambda c: np.array([c.pos, c.vel]))
    assert asif.filter(Cart(0.0, 1.0), np.array([0.5]), 0.1).status == "ok"


def test_functional_form_vmaps_over_agents_and_scans_over_time():
    asif = wall_asif(backup=BRAKE)
    sys = asif.system

    def episode(x0):
        def body(carry, _):
            x, st = carry
            u, st, info = asif.step(st, x, jnp.array([1.0]), 0.05)
            return (sys.step(x, u, 0.05), st), (x[0], u[0], info.status)

        _, (pos, u, status) = jax.lax.scan(body, (x0, asif.init()), None, length=300)
        return pos, u, status

    x0s = jnp.array([[0.0, 0.0], [5.0, 1.0], [8.0, 0.5]])
    pos, u, status = jax.jit(jax.vmap(episode))(x0s)
    assert pos.shape == (3, 300)
    assert float((WALL - pos).min()) > -1e-6
    assert float(jnp.abs(u).max()) <= 1.0
    assert int((status == rta.status.OK).sum()) > 800  # the QP answer is used nearly always


def test_rta_state_maps_the_input_inside_the_graph():
    # the caller's state is [velocity, position]; the filter's model is [position, velocity]
    swap = lambda x, p: x[jnp.array([1, 0])]  # noqa: E731
    plain, swapped = wall_asif(), wall_asif(rta_state=swap)
    a = plain.filter(np.array([9.0, 1.1]), np.array([1.0]), 0.1)
    b = swapped.filter(np.array([1.1, 9.0]), np.array([1.0]), 0.1)
    np.testing.assert_allclose(a.u, b.u)
    assert a.values == b.values
    u, _, _ = jax.jit(swapped.step, static_argnums=3)(swapped.init(), jnp.array([1.1, 9.0]), jnp.array([1.0]), 0.1)
    np.testing.assert_allclose(u, a.u)
