"""Implicit Simplex and implicit ASIF: sensitivities, closed-loop safety, external propagators."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rta_service as rta
from rta_service.filters.trajectory import trajectory_sensitivities
from conftest import WALL, double_integrator

DT = 0.05
BRAKE = rta.BackupController.stateless(lambda x, p: jnp.array([-1.0]), name="brake")


def pendulum():
    return rta.ControlAffineSystem(
        lambda x, p: jnp.array([x[1], -jnp.sin(x[0]) - 0.1 * x[1]]),
        lambda x, p: jnp.array([[0.0], [1.0 + 0.2 * jnp.cos(x[0])]]),
        u_min=-2.0,
        u_max=2.0,
        substeps=3,
    )


def fd_jacobian(fn, x0, eps=1e-6):
    cols = []
    for i in range(x0.size):
        e = np.zeros_like(x0)
        e[i] = eps
        cols.append((np.asarray(fn(x0 + e)) - np.asarray(fn(x0 - e))) / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("stateful", [False, True], ids=["stateless", "integral_backup"])
def test_sensitivities_match_finite_differences_of_the_rk4_rollout(stateful):
    sys = pendulum()
    if stateful:  # PI backup: its state depends on x0 and must be differentiated through
        backup = rta.BackupController(
            lambda x, c, p: (jnp.array([-1.5 * x[0] - 0.8 * x[1] - 0.3 * c]), c + 0.1 * x[0]), init=jnp.array(0.0)
        )
    else:
        backup = rta.BackupController.stateless(lambda x, p: jnp.array([-1.5 * x[0] - 0.8 * x[1]]))
    x0 = np.array([0.6, -0.3])
    H = 40
    traj = sys.rollout(x0, backup, backup.initial_state(), H, 0.1)
    S = trajectory_sensitivities(sys.step, backup, sys, traj.xs, traj.cs, 0.1, None)
    fd = fd_jacobian(lambda z: sys.rollout(z, backup, backup.initial_state(), H, 0.1).xs, x0)
    assert S.shape == (H + 1, 2, 2)
    np.testing.assert_allclose(S[0], np.eye(2))
    err = np.abs(np.asarray(S) - fd).max() / np.abs(fd).max()
    assert err <= 1e-6, err


def test_sensitivities_on_an_external_trajectory_use_the_jax_model():
    sys = double_integrator()
    xs = jnp.asarray(np.cumsum(np.ones((11, 2)), axis=0))  # any trajectory: S depends only on the model
    S = trajectory_sensitivities(sys.step, BRAKE, sys, xs, (), DT, None)
    np.testing.assert_allclose(S[10], [[1.0, 10 * DT], [0.0, 1.0]], atol=1e-12)


def wall_filters(window=80, condition="discrete"):
    sys = double_integrator()
    wall = rta.Constraint("wall", lambda x, p: WALL - x[0], alpha=(20.0, 0.0))
    # the window is finite: require the backup to have stopped the cart by its end
    stopped = rta.Constraint("stopped", lambda x, p: -x[1], alpha=20.0)
    isx = rta.ImplicitSimplex(sys, [wall], BRAKE, backup_window=window, backup_set=stopped)
    # discrete-time rows: the sampled-data loop is exact at the samples (α·dt = 1 is the limit)
    ias = rta.ImplicitASIF(
        sys, [wall], BRAKE, backup_window=window, keep_min=3, backup_set=stopped, condition=condition
    )
    return isx, ias


def test_backup_window_validation():
    with pytest.raises(ValueError, match="backup_window"):
        rta.ImplicitASIF(double_integrator(), [rta.Constraint("w", lambda x, p: x[0])], BRAKE, backup_window=0)
    with pytest.raises(ValueError, match="condition"):
        rta.ImplicitASIF(double_integrator(), [rta.Constraint("w", lambda x, p: x[0])], BRAKE, condition="sometimes")


def test_implicit_asif_labels_name_the_trajectory_point():
    _, ias = wall_filters()
    res = ias.filter(np.array([9.5, 0.95]), np.array([1.0]), DT)
    assert res.status == "ok" and res.intervening and res.trajectory == "jax"
    assert all(lbl.startswith("wall@") for lbl in res.active)
    j = int(res.active[0].split("@")[1])
    assert 0 < j <= 80


def closed_loop(f, x0s, steps=300):
    sys = f.system

    def episode(x0):
        def body(carry, k):
            x, st = carry
            u, st, info = f.step(st, x, jnp.array([1.0]), DT)  # adversarial: full thrust at the wall
            return (sys.step(x, u, DT), st), (x[0], u[0], info.intervening, info.status)

        _, out = jax.lax.scan(body, (x0, f.init()), jnp.arange(steps))
        return out

    return jax.jit(jax.vmap(episode))(x0s)


def test_both_implicit_filters_keep_the_wall_from_1000_safe_starts(rng):
    isx, ias = wall_filters()
    cand = np.column_stack([rng.uniform(-10, WALL, 4000), rng.uniform(-3, 3, 4000)])
    # implicitly safe: braking at 1 m/s² stops before the wall
    stop = cand[:, 0] + np.maximum(cand[:, 1], 0) ** 2 / 2.0
    x0s = jnp.asarray(cand[stop <= WALL][:1000])
    assert x0s.shape[0] == 1000
    measured = {}
    for name, f in {"simplex": isx, "asif": ias}.items():
        pos, u, intervening, status = closed_loop(f, x0s)
        assert float((WALL - pos).min()) >= -1e-6, name
        assert float(jnp.abs(u).max()) <= 1.0 + 1e-12
        assert float((status == rta.status.OK).mean()) > 0.99, name
        deviation = jnp.abs(u - 1.0)
        measured[name] = {
            "step_rate": float(intervening.mean()),
            "mean_deviation": float(deviation.mean()),
            "per_intervention": float(deviation.sum() / intervening.sum()),
        }
    # Measured relation (push-at-the-wall primary): ASIF intervenes on more steps (≈0.78 vs 0.50:
    # Simplex's full braking throws the cart back), but each intervention is much smaller (≈1.27 vs
    # 2.0) and its total deviation from the primary is no larger.
    s, a = measured["simplex"], measured["asif"]
    assert a["per_intervention"] < 0.8 * s["per_intervention"], measured
    assert a["mean_deviation"] <= s["mean_deviation"] * (1 + 1e-3), measured


def test_continuous_condition_leaves_only_the_sample_and_hold_gap(rng):
    # the continuous rows hold at the samples, not between them: the overshoot is bounded by ½·u_max·dt²
    _, ias = wall_filters(condition="continuous")
    pos, *_ = closed_loop(ias, jnp.array([[0.0, 0.0], [9.0, 1.0], [5.0, 2.0]]))
    assert float((WALL - pos).min()) >= -0.5 * DT**2 - 1e-9


class MismatchedCart:
    """A numpy 'simulator' of the cart whose actuator is 5 % weaker than the JAX model says."""

    gain = 0.95

    def __init__(self):
        self.calls = 0
        self.fail_at = None

    def __call__(self, x, u, dt):
        self.calls += 1
        if self.fail_at is not None and self.calls == self.fail_at:
            raise RuntimeError("simulator crashed")
        a = self.gain * u[0]
        return np.array([x[0] + x[1] * dt + 0.5 * a * dt**2, x[1] + a * dt])


MODEL_ERROR_MARGIN = 0.1  # m: the JAX model overstates braking by 5 %, worth ≤ 6 cm of stopping distance here


def external_filters(sim):
    sys = double_integrator()
    wall = rta.Constraint("wall", lambda x, p: WALL - MODEL_ERROR_MARGIN - x[0], alpha=(20.0, 0.0))
    stopped = rta.Constraint("stopped", lambda x, p: -x[1], alpha=20.0)
    prop = rta.CallbackPropagator(sim, u_min=-1.0, u_max=1.0)
    kw = dict(backup_window=80, backup_set=stopped, propagator=prop)
    return (
        rta.ImplicitSimplex(sys, [wall], BRAKE, **kw),
        rta.ImplicitASIF(sys, [wall], BRAKE, keep_min=3, condition="discrete", **kw),
    )


def test_external_trajectory_stays_within_the_model_mismatch():
    sim = MismatchedCart()
    prop = rta.CallbackPropagator(sim, u_min=-1.0, u_max=1.0)
    x0 = np.array([2.0, 1.5])
    ext = prop.rollout(x0, BRAKE, (), 80, DT, None)
    model = double_integrator().rollout(x0, BRAKE, (), 80, DT)
    assert bool(ext.ok) and ext.xs.shape == (81, 2)
    t = np.arange(81) * DT
    # |Δa| = 0.05 m/s² under full braking: |Δp| ≤ ½·0.05·t², |Δv| ≤ 0.05·t
    dp = np.abs(ext.xs[:, 0] - np.asarray(model.xs[:, 0]))
    dv = np.abs(ext.xs[:, 1] - np.asarray(model.xs[:, 1]))
    assert np.all(dp <= 0.5 * 0.05 * t**2 + 1e-12) and np.all(dv <= 0.05 * t + 1e-12)
    assert dp[-1] > 0.5 * 0.05 * t[-1] ** 2 * 0.99  # the mismatch is really there


@pytest.mark.parametrize("which", ["simplex", "asif"])
def test_external_propagator_keeps_the_mismatched_plant_safe(which):
    sim = MismatchedCart()
    f = dict(zip(["simplex", "asif"], external_filters(sim)))[which]
    plant = MismatchedCart()
    x = np.array([0.0, 0.0])
    min_gap, used, fallbacks = np.inf, set(), 0
    for _ in range(200):
        res = f.filter(x, np.array([1.0]), DT)
        used.add(res.trajectory)
        assert abs(res.u[0]) <= 1.0
        # the model is optimistic about braking: rarely the decision fails, and then the backup acts
        assert (res.status, res.fallback) in {("ok", None), ("infeasible", "backup")}, (res.status, res.fallback)
        assert res.fallback is None or res.mode == "backup"
        fallbacks += res.status != "ok"
        x = plant(x, res.u, DT)
        min_gap = min(min_gap, WALL - x[0])
    assert used == {"external"}
    assert fallbacks <= 100  # most decisions are the filter's own; the rest are the backup's
    assert min_gap >= -1e-6
    assert x[0] > 9.0  # it got close: the filter let the primary work


def test_a_failing_simulator_falls_back_to_the_model_for_one_call():
    sim = MismatchedCart()
    _, ias = external_filters(sim)
    x = np.array([5.0, 1.0])
    assert ias.filter(x, np.array([1.0]), DT).trajectory == "external"
    sim.fail_at = sim.calls + 10
    res = ias.filter(x, np.array([1.0]), DT)
    assert res.trajectory == "model_fallback" and res.status == "ok"
    assert ias.filter(x, np.array([1.0]), DT).trajectory == "external"


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("kind", ["implicit_simplex", "implicit_asif"])
def test_cwh_docking_runs_2000_steps_safely(kind, dim):
    # CWH docking with a stop-LQR backup and the distance-dependent speed limit (the zoo's scenario)
    from rta_service.sim import simulate_scan
    from rta_service.zoo import get_scenario

    res = simulate_scan(get_scenario(f"docking-{dim}d"), kind=kind, steps=2000)
    s = res.summary()
    assert s["steps"] == 2000
    assert s["violations"] == 0, s["min_phi"]
    assert min(s["min_phi"].values()) >= 0.0
    assert s["interventions"] > 100  # the aggressive primary really was filtered
    assert float(np.abs(res.us).max()) <= 1.0 + 1e-12


def test_external_rollouts_see_the_backup_clipped_to_the_bounds():
    sim = MismatchedCart()
    sim.gain = 1.0  # an exact simulator, with no bounds of its own
    hard_brake = rta.BackupController.stateless(lambda x, p: jnp.array([-5.0]))  # beyond |u| ≤ 1
    wall = rta.Constraint("wall", lambda x, p: WALL - x[0])
    f = rta.ImplicitSimplex(double_integrator(), [wall], hard_brake, backup_window=20,
                            propagator=rta.CallbackPropagator(sim))
    x = np.array([2.0, 1.5])
    xs, _, ok = f._host_trajectory(f.state, x, np.array([0.0]), DT, None)
    model = double_integrator().step(x, np.array([0.0]), DT)  # Simplex starts from the prediction
    expected = double_integrator().rollout(model, hard_brake, (), 20, DT).xs
    assert bool(ok)
    np.testing.assert_allclose(xs, expected, atol=1e-12)
