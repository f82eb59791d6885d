"""Fail closed in the implicit filters and their external simulators (issue 13, items 1, 2, 3 and 10).

Nothing the filter cannot verify may let the desired command through:

1. implicit ASIF: a trajectory row the control cannot act on is dropped only
   where the constraint holds; a violated point without authority is
   ``infeasible``; a non-finite row, constraint value or trajectory state is
   ``nonfinite`` (implicit Simplex: the same for values and states);
2. an external simulator's word is checked: non-finite or wrongly shaped
   rollouts are failed rollouts (``trajectory == "model_fallback"``), an FMU
   plant step that goes non-finite is an error;
3. a propagator whose state or input size differs from the system's is refused
   at build;
10. the backup-jit cache does not keep a freed backup (or hand its code to a new one).
"""

from __future__ import annotations

import gc
import weakref

import jax.numpy as jnp
import numpy as np
import pytest

import rta_service as rta
from conftest import braking_h, double_integrator
from rta_service.propagators import Trajectory

DT = 0.05
ZERO = rta.BackupController.stateless(lambda x, p: jnp.array([-x[1]]), name="damp")


def drifting(drift=lambda x: -1.0) -> rta.ControlAffineSystem:
    """A double integrator (x0, x1, controlled) plus a state x2 the control cannot move: ẋ2 = drift(x)."""
    return rta.ControlAffineSystem(
        lambda x, p: jnp.array([x[1], 0.0, drift(x)]),
        lambda x, p: jnp.array([[0.0], [1.0], [0.0]]),
        u_min=-1.0,
        u_max=1.0,
    )


WALL = rta.Constraint("wall", lambda x, p: braking_h(x, p), alpha=5.0)
U_DES = np.array([0.7])


def _asif(system, constraints, **kw):
    return rta.ImplicitASIF(system, constraints, ZERO, backup_window=kw.pop("backup_window", 20), **kw)


def _simplex(system, constraints, **kw):
    return rta.ImplicitSimplex(system, constraints, ZERO, backup_window=kw.pop("backup_window", 20), **kw)


def _assert_backup(res, status):
    assert res.status == status, res
    assert res.fallback == "backup" and res.mode == "backup"
    np.testing.assert_allclose(res.u, [0.0])  # the damping backup at x1 = 0, not u_des


# ------------------------------------------------- 1. implicit ASIF rows
def test_asif_violated_constraint_on_an_unactuated_state_now_is_infeasible():
    sys = drifting(lambda x: 0.0)
    lag = rta.Constraint("lag", lambda x, p: x[2])  # x2 = -1 < 0 and the control cannot move it
    res = _asif(sys, [WALL, lag]).filter(np.array([0.0, 0.0, -1.0]), U_DES, DT)
    _assert_backup(res, "infeasible")


def test_asif_violation_ahead_on_an_unactuated_state_is_infeasible():
    sys = drifting(lambda x: -1.0)  # x2 = 0.5 now, negative after 0.5 s (inside the 1 s window)
    lag = rta.Constraint("lag", lambda x, p: x[2])
    res = _asif(sys, [WALL, lag]).filter(np.array([0.0, 0.0, 0.5]), U_DES, DT)
    _assert_backup(res, "infeasible")


def test_asif_rows_without_authority_that_hold_are_still_dropped():
    sys = drifting(lambda x: 0.0)
    lag = rta.Constraint("lag", lambda x, p: x[2])  # holds everywhere, no authority anywhere
    position = rta.Constraint("position", lambda x, p: 9.0 - x[0], alpha=2.0)  # relative degree 2: j = 0 has no authority
    res = _asif(sys, [WALL, lag, position]).filter(np.array([0.0, 0.0, 1.0]), U_DES, DT)
    assert res.status == "ok" and res.fallback is None and not res.intervening
    np.testing.assert_allclose(res.u, U_DES)


@pytest.mark.parametrize("bad", [np.nan, -np.inf, np.inf], ids=["nan", "minus_inf", "plus_inf"])
def test_asif_nonfinite_constraint_value_ahead_is_nonfinite(bad):
    sys = drifting(lambda x: -1.0)
    odd = rta.Constraint("odd", lambda x, p: jnp.where(x[2] < 0, bad, 1.0))  # no authority: its rows used to vanish
    res = _asif(sys, [WALL, odd]).filter(np.array([0.0, 0.0, 0.5]), U_DES, DT)
    _assert_backup(res, "nonfinite")


def test_asif_nonfinite_value_at_an_unselected_point_is_nonfinite():
    # NaN at one trajectory point only, which the row reduction does not keep (window=2, keep_min=0 -> all
    # points are kept when H is small, so use a long window with few kept points)
    sys = drifting(lambda x: -1.0)
    spike = rta.Constraint("spike", lambda x, p: jnp.where(jnp.abs(x[2] + 0.3) < 0.02, jnp.nan, 10.0 + x[2]))
    f = _asif(sys, [WALL, spike], backup_window=40, window=2, keep_min=1)
    res = f.filter(np.array([0.0, 0.0, 0.5]), U_DES, DT)
    _assert_backup(res, "nonfinite")


def test_asif_nonfinite_trajectory_state_is_nonfinite():
    # the unconstrained state x2 goes NaN along the backup trajectory; the wall rows stay finite
    sys = drifting(lambda x: jnp.where(x[2] < 0, jnp.nan, -1.0))
    res = _asif(sys, [WALL]).filter(np.array([0.0, 0.0, 0.5]), U_DES, DT)
    _assert_backup(res, "nonfinite")


def test_asif_nonfinite_direct_row_is_nonfinite():
    row = rta.InequalityRow("cap", lambda x, p: jnp.array([1.0]), lambda x, p: jnp.inf)
    res = _asif(drifting(lambda x: 0.0), [WALL], rows=[row]).filter(np.array([0.0, 0.0, 1.0]), U_DES, DT)
    _assert_backup(res, "nonfinite")


@pytest.mark.parametrize("make", [_asif, _simplex], ids=["asif", "simplex"])
def test_disabled_constraints_do_not_trigger(make):
    sys = drifting(lambda x: -1.0)
    odd = rta.Constraint("odd", lambda x, p: jnp.where(x[2] < 0, jnp.nan, -1.0), enabled=False)
    lag = rta.Constraint("lag", lambda x, p: x[2], enabled=False)
    f = make(sys, [WALL, odd, lag])
    res = f.filter(np.array([0.0, 0.0, 0.5]), U_DES, DT)
    assert res.status == "ok" and res.fallback is None and not res.intervening
    np.testing.assert_allclose(res.u, U_DES)
    f.set_enabled("odd", True)
    _assert_backup(f.filter(np.array([0.0, 0.0, 0.5]), U_DES, DT), "nonfinite")


# ------------------------------------------------- 1. implicit Simplex
def test_simplex_nonfinite_trajectory_state_is_nonfinite():
    sys = drifting(lambda x: jnp.where(x[2] < 0, jnp.nan, -1.0))
    _assert_backup(_simplex(sys, [WALL]).filter(np.array([0.0, 0.0, 0.5]), U_DES, DT), "nonfinite")


@pytest.mark.parametrize("bad", [np.nan, np.inf], ids=["nan", "inf"])
def test_simplex_nonfinite_constraint_value_is_nonfinite(bad):
    sys = drifting(lambda x: -1.0)
    odd = rta.Constraint("odd", lambda x, p: jnp.where(x[2] < 0, bad, 1.0))
    _assert_backup(_simplex(sys, [WALL, odd]).filter(np.array([0.0, 0.0, 0.5]), U_DES, DT), "nonfinite")


def test_simplex_nonfinite_backup_set_is_nonfinite():
    sys = drifting(lambda x: -1.0)
    bs = rta.Constraint("stopped", lambda x, p: jnp.where(x[2] < 0, jnp.nan, 1.0))
    _assert_backup(_simplex(sys, [WALL], backup_set=bs).filter(np.array([0.0, 0.0, 0.5]), U_DES, DT), "nonfinite")


# ------------------------------------------------- 2. lying external propagators
def _exact_cart(x, u, dt):
    return np.array([x[0] + x[1] * dt + 0.5 * u[0] * dt**2, x[1] + u[0] * dt])


class NaNLiar(rta.CallbackPropagator):
    """Returns NaN states from step 5 on and says ok."""

    def rollout(self, *a, **k):
        tr = super().rollout(*a, **k)
        xs = np.array(tr.xs)
        xs[5:] = np.nan
        return Trajectory(xs, tr.cs, tr.us, np.bool_(True))


class ShapeLiar(rta.CallbackPropagator):
    """Returns a trajectory of the wrong shape and says ok."""

    def __init__(self, cut, *a, **k):
        super().__init__(*a, **k)
        self.cut = cut

    def rollout(self, *a, **k):
        tr = super().rollout(*a, **k)
        xs = np.array(tr.xs)
        xs = xs[:-1] if self.cut == "rows" else np.concatenate([xs, xs[:, :1]], axis=1)
        return Trajectory(xs, tr.cs, tr.us, True)


@pytest.mark.parametrize("kind", ["asif", "simplex"])
@pytest.mark.parametrize("liar", ["nan", "rows", "cols"])
def test_a_lying_propagator_is_a_failed_rollout(kind, liar):
    prop = NaNLiar(_exact_cart) if liar == "nan" else ShapeLiar(liar, _exact_cart)
    wall = rta.Constraint("wall", braking_h, alpha=5.0)
    cls = rta.ImplicitASIF if kind == "asif" else rta.ImplicitSimplex
    f = cls(double_integrator(), [wall], ZERO, backup_window=20, propagator=prop)
    res = f.filter(np.array([0.0, 0.5]), np.array([0.3]), DT)
    assert res.trajectory == "model_fallback"
    assert res.status == "ok"  # the model stood in and its trajectory is fine
    assert f.last_propagator_error is not None


def test_external_rollout_from_a_nonfinite_start_fails():
    prop = rta.CallbackPropagator(lambda x, u, dt: np.zeros(2))  # a simulator that never looks at x
    tr = prop.rollout(np.array([np.nan, 0.0]), ZERO, (), 5, DT, None)
    assert not bool(tr.ok)


def test_external_rollout_with_a_nonfinite_backup_command_fails():
    nan_backup = rta.BackupController.stateless(lambda x, p: jnp.array([jnp.nan]))
    prop = rta.CallbackPropagator(lambda x, u, dt: x + dt)  # a simulator that never looks at u
    tr = prop.rollout(np.array([0.0, 0.0]), nan_backup, (), 5, DT, None)
    assert not bool(tr.ok) and prop.last_error is not None


# ------------------------------------------------- 2. FMUs that produce NaN with status OK
pytest.importorskip("fmpy")
from rta_service.fmu import CWH_INPUTS, CWH_STATE, FMUError, FMUPlant, FMUPropagator, build_fmu  # noqa: E402

MSD = dict(state=["mass.s", "mass.v"], inputs=["f"])
# A valid (positive) mass so small that the RK4 inside the FMU overflows to inf/NaN within one step,
# and the FMU still says fmi2OK: a real FMU that returns non-finite states with status OK.
MSD_BROKEN = {"mass.m": 1e-300, "spring.c": 3.0, "damper.d": 0.4}


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    d = tmp_path_factory.mktemp("fmus_fail_closed")
    return {"msd": build_fmu(d, model="msd"), "cwh": build_fmu(d, model="cwh")}


def msd_model(m=2.0, c=3.0, d=0.4):
    return rta.ControlAffineSystem(
        lambda x, p: jnp.array([x[1], (-c * x[0] - d * x[1]) / m]),
        lambda x, p: jnp.array([[0.0], [1.0 / m]]),
        u_min=-5.0,
        u_max=5.0,
    )


@pytest.mark.parametrize("engine", ["python", "xla"])
def test_fmu_that_goes_nonfinite_with_status_ok_is_a_failed_rollout(fmus, engine):
    with FMUPropagator(fmus["msd"], parameters=MSD_BROKEN, rollout_engine=engine, **MSD) as prop:
        assert prop.rollout_engine == engine
        tr = prop.rollout(np.array([1.0, 0.0]), ZERO, (), 10, 0.1)
        assert tr.ok is False and "non-finite" in prop.last_error
        assert np.isfinite(tr.xs[0]).all() and np.isnan(tr.xs[1:]).all()
        assert np.isnan(prop.step(np.array([1.0, 0.0]), np.array([0.0]), 0.1)).all() and prop.last_ok is False
        # the same FMU with a valid mass: the failure does not stick
        with FMUPropagator(fmus["msd"], parameters={**MSD_BROKEN, "mass.m": 2.0}, rollout_engine=engine, **MSD) as good:
            assert good.rollout(np.array([1.0, 0.0]), ZERO, (), 10, 0.1).ok is True


@pytest.mark.parametrize("kind", ["asif", "simplex"])
def test_filter_on_a_nonfinite_fmu_uses_the_model(fmus, kind):
    cls = rta.ImplicitASIF if kind == "asif" else rta.ImplicitSimplex
    stretch = rta.Constraint("stretch", lambda x, p: 2.0 - x[0], alpha=2.0)
    with FMUPropagator(fmus["msd"], parameters=MSD_BROKEN, **MSD) as prop:
        f = cls(msd_model(), [stretch], ZERO, backup_window=10, backup_dt=0.1, propagator=prop)
        res = f.filter(np.array([1.0, 0.0]), np.array([0.0]), 0.1)
        assert res.trajectory == "model_fallback" and res.status == "ok"


def test_fmu_plant_step_that_goes_nonfinite_raises(fmus):
    with FMUPlant(fmus["msd"], parameters=MSD_BROKEN, x0=[1.0, 0.0], **MSD) as plant:
        x_before, t_before = plant.x, plant.time
        with pytest.raises(FMUError, match="non-finite"):
            plant.advance([0.0], 0.1)
        np.testing.assert_array_equal(plant.x, x_before)  # the plant's state is still the last finite one
        assert plant.time == t_before


def test_cosim_plant_step_that_goes_nonfinite_raises(fmus):
    from rta_service.cosim.plant import FMUScenarioPlant
    from rta_service.zoo import get_scenario

    scen = get_scenario("integrator", dim=1)
    with FMUScenarioPlant(scen, fmus["msd"], parameters=MSD_BROKEN, **MSD) as plant:
        plant.reset(np.array([1.0, 0.0]))
        with pytest.raises(FMUError, match="non-finite"):
            plant.step({"agent": np.array([0.0])}, 0.1)
        with pytest.raises(FMUError, match="non-finite"):
            plant.reset(np.array([np.nan, 0.0]))


# ------------------------------------------------- 3. size mismatches
@pytest.mark.parametrize("cls", [rta.ImplicitASIF, rta.ImplicitSimplex])
def test_fmu_with_other_sizes_is_refused_at_build(fmus, cls):
    wall = rta.Constraint("wall", braking_h, alpha=5.0)
    with FMUPropagator(fmus["cwh"], state=CWH_STATE, inputs=CWH_INPUTS, parameters={"m": 12.0, "n": 0.001027}) as cwh:
        with pytest.raises(ValueError, match=r"6.*2|2.*6"):  # 6-state FMU, 2-state model
            cls(double_integrator(), [wall], ZERO, backup_window=10, propagator=cwh)


@pytest.mark.parametrize("cls", [rta.ImplicitASIF, rta.ImplicitSimplex])
def test_input_less_fmu_against_a_model_with_inputs_is_refused(fmus, cls):
    six = rta.ControlAffineSystem(
        lambda x, p: jnp.concatenate([x[3:], jnp.zeros(3)]),
        lambda x, p: jnp.zeros((6, 1)).at[3, 0].set(1.0),
        u_min=-1.0, u_max=1.0, n=6,
    )
    far = rta.Constraint("far", lambda x, p: 1e4 - x[0])
    back = rta.BackupController.stateless(lambda x, p: jnp.zeros(1))
    with FMUPropagator(fmus["cwh"], state=CWH_STATE, inputs=[], parameters={"m": 12.0, "n": 0.001027}) as cwh:
        assert cwh.m == 0
        with pytest.raises(ValueError, match=r"0 inputs.*has 1"):
            cls(six, [far], back, backup_window=10, propagator=cwh)


def test_external_propagator_that_declares_its_sizes_is_checked_at_build():
    wall = rta.Constraint("wall", braking_h, alpha=5.0)
    prop = rta.CallbackPropagator(_exact_cart, n=3, m=1)
    assert (prop.n, prop.m) == (3, 1)
    with pytest.raises(ValueError, match=r"3.*2|2.*3"):
        rta.ImplicitASIF(double_integrator(), [wall], ZERO, propagator=prop)
    with pytest.raises(ValueError, match=r"inputs?"):
        rta.ImplicitSimplex(double_integrator(), [wall], ZERO, propagator=rta.CallbackPropagator(_exact_cart, m=2))
    ok = rta.CallbackPropagator(_exact_cart, n=2, m=1)
    rta.ImplicitASIF(double_integrator(), [wall], ZERO, propagator=ok)  # matching sizes build
    with pytest.raises(ValueError, match="shape"):
        ok.rollout(np.zeros(3), ZERO, (), 3, DT, None)


# ------------------------------------------------- 10. the backup-jit cache
def _const_backup(v):
    return rta.BackupController.stateless(lambda x, p: jnp.array([v]), name=f"const{v}")


def _check_backup_cache(rollout):
    a = _const_backup(1.0)
    assert np.asarray(rollout(a).us)[0, 0] == 1.0
    ref, old_id = weakref.ref(a), id(a)
    del a
    gc.collect()
    assert ref() is None  # the cache does not keep a freed backup alive
    b = None
    for _ in range(200):  # try for a backup at the freed one's address
        b = _const_backup(-1.0)
        if id(b) == old_id:
            break
    assert np.asarray(rollout(b).us)[0, 0] == -1.0  # the new backup's behaviour, whatever its id


def test_external_propagator_backup_cache_is_safe():
    prop = rta.CallbackPropagator(_exact_cart)
    _check_backup_cache(lambda bk: prop.rollout(np.zeros(2), bk, (), 3, DT, None))


@pytest.mark.parametrize("engine", ["python", "xla"])
def test_fmu_backup_cache_is_safe(fmus, engine):
    with FMUPropagator(fmus["msd"], parameters={**MSD_BROKEN, "mass.m": 2.0}, rollout_engine=engine, **MSD) as prop:
        _check_backup_cache(lambda bk: prop.rollout(np.zeros(2), bk, (), 3, 0.1))


def test_one_backup_cache_for_all_propagators():
    from rta_service import fmu, propagators

    assert fmu.jitted_backup is propagators.jitted_backup
    bk = _const_backup(2.0)
    assert propagators.jitted_backup(bk) is propagators.jitted_backup(bk)


def test_unweakrefable_backups_are_cached_by_identity_and_bounded():
    from rta_service import propagators

    class Slotted:
        __slots__ = ("v",)

        def __init__(self, v):
            self.v = v

        def __call__(self, x, c, p):
            return jnp.array([self.v]), c

    prop = rta.CallbackPropagator(_exact_cart)
    for v in range(3 * propagators.BACKUP_CACHE_STRONG_LIMIT):
        assert np.asarray(prop.rollout(np.zeros(2), Slotted(float(v)), (), 1, DT, None).us)[0, 0] == v
    assert propagators.backup_cache_strong_size() <= propagators.BACKUP_CACHE_STRONG_LIMIT
