"""Implicit ASIF / implicit Simplex on FMU trajectories: docking-3d with the FMU as propagator and as plant.

One argument changes (``propagator=fmu_prop``): backup trajectories come from
the FMU, sensitivities from the JAX model along them. Runs are 2000 steps of
docking-3d with the scenario's backup window (60 steps of 1 s): about 1.3 ms
per filter call on the Python rollout engine, 3 s per run on the 2-core
machines (less on the default XLA engine). ``StepFault`` injects failures on
either engine. The FMI 3.0 build of the
plant gets shorter runs (it shares the C physics with the FMI 2.0 build, see
tests/test_fmu.py::test_fmi3_and_fmi2_builds_agree_bit_for_bit).
"""

from __future__ import annotations

import ctypes

import numpy as np
import pytest

pytest.importorskip("fmpy")

from rta_service.cosim import run_local  # noqa: E402
from rta_service.fmu import build_fmu, cwh_propagator  # noqa: E402
from rta_service.zoo import get_scenario  # noqa: E402

STEPS = 2000
KINDS = ["implicit_asif", "implicit_simplex"]


@pytest.fixture(scope="module")
def fmu_path(tmp_path_factory):
    return build_fmu(tmp_path_factory.mktemp("fmu-filters"))


@pytest.fixture(scope="module")
def fmu3_path(tmp_path_factory):
    return build_fmu(tmp_path_factory.mktemp("fmu3-filters"), fmi_version="3.0")


@pytest.fixture(scope="module")
def docking():
    return get_scenario("docking-3d")


class StepFault:
    """Fault injection at the FMI level: the ``at``-th ``doStep`` after arming returns Error (3).

    Both rollout engines are covered: the Python loop calls ``prop._instance.f_step``
    (signature ``(comp, t, h, noSetPrior)`` for FMI 2 and FMI 3 FMUs alike),
    the XLA engine the C function at ``prop._instance.api.raw_step`` (``fmi2DoStep`` /
    ``fmi3DoStep``), here replaced by a ctypes callback with that signature,
    so the fault also runs Python code from inside the XLA program.
    """

    def __init__(self, prop):
        self.real = prop._instance.f_step
        self.countdown = 0
        self.fired = 0
        self.calls = 0
        prop._instance.f_step = self
        if prop.rollout_engine == "xla":
            raw = prop._instance.api.raw_step
            proto = ctypes.CFUNCTYPE(raw.restype, *raw.argtypes)  # the FMU's own doStep signature (FMI 2 or 3)

            def raw_fault(comp, t, h, flag, *outs):
                return 3 if self._fire() else raw(comp, t, h, flag, *outs)

            self._raw_fault = proto(raw_fault)  # keep the callback alive
            prop._instance.api.raw_step = self._raw_fault

    def arm(self, at: int):
        self.countdown = int(at)

    def _fire(self) -> bool:
        self.calls += 1
        if self.countdown:
            self.countdown -= 1
            if self.countdown == 0:
                self.fired += 1
                return True
        return False

    def __call__(self, comp, t, h, flag):
        return 3 if self._fire() else self.real(comp, t, h, flag)


def _check_safe(summary, steps=STEPS):
    assert summary["violations"] == 0
    assert min(summary["min_phi"].values()) >= 0.0
    assert summary["steps"] == steps


@pytest.mark.parametrize("kind", KINDS)
def test_fmu_trajectories_keep_docking_safe(docking, fmu_path, kind):
    res = run_local(docking, kind, fmu=fmu_path, steps=STEPS)
    s = res.summary()
    _check_safe(s)
    assert s["trajectory"] == {"external": STEPS}  # every backup trajectory came from the FMU
    assert s["propagator_mode"] == "rewind"
    assert s["interventions"] > 100  # the aggressive primary really needed the filter
    # same mass: the FMU and the JAX model agree to rounding (both exact ZOH)
    mm = s["model_mismatch"]
    assert mm["one_step"]["position_m"]["max"] < 1e-9
    assert mm["backup_trajectory"]["max_position_m"]["max"] < 1e-8
    assert np.linalg.norm(res.xs[-1, :3]) < 100.0  # it docked (got close), not just stopped far out


@pytest.mark.parametrize("kind", KINDS)
def test_mass_mismatch_stays_safe_and_is_reported(docking, fmu_path, kind):
    res = run_local(docking, kind, fmu=fmu_path, steps=STEPS, plant_mass=13.2)  # FMU 13.2 kg, JAX model 12 kg
    s = res.summary()
    _check_safe(s)
    assert s["trajectory"] == {"external": STEPS}
    mm = s["model_mismatch"]
    assert mm["plant_mass"] == 13.2 and mm["propagator_mass"] == 13.2 and mm["model_mass"] == 12.0
    # full thrust for 1 s: |Δv| = (1/12 − 1/13.2)·|u| ≈ 7.6e-3 m/s per axis
    assert 1e-3 < mm["one_step"]["velocity_mps"]["max"] < 0.02
    traj = mm["backup_trajectory"]
    assert traj["horizon_steps"] == 60 and traj["max_position_m"]["n"] == STEPS
    assert traj["max_position_m"]["max"] > 0.1  # the FMU's backup trajectory really differs from the model's


@pytest.mark.parametrize("kind", KINDS)
def test_one_argument_changes_the_trajectory_source(docking, fmu_path, kind):
    prop = cwh_propagator(fmu_path.parent)
    try:
        f_jax = docking.make_filter("deputy", kind)
        f_fmu = docking.make_filter("deputy", kind, propagator=prop)
        rng = np.random.default_rng(3)
        for _ in range(5):
            x = np.concatenate([rng.uniform(-800, 800, 3), rng.uniform(-0.5, 0.5, 3)])
            u_des = rng.uniform(-1, 1, 3)
            a, b = f_jax.filter(x, u_des, 1.0), f_fmu.filter(x, u_des, 1.0)
            assert a.trajectory == "jax" and b.trajectory == "external"
            assert a.intervening == b.intervening and a.status == b.status
            np.testing.assert_allclose(b.u, a.u, atol=1e-6)
    finally:
        prop.close()


def _check_failure_falls_back_then_retries(docking, prop, kind, do_step):
    """A failing doStep mid-rollout: that call uses the JAX model (the pure-JAX decision), the next the FMU."""
    fault = StepFault(prop)
    try:
        f = docking.make_filter("deputy", kind, propagator=prop)
        f_jax = docking.make_filter("deputy", kind)
        x = np.array([300.0, 200.0, 100.0, -0.6, -0.5, -0.4])
        u_des = np.array([-1.0, -1.0, -1.0])
        ref = f_jax.filter(x, u_des, 1.0)
        first = f.filter(x, u_des, 1.0)
        assert first.trajectory == "external" and first.intervening == ref.intervening
        np.testing.assert_allclose(first.u, ref.u, atol=1e-6)
        fault.arm(30)  # mid-rollout
        r = f.filter(x, u_des, 1.0)
        assert fault.fired == 1
        assert r.trajectory == "model_fallback" and do_step in prop.last_error
        assert r.status == ref.status and r.intervening == ref.intervening
        np.testing.assert_allclose(r.u, ref.u, atol=1e-9)
        again = f.filter(x, u_des, 1.0)
        assert again.trajectory == "external" and prop.last_ok
        np.testing.assert_allclose(again.u, ref.u, atol=1e-6)
    finally:
        prop.close()


@pytest.mark.parametrize("kind", KINDS)
def test_rollout_failure_uses_the_model_for_that_call_then_retries(docking, fmu_path, kind):
    _check_failure_falls_back_then_retries(docking, cwh_propagator(fmu_path.parent), kind, "fmi2DoStep")


def test_intermittent_failures_in_a_closed_loop_stay_safe(docking, fmu_path):
    faults = []

    def hook(prop):
        faults.append(StepFault(prop))
        return prop

    class Every:
        """Arms the fault on every 50th rollout."""

        def __init__(self, inner):
            self.inner, self.calls = inner, 0
            self.is_jax = False

        def step(self, *a):
            return self.inner.step(*a)

        def rollout(self, *a):
            self.calls += 1
            if self.calls % 50 == 0:
                faults[-1].arm(10)
            return self.inner.rollout(*a)

    res = run_local(docking, "implicit_asif", fmu=fmu_path, steps=500, propagator_hook=lambda p: Every(hook(p)))
    s = res.summary()
    assert s["violations"] == 0 and min(s["min_phi"].values()) >= 0
    assert s["trajectory"] == {"external": 490, "model_fallback": 10}
    assert faults[-1].fired == 10


def test_rollout_clips_the_backup_to_the_bounds(fmu_path):
    import jax.numpy as jnp

    from rta_service.backup import BackupController

    loud = BackupController.stateless(lambda x, p: jnp.array([5.0, -5.0, 0.5]), name="too-loud")
    x0 = np.array([100.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    with cwh_propagator(fmu_path.parent, u_min=-1.0, u_max=1.0) as clipped, cwh_propagator(fmu_path.parent) as raw:
        a = clipped.rollout(x0, loud, (), 5, 1.0)
        b = raw.rollout(x0, loud, (), 5, 1.0)
    np.testing.assert_array_equal(a.us, np.tile([1.0, -1.0, 0.5], (5, 1)))
    np.testing.assert_array_equal(b.us, np.tile([5.0, -5.0, 0.5], (5, 1)))
    assert np.abs(a.xs[-1, 3:]).max() < np.abs(b.xs[-1, 3:]).max()


# ----------------------------------------------------------------- FMI 3.0
FMI3_STEPS = 300


def test_fmi3_trajectories_keep_docking_safe(docking, fmu3_path):
    """Implicit ASIF on FMI 3.0 trajectories (plant and propagator are FMI 3.0 instances)."""
    seen = []

    def hook(prop):
        seen.append(prop.fmi_version)
        return prop

    res = run_local(docking, "implicit_asif", fmu=fmu3_path, steps=FMI3_STEPS, propagator_hook=hook)
    s = res.summary()
    _check_safe(s, FMI3_STEPS)
    assert seen == ["3.0"]
    assert s["trajectory"] == {"external": FMI3_STEPS}
    assert s["propagator_mode"] == "rewind"
    assert s["interventions"] > FMI3_STEPS // 2  # the aggressive primary really needed the filter
    mm = s["model_mismatch"]
    assert mm["one_step"]["position_m"]["max"] < 1e-9  # the FMI 3.0 plant is the exact model too
    assert mm["backup_trajectory"]["max_position_m"]["max"] < 1e-8


def test_fmi3_rollout_failure_uses_the_model_for_that_call_then_retries(docking, fmu3_path):
    prop = cwh_propagator(fmu3_path.parent, fmi_version="3.0")
    assert prop.fmi_version == "3.0"
    _check_failure_falls_back_then_retries(docking, prop, "implicit_asif", "fmi3DoStep")


@pytest.mark.parametrize("kind", KINDS)
def test_rollout_engines_give_the_same_decisions(docking, fmu_path, kind):
    """The scenario's backup on the FMU: the XLA and the Python rollout engine agree bit for bit, decisions too."""
    props = {e: cwh_propagator(fmu_path.parent, rollout_engine=e) for e in ("xla", "python")}
    try:
        assert props["xla"].rollout_engine == "xla"
        filters = {e: docking.make_filter("deputy", kind, propagator=p) for e, p in props.items()}
        p = filters["xla"].params
        rng = np.random.default_rng(7)
        for _ in range(4):
            x = np.concatenate([rng.uniform(-800, 800, 3), rng.uniform(-0.8, 0.8, 3)])
            a = props["xla"].rollout(x, filters["xla"].backup, None, 60, 1.0, p)
            b = props["python"].rollout(x, filters["python"].backup, None, 60, 1.0, p)
            assert a.ok and b.ok
            np.testing.assert_array_equal(a.xs, b.xs)
            np.testing.assert_array_equal(a.us, b.us)
            u_des = rng.uniform(-1, 1, 3)
            ra, rb = filters["xla"].filter(x, u_des, 1.0), filters["python"].filter(x, u_des, 1.0)
            assert ra.trajectory == rb.trajectory == "external"
            np.testing.assert_array_equal(ra.u, rb.u)
            assert ra.intervening == rb.intervening and ra.status == rb.status
    finally:
        for prop in props.values():
            prop.close()
