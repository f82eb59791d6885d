"""FMUs the project does not ship, used as a new user would: no state_setters, no CWH names.

Built here, once per session: two C FMUs written to look like a vendor's
(``tests/thirdparty_fmus/``, compiled with gcc by ``build_fmu`` from the
model folder's path, as ``fmu/`` is): the Acme oscillator (FMI 2.0 and 3.0;
its states are outputs with ``initial="exact"``, one input, a FIXED internal
RK4 step of 0.01 s that a smaller communication step silently skips) and the
Acme StateSpace (FMI 3.0; ``A``, ``B``, ``x0``, ``u``, ``x`` Float64 arrays
sized by the structural parameters ``n``, ``m``); and a pythonfmu FMU (FMI
2.0, no ``<Derivatives>``, so its state must be named).

Each loads with no ``state_setters`` (the state and the inputs discovered
from the ``ModelStructure`` where it lists them), rolls out equal to an
independent integration of the same equations (scipy), and as plant and
propagator keeps an implicit ASIF safe against a desired command that
pushes into the wall. Every promise is also tried from the failure side.
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys
import textwrap
import warnings
import zipfile

import numpy as np
import pytest

pytest.importorskip("fmpy")
integrate = pytest.importorskip("scipy.integrate")
scipy_linalg = pytest.importorskip("scipy.linalg")

import jax.numpy as jnp  # noqa: E402

import rta_service as rta  # noqa: E402
from rta_service.fmu import (  # noqa: E402
    FMUError,
    FMUPlant,
    FMUPropagator,
    FMUStepSizeError,
    FMUStepSizeWarning,
    FMUVariableError,
    build_fmu,
)

SOURCES = pathlib.Path(__file__).resolve().parent / "thirdparty_fmus"
OSC = dict(mass=2.0, k=0.5, c=0.3)  # the oscillator's parameters in these tests (not its start values)
SS_A = np.array([[0.0, 1.0, 0.0], [0.0, -0.1, 1.0], [0.0, 0.0, -2.0]])  # pos, vel, actuator force (a lag)
SS_B = np.array([[0.0, 0.0], [0.0, 0.0], [2.0, 1.0]])  # two actuators


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    d = tmp_path_factory.mktemp("thirdparty")
    return {
        "osc2": build_fmu(d, model=str(SOURCES / "acme_oscillator"), fmi_version="2.0"),
        "osc3": build_fmu(d, model=str(SOURCES / "acme_oscillator"), fmi_version="3.0"),
        "ss3": build_fmu(d, model=str(SOURCES / "acme_statespace"), fmi_version="3.0"),
    }


PYTHONFMU_SOURCE = '''
from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Real


class Cart(Fmi2Slave):
    """m v' = F - d v, its own RK4 with a fixed internal step of 0.01 s."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.pos, self.vel, self.F, self.m, self.d = 0.0, 0.0, 0.0, 1.5, 0.2
        self.register_variable(Real("pos", causality=Fmi2Causality.output, variability=Fmi2Variability.continuous,
                                    initial=Fmi2Initial.exact))
        self.register_variable(Real("vel", causality=Fmi2Causality.output, variability=Fmi2Variability.continuous,
                                    initial=Fmi2Initial.exact))
        self.register_variable(Real("F", causality=Fmi2Causality.input))
        self.register_variable(Real("m", causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed))
        self.register_variable(Real("d", causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed))

    def _f(self, v):
        return (self.F - self.d * v) / self.m

    def do_step(self, current_time, step_size):
        k = max(1, round(step_size / 0.01))
        h = step_size / k
        for _ in range(k):
            v = self.vel
            a1 = self._f(v); a2 = self._f(v + 0.5 * h * a1); a3 = self._f(v + 0.5 * h * a2); a4 = self._f(v + h * a3)
            self.pos += h / 6.0 * (v + 2 * (v + 0.5 * h * a1) + 2 * (v + 0.5 * h * a2) + (v + h * a3))
            self.vel += h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
        return True
'''


@pytest.fixture(scope="session")
def cart_fmu(tmp_path_factory):
    pytest.importorskip("pythonfmu")
    d = tmp_path_factory.mktemp("pythonfmu")
    src = d / "Cart.py"
    src.write_text(textwrap.dedent(PYTHONFMU_SOURCE))
    proc = subprocess.run([sys.executable, "-m", "pythonfmu", "build", "-f", str(src), "-d", str(d)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return d / "Cart.fmu"


# ----------------------------------------------------- independent references
def osc_rhs(p):
    def f(t, x, u):
        return [x[1], (u - p["k"] * x[0] - p["c"] * x[1]) / p["mass"]]

    return f


def cart_rhs(t, x, u, m=1.5, d=0.2):
    return [x[1], (u - d * x[1]) / m]


def integrate_zoh(rhs, x0, us, dt):
    """scipy's RK45 at tight tolerances over each step with the step's command held."""
    xs = [np.asarray(x0, np.float64)]
    for u in us:
        sol = integrate.solve_ivp(rhs, (0.0, dt), xs[-1], args=(np.asarray(u).reshape(-1)[0] if np.size(u) == 1 else u,),
                                  rtol=1e-11, atol=1e-13, method="DOP853")
        xs.append(sol.y[:, -1])
    return np.array(xs)


def exact_zoh(A, B, dt):
    n, k = B.shape
    aug = np.zeros((n + k, n + k))
    aug[:n, :n], aug[:n, n:] = A, B
    E = scipy_linalg.expm(aug * dt)
    return E[:n, :n], E[:n, n:]


# ------------------------------------------------------------ discovery + exactness
@pytest.mark.parametrize("which", ["osc2", "osc3"])
def test_oscillator_loads_with_nothing_named_and_rolls_out_like_scipy(fmus, which):
    with FMUPropagator(fmus[which], parameters=OSC) as p:
        assert p.discovered == ("state", "inputs")
        assert (p.state_names, p.input_names, p.setter_names) == (["pos", "vel"], ["force"], ["pos", "vel"])
        assert (p.mode, p.state_setting) == ("rewind", "reinit")  # outputs with initial="exact": start values
        brake = rta.BackupController.stateless(lambda x, q: jnp.clip(-2.0 * x[1] - x[0], -1.0, 1.0), name="brake")
        x0 = np.array([0.7, -0.4])
        tr = p.rollout(x0, brake, (), 40, 0.1)
        assert tr.ok and tr.xs.shape == (41, 2)
        ref = integrate_zoh(osc_rhs(OSC), x0, tr.us[:, 0], 0.1)
        np.testing.assert_allclose(tr.xs, ref, rtol=0, atol=1e-8)  # RK4 at 0.01 s vs DOP853
        # the commands are the backup's, recomputed here
        np.testing.assert_allclose(tr.us[:, 0], np.clip(-2.0 * tr.xs[:-1, 1] - tr.xs[:-1, 0], -1, 1), atol=1e-15)
        # both engines, and the plain step, agree bit for bit
        with FMUPropagator(fmus[which], parameters=OSC, rollout_engine="python") as q:
            tq = q.rollout(x0, brake, (), 40, 0.1)
            np.testing.assert_array_equal(tq.xs, tr.xs)
            np.testing.assert_array_equal(q.step(x0, [0.3], 0.1), p.step(x0, [0.3], 0.1))
        # the names can still be given, and override discovery
        with FMUPropagator(fmus[which], state=["vel", "pos"], inputs=["force"], parameters=OSC) as r:
            assert r.discovered == () and r.state_names == ["vel", "pos"]
            np.testing.assert_array_equal(r.step(x0[::-1], [0.3], 0.1), p.step(x0, [0.3], 0.1)[::-1])


def test_statespace_arrays_and_structural_sizes(fmus):
    params = {"n": 3, "m": 2, "A": SS_A, "B": SS_B}  # 3 states and 2 inputs, not the FMU's 2 and 1
    with FMUPropagator(fmus["ss3"], parameters=params) as p:
        assert (p.n, p.m) == (3, 2)
        assert p.state_names == ["x[1]", "x[2]", "x[3]"] and p.input_names == ["u[1]", "u[2]"]
        assert p.setter_names == ["x0"] and p.mode == "reinit"
        np.testing.assert_array_equal(p.get(["A"]), SS_A.ravel())  # row-major, as written
        np.testing.assert_array_equal(p.get(["B"]), SS_B.ravel())
        x1 = p.step([0.5, 0.8, -0.3], [0.2, -0.1], 0.2)  # reinit mode: the instance is left after the step
        np.testing.assert_allclose(p.get(["der(x)"]), SS_A @ x1 + SS_B @ [0.2, -0.1], atol=1e-12)  # never configured
        with pytest.raises(FMUVariableError, match="'n' has type UInt64"):
            p.get(["n"])
        K = jnp.asarray([[0.0, 1.0, 0.5], [0.0, 0.5, 0.2]])
        back = rta.BackupController.stateless(lambda x, q: jnp.clip(-K @ x, -1.0, 1.0), name="lag-brake")
        x0 = np.array([0.5, 0.8, -0.3])
        tr = p.rollout(x0, back, (), 30, 0.2)
        assert tr.ok and tr.xs.shape == (31, 3) and tr.us.shape == (30, 2)
        Ad, Bd = exact_zoh(SS_A, SS_B, 0.2)
        ref = [x0]
        for u in tr.us:
            ref.append(Ad @ ref[-1] + Bd @ u)
        np.testing.assert_allclose(tr.xs, np.array(ref), rtol=0, atol=1e-9)
        with FMUPropagator(fmus["ss3"], parameters=params, rollout_engine="python") as q:
            np.testing.assert_array_equal(q.rollout(x0, back, (), 30, 0.2).xs, tr.xs)
        # a flat (row-major) A is the same parameter
        with FMUPropagator(fmus["ss3"], parameters={**params, "A": SS_A.ravel().tolist()}) as q:
            np.testing.assert_array_equal(q.step(x0, [0.2, -0.1], 0.2), p.step(x0, [0.2, -0.1], 0.2))
    with FMUPlant(fmus["ss3"], outputs=["x", "time"], x0=[0.25, -0.5]) as d:  # the structural start values
        assert (d.n, d.m, d.state_names, d.input_names) == (2, 1, ["x[1]", "x[2]"], ["u[1]"])
        assert d.read_outputs() == {"x[1]": 0.25, "x[2]": -0.5, "time": 0.0}


def test_pythonfmu_states_named_setters_and_inputs_found(cart_fmu):
    with pytest.raises(FMUVariableError) as ei:
        FMUPropagator(cart_fmu)  # pythonfmu writes no <Derivatives>: the state cannot be discovered
    msg = str(ei.value)
    assert "cannot discover the state vector" in msg and "<Derivatives>" in msg
    assert "state=[...]" in msg and "--fmu-state" in msg and "outputs are: pos, vel" in msg
    with FMUPropagator(cart_fmu, state=["pos", "vel"]) as p:
        assert p.discovered == ("inputs",) and p.input_names == ["F"] and p.setter_names == ["pos", "vel"]
        assert p.mode == "reinit"  # pythonfmu FMUs cannot get/set their state by default
        push = rta.BackupController.stateless(lambda x, q: jnp.clip(1.0 - 2.0 * x[1], -1.0, 1.0), name="push")
        x0 = np.array([0.25, -0.5])
        tr = p.rollout(x0, push, (), 25, 0.1)
        assert tr.ok
        np.testing.assert_allclose(tr.xs, integrate_zoh(cart_rhs, x0, tr.us[:, 0], 0.1), rtol=0, atol=1e-8)


# --------------------------------------------- closed loop: plant + propagator
MARGIN = 0.01


def _osc_case(path):
    p = OSC
    sys_ = rta.LinearSystem(np.array([[0.0, 1.0], [-p["k"] / p["mass"], -p["c"] / p["mass"]]]),
                            np.array([[0.0], [1.0 / p["mass"]]]), u_min=-1.0, u_max=1.0)
    return dict(path=path, kw=dict(parameters=OSC), system=sys_, x0=np.zeros(2), u_des=np.array([1.0]),
                wall=lambda x, q: 0.8 - x[0], brake=lambda x, q: jnp.clip(-3.0 * x[1:2], -1.0, 1.0), dt=0.1)


def _ss_case(path):
    sys_ = rta.LinearSystem(SS_A, SS_B, u_min=-1.0, u_max=1.0)
    K = jnp.asarray([[0.0, 2.0, 1.0], [0.0, 1.0, 0.5]])
    return dict(path=path, kw=dict(parameters={"n": 3, "m": 2, "A": SS_A, "B": SS_B}), system=sys_, x0=np.zeros(3),
                u_des=np.array([1.0, 1.0]), wall=lambda x, q: 1.0 - x[0], brake=lambda x, q: jnp.clip(-K @ x, -1.0, 1.0),
                dt=0.1)


def _cart_case(path):
    sys_ = rta.LinearSystem(np.array([[0.0, 1.0], [0.0, -0.2 / 1.5]]), np.array([[0.0], [1.0 / 1.5]]),
                            u_min=-1.0, u_max=1.0)
    return dict(path=path, kw=dict(state=["pos", "vel"]), system=sys_, x0=np.zeros(2), u_des=np.array([1.0]),
                wall=lambda x, q: 0.6 - x[0], brake=lambda x, q: jnp.clip(-3.0 * x[1:2], -1.0, 1.0), dt=0.1)


@pytest.mark.parametrize("which", ["osc2", "osc3", "ss3", "cart"])
def test_implicit_asif_stays_safe_on_a_third_party_plant_against_an_adversarial_command(fmus, cart_fmu, which):
    case = {"osc2": _osc_case, "osc3": _osc_case, "ss3": _ss_case, "cart": _cart_case}[which](
        cart_fmu if which == "cart" else fmus[which])
    system, steps, dt = case["system"], 60, case["dt"]
    backup = rta.BackupController.stateless(case["brake"], name="brake")
    with FMUPropagator(case["path"], instance_name="propagator", u_min=system.control_lower,
                       u_max=system.control_upper, **case["kw"]) as prop, \
            FMUPlant(case["path"], instance_name="plant", x0=case["x0"], **case["kw"]) as plant:
        wall = case["wall"]
        # the filter keeps MARGIN from the wall: room for the zero-order hold between samples
        f = rta.ImplicitASIF(system, [rta.Constraint("wall", lambda x, q: wall(x, q) - MARGIN, alpha=5.0)], backup,
                             backup_window=30, propagator=prop)
        x, phis, sources, intervened = plant.x, [], set(), 0
        for _ in range(steps):
            r = f.filter(x, case["u_des"], dt)
            assert np.all(r.u >= system.control_lower - 1e-12) and np.all(r.u <= system.control_upper + 1e-12)
            sources.add(r.trajectory)
            intervened += bool(r.intervening)
            x = plant.advance(r.u, dt)
            phis.append(float(case["wall"](x, None)))
        assert sources == {"external"}  # every backup trajectory came from the FMU
        assert intervened > steps // 4  # the desired command was overruled, not merely harmless
        assert min(phis) >= 0.0, min(phis)  # the wall itself is never crossed
        assert min(phis) < 0.1 * float(wall(case["x0"], None))  # it was let close to the wall, not stopped early
    # without the filter the same command crosses the wall
    with FMUPlant(case["path"], x0=case["x0"], **case["kw"]) as free:
        for _ in range(steps):
            x = free.advance(case["u_des"], dt)
        assert float(case["wall"](x, None)) < 0


# ------------------------------------------------------------ the failure side
@pytest.mark.parametrize("which", ["osc2", "osc3"])
def test_a_wrong_mapping_names_the_variable_and_what_exists(fmus, which):
    with pytest.raises(FMUVariableError) as ei:
        FMUPropagator(fmus[which], state=["pos", "velocity"])
    assert "'velocity' (wanted as state)" in str(ei.value) and "output: pos, vel" in str(ei.value)
    with pytest.raises(FMUVariableError, match="input 'pos' has causality=output"):
        FMUPropagator(fmus[which], inputs=["pos"])
    with pytest.raises(FMUVariableError, match="no variable named 'damping' \\(wanted as parameter\\)"):
        FMUPropagator(fmus[which], parameters={"damping": 1.0})
    with pytest.raises(FMUVariableError, match="state_setters names 1 variable\\(s\\) for 2 state variable\\(s\\)") as ei:
        FMUPropagator(fmus[which], state_setters=["pos"])
    assert isinstance(ei.value, FMUError)


def test_array_and_structural_parameters_are_checked_by_name(fmus):
    with pytest.raises(FMUVariableError, match="parameter 'A' has shape \\(3, 3\\) \\(9 value\\(s\\)\\); got shape \\(2, 2\\)"):
        FMUPropagator(fmus["ss3"], parameters={"n": 3, "A": np.eye(2)})
    with pytest.raises(FMUVariableError, match="structural parameter 'n' \\(UInt64\\) = 2.5 is not a valid value"):
        FMUPropagator(fmus["ss3"], parameters={"n": 2.5})
    with pytest.raises(FMUError, match="n and m must be between 1 and 8"):  # the FMU's own refusal, in Configuration Mode
        FMUPropagator(fmus["ss3"], parameters={"n": 9})
    with pytest.raises(FMUVariableError, match="no variable named 'u\\[1\\]' \\(wanted as input\\)"):
        FMUPropagator(fmus["ss3"], inputs=["u[1]"])  # arrays are named whole


def test_a_step_below_the_fixed_internal_step_is_refused(fmus):
    x0 = np.array([0.5, 0.0])
    with FMUPropagator(fmus["osc3"], parameters=OSC) as p:  # FMI 3: fixedInternalStepSize="0.01"
        with pytest.raises(FMUStepSizeError, match="0.005 s is smaller than the FMU's fixed internal step 0.01 s "
                                                   "\\(fixedInternalStepSize\\)"):
            p.step(x0, [1.0], 0.005)
        brake = rta.BackupController.stateless(lambda x, q: jnp.zeros(1), name="zero")
        with pytest.raises(FMUStepSizeError, match="0.025 s is not a whole multiple"):
            p.rollout(x0, brake, (), 5, 0.025)
        with pytest.raises(FMUStepSizeError):
            p.advance([1.0], 0.005)
        assert p.step(x0, [1.0], 0.02).tolist() != x0.tolist()  # a multiple is fine
        with FMUPlant(fmus["osc3"], parameters=OSC, x0=x0, step_size=0.004) as q:
            with pytest.raises(FMUStepSizeError):  # a substep (step_size=) is a doStep too
                q.advance([1.0], 0.02)
    # in a filter the refusal is a failed FMU trajectory: the decision falls back to the JAX model
    case = _osc_case(fmus["osc3"])
    with FMUPropagator(fmus["osc3"], parameters=OSC) as prop:
        f = rta.ImplicitASIF(case["system"], [rta.Constraint("wall", case["wall"])],
                             rta.BackupController.stateless(case["brake"], name="brake"), backup_window=10,
                             propagator=prop)
        r = f.filter(x0, [1.0], 0.005)
        assert r.trajectory == "model_fallback" and isinstance(f.last_propagator_error, FMUStepSizeError)
        assert f.filter(x0, [1.0], 0.1).trajectory == "external"
    # what the refusal prevents: the FMU says OK and does not move
    with FMUPropagator(fmus["osc3"], parameters=OSC, step_check="off") as off:
        np.testing.assert_array_equal(off.step(x0, [1.0], 0.005), x0)
    with FMUPropagator(fmus["osc3"], parameters=OSC, step_check="warn") as w:
        with pytest.warns(FMUStepSizeWarning, match="fixed internal step"):
            w.step(x0, [1.0], 0.005)


def test_fmi2_default_experiment_step_warns_and_internal_step_refuses(fmus):
    x0 = np.array([0.5, 0.0])
    with FMUPropagator(fmus["osc2"], parameters=OSC) as p:  # FMI 2 says its step only in DefaultExperiment
        with pytest.warns(FMUStepSizeWarning, match="smaller than the FMU's DefaultExperiment stepSize 0.01 s.*"
                                                    "internal_step=0.01"):
            np.testing.assert_array_equal(p.step(x0, [1.0], 0.005), x0)  # ... and indeed did not advance
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            p.step(x0, [1.0], 0.1)  # a multiple: no warning
    with FMUPropagator(fmus["osc2"], parameters=OSC, internal_step=0.01) as q:
        with pytest.raises(FMUStepSizeError, match="\\(internal_step=\\)"):
            q.step(x0, [1.0], 0.005)
    with FMUPropagator(fmus["osc2"], parameters=OSC, internal_step=None) as r, warnings.catch_warnings():
        warnings.simplefilter("error")
        r.step(x0, [1.0], 0.005)  # the user says: no fixed step


def test_an_fmu_that_cannot_vary_its_step_gets_one_step_size(fmus, tmp_path):
    fixed = tmp_path / "fixed.fmu"
    with zipfile.ZipFile(fmus["osc2"]) as zin, zipfile.ZipFile(fixed, "w") as zout:
        for item in zin.namelist():
            data = zin.read(item)
            if item == "modelDescription.xml":
                data = data.replace(b'canHandleVariableCommunicationStepSize="true"',
                                    b'canHandleVariableCommunicationStepSize="false"')
            zout.writestr(item, data)
    with FMUPlant(fixed, parameters=OSC, internal_step=None) as p:
        p.advance([0.0], 0.1)
        p.advance([0.0], 0.1)
        with pytest.raises(FMUStepSizeError, match="cannot vary its communication step.*0.2 s after 0.1 s"):
            p.advance([0.0], 0.2)


def test_an_error_shows_its_own_log_lines_not_an_earlier_failures(fmus):
    with FMUPropagator(fmus["osc2"], parameters=OSC, param_map={"mass": "mass"}) as p:
        zero = rta.BackupController.stateless(lambda x, q: jnp.zeros(1), name="zero")
        first = p.rollout([0.1, 0.0], zero, (), 3, 0.1, {"mass": -1.0})
        assert not first.ok and "mass must be positive, got -1" in p.last_error
        second = p.rollout([0.1, 0.0], zero, (), 3, 0.1, {"mass": -2.0})
        assert not second.ok and "mass must be positive, got -2" in p.last_error
        assert "got -1" not in p.last_error
        assert p.rollout([0.1, 0.0], zero, (), 3, 0.1, {"mass": 2.0}).ok and p.last_error is None


# ----------------------------------------------------------------- cosim
def cli(capsys, *args):
    """``rta-service ARGS`` in this process: (exit status, stdout, stderr)."""
    from rta_service.cli import main

    try:
        rc = main(list(args))
    except SystemExit as exc:  # argparse: --help, usage errors
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


CWH_N = 0.001027


def cwh_matrices(m=12.0, n=CWH_N):
    A = np.zeros((6, 6))
    A[0:3, 3:6] = np.eye(3)
    A[3, 0], A[3, 4], A[4, 3], A[5, 2] = 3 * n * n, 2 * n, -2 * n, -n * n
    B = np.zeros((6, 3))
    B[3:6] = np.eye(3) / m
    return A, B


def test_cosim_runs_a_third_party_fmu_mapped_by_a_toml_table(fmus, tmp_path, capsys):
    """docking-3d with the Acme StateSpace FMU as the CWH plant: sizes and matrices from the mapping."""
    A, B = cwh_matrices()
    table = tmp_path / "acme.toml"
    table.write_text("[fmu]\n# state and inputs: discovered (x[1..6], u[1..3])\n[fmu.parameters]\nn = 6\nm = 3\n"
                     f"A = {json.dumps(A.ravel().tolist())}\nB = {json.dumps(B.ravel().tolist())}\n")
    out = tmp_path / "out"
    rc, so, se = cli(capsys, "cosim", "--local", "--filter-kind", "implicit_asif", "--fmu", str(fmus["ss3"]),
                     "--fmu-map", str(table), "--steps", "20", "--out", str(out), "--no-progress")
    assert rc == 0, so + se
    s = json.loads((out / "summary.json").read_text())
    assert s["violations"] == 0 and s["trajectory"] == {"external": 20}
    assert s["fmu_mapping"]["source"] == "user" and s["fmu_mapping"]["state"] == [f"x[{i}]" for i in range(1, 7)]
    assert s["fmu_mapping"]["inputs"] == ["u[1]", "u[2]", "u[3]"]
    # the FMU's RK4 at 0.01 s against the scenario's exact model: far below a millimetre per step
    assert s["model_mismatch"]["one_step"]["position_m"]["max"] < 1e-6


def test_cosim_configuration_errors_come_before_any_progress_bar(fmus, tmp_path, capsys):
    out = str(tmp_path / "o")
    for where in (["--local", "--filter-kind", "implicit_asif"], ["--port", "9"]):  # local, and over a service
        rc, _, err = cli(capsys, "cosim", *where, "--fmu", str(fmus["osc2"]), "--steps", "30", "--out", out)
        assert rc == 2, err
        assert "has 6 states in scenario 'docking-3d', the FMU state has 2 (pos, vel)" in err and "--fmu-state" in err
        assert "step/s" not in err and "%|" not in err and "started (pid" not in err  # no progress bar, no service
    rc, _, err = cli(capsys, "cosim", "--local", "--fmu", str(fmus["osc2"]), "--fmu-state", "pos,vel", "--mass", "13",
                     "--out", out)
    assert rc == 2 and "--mass sets the bundled CWH FMU's parameter m" in err
    rc, _, err = cli(capsys, "cosim", "--local", "--fmu", str(fmus["osc2"]), "--fmu-param", "mass", "--out", out)
    assert rc == 2 and "--fmu-param: expected NAME=VALUE, got 'mass'" in err
    bad = tmp_path / "bad.toml"
    bad.write_text("[fmu]\nstates = ['pos']\n")
    rc, _, err = cli(capsys, "cosim", "--local", "--fmu", str(fmus["osc2"]), "--fmu-map", str(bad), "--out", out)
    assert rc == 2 and "unknown key(s) states in [fmu]" in err
    rc, so, _ = cli(capsys, "cosim", "--help")
    assert rc == 0 and "--fmu-map" in so and "--fmu-state" in so and "--fmu-param" in so


def test_fmu_build_of_a_folder_that_is_not_a_model_says_the_layout(tmp_path, capsys):
    from rta_service.cli import main

    (tmp_path / "notes.txt").write_text("not a model")
    assert main(["fmu", "build", "--model", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path} is not an FMU model folder: no modelDescription.xml (it holds: notes.txt)" in err
    assert "C sources" in err and "modelDescription3.xml" in err
    osc = SOURCES / "acme_statespace"  # FMI 3 only
    assert main(["fmu", "build", "--model", str(osc), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "has no FMI 2.0 build" in err and "--fmi-version 3.0" in err and "fmi_version=" not in err


# ------------------------------------------- discovery on model descriptions alone
def _resolve_xml(tmp_path, text, **config):
    from rta_service.fmu import model as fm

    path = tmp_path / "modelDescription.xml"
    path.write_text(text)
    md = fm.read_description(path)
    return fm.resolve(md, fm.binding_for(md, path), "vendor.fmu", **config)


FMI2_HEAD = """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="v" guid="{00000000-0000-4000-8000-00000000000b}">
  <CoSimulation modelIdentifier="v" canGetAndSetFMUstate="true"/>
  <ModelVariables>
    <ScalarVariable name="h" valueReference="1" causality="output" variability="continuous" initial="exact"><Real start="1"/></ScalarVariable>
    <ScalarVariable name="der(h)" valueReference="2" causality="local" variability="continuous"><Real {DER}/></ScalarVariable>
    <ScalarVariable name="q_in" valueReference="3" causality="input" variability="continuous"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="q_in_alias" valueReference="3" causality="input" variability="continuous"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="valve" valueReference="4" causality="input" variability="discrete"><Boolean start="false"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs><Unknown index="1"/></Outputs>
    {DERIVATIVES}
  </ModelStructure>
</fmiModelDescription>
"""


def test_discovery_reads_the_derivatives_and_skips_aliases_and_other_types(tmp_path):
    ok = FMI2_HEAD.replace("{DER}", 'derivative="1"').replace("{DERIVATIVES}", '<Derivatives><Unknown index="2"/></Derivatives>')
    m = _resolve_xml(tmp_path, ok)
    assert (m.state_names, m.input_names, m.setter_names, m.discovered) == (["h"], ["q_in"], ["h"], ("state", "inputs"))
    none = FMI2_HEAD.replace("{DER}", 'derivative="1"').replace("{DERIVATIVES}", "")
    with pytest.raises(FMUVariableError, match="lists no continuous-state derivatives \\(<Derivatives>\\).*outputs are: h"):
        _resolve_xml(tmp_path, none)
    assert _resolve_xml(tmp_path, none, state=["h"]).state_names == ["h"]  # named: fine
    unnamed = FMI2_HEAD.replace("{DER}", "").replace("{DERIVATIVES}", '<Derivatives><Unknown index="2"/></Derivatives>')
    with pytest.raises(FMUVariableError, match="the derivative 'der\\(h\\)' listed in the ModelStructure has no derivative="):
        _resolve_xml(tmp_path, unnamed)
    no_inputs = ok.replace('causality="input" variability="continuous"><Real start="0"/>',
                           'causality="local" variability="continuous"><Real/>')
    with pytest.raises(FMUVariableError, match="cannot discover the inputs: the FMU has no Real input variable "
                                               "\\(inputs of other types: valve\\).*inputs=\\[...\\]"):
        _resolve_xml(tmp_path, no_inputs)
