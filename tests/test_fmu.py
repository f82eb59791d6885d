"""FMU plant: build, validation, exactness, rewind, serialisation, generic FMUs, errors.

The CWH tests run on both builds of the plant (``cwh_any_path`` / ``cwh`` are
parametrised over FMI 2.0 and FMI 3.0); the FMI 3.0 section at the end holds
what is specific to it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import zipfile

import numpy as np
import pytest

scipy_linalg = pytest.importorskip("scipy.linalg")
pytest.importorskip("fmpy")

import jax.numpy as jnp  # noqa: E402

from rta_service.backup import BackupController  # noqa: E402
from rta_service.fmu import (  # noqa: E402
    CWH_INPUTS,
    CWH_STATE,
    FMUCallError,
    FMUError,
    FMUFormatError,
    FMUKindError,
    FMUNotFoundError,
    FMUPlant,
    FMUPlatformError,
    FMUPropagator,
    FMUVariableError,
    build_fmu,
)
from rta_service.propagators import Propagator  # noqa: E402

M, N = 12.0, 0.001027
X0 = np.array([-726.02371369, 468.57059501, -276.955184, 0.3, -0.2, 0.1])


def cwh_ab(m=M, n=N):
    A = np.zeros((6, 6))
    A[0:3, 3:6] = np.eye(3)
    A[3, 0] = 3 * n * n
    A[3, 4] = 2 * n
    A[4, 3] = -2 * n
    A[5, 2] = -n * n
    B = np.zeros((6, 3))
    B[3:6, :] = np.eye(3) / m
    return A, B


def exact_zoh(A, B, dt):
    n, k = B.shape
    aug = np.zeros((n + k, n + k))
    aug[:n, :n] = A
    aug[:n, n:] = B
    E = scipy_linalg.expm(aug * dt)
    return E[:n, :n], E[:n, n:]


def lqr_gain(m=M, n=N):
    A, B = cwh_ab(m, n)
    R = 1000.0 * np.eye(3)
    P = scipy_linalg.solve_continuous_are(A, B, np.eye(6), R)
    return np.linalg.solve(R, B.T @ P)


K = lqr_gain()
K_J = jnp.asarray(K)
LQR = BackupController.stateless(lambda x, p: jnp.clip(-K_J @ x, -1.0, 1.0), name="stop-lqr")


def rel_err(a, b):
    return float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))))


@pytest.fixture(scope="session")
def fmu_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("fmus")
    build_fmu(d, model="cwh")
    build_fmu(d, model="cwh", fmi_version="3.0")
    build_fmu(d, model="msd")
    return d


@pytest.fixture(scope="session")
def cwh_path(fmu_dir):
    return fmu_dir / "cwh.fmu"


@pytest.fixture(scope="session")
def cwh3_path(fmu_dir):
    return fmu_dir / "cwh-fmi3.fmu"


@pytest.fixture(scope="session", params=["2.0", "3.0"], ids=["fmi2", "fmi3"])
def cwh_any_path(request, fmu_dir):
    """The CWH FMU, once as the FMI 2.0 build and once as the FMI 3.0 build."""
    return fmu_dir / ("cwh.fmu" if request.param == "2.0" else "cwh-fmi3.fmu")


@pytest.fixture(scope="session")
def msd_path(fmu_dir):
    return fmu_dir / "msd.fmu"


@pytest.fixture
def cwh(cwh_any_path):
    with FMUPropagator(cwh_any_path, state=CWH_STATE, inputs=CWH_INPUTS, parameters={"m": M, "n": N}, x0=X0) as p:
        yield p


def fmi_name(prop, function: str) -> str:
    """``"DoStep"`` -> ``"fmi2DoStep"`` / ``"fmi3DoStep"`` for this propagator's FMI version."""
    return f"fmi{prop.fmi_version[0]}{function}"


# ------------------------------------------------------------------- build
def test_build_validates_and_caches(fmu_dir, cwh_path, msd_path):
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(cwh_path)) == []
    assert validate_fmu(str(msd_path)) == []
    names = zipfile.ZipFile(cwh_path).namelist()
    assert "modelDescription.xml" in names and "sources/cwh.c" in names
    assert any(n.startswith("binaries/") and n.endswith("cwh.so") for n in names)
    mtime = cwh_path.stat().st_mtime_ns
    assert build_fmu(fmu_dir, model="cwh") == cwh_path
    assert cwh_path.stat().st_mtime_ns == mtime  # cached


def test_cli_build(tmp_path, capsys):
    from rta_service.cli import main

    assert main(["fmu", "build", "--out", str(tmp_path)]) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "cwh.fmu")


# -------------------------------------------------------------- exactness
def test_single_steps_match_exact_discretisation(cwh):
    assert isinstance(cwh, Propagator) and cwh.is_jax is False
    assert cwh.mode == "rewind" and cwh.state_setting == "live"
    Ad, Bd = exact_zoh(*cwh_ab(), 1.0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = rng.uniform(-1000, 1000, 6) * np.r_[1, 1, 1, 1e-3, 1e-3, 1e-3]
        u = rng.uniform(-1, 1, 3)
        assert rel_err(cwh.step(x, u, 1.0, None), Ad @ x + Bd @ u) <= 1e-9
    # another step size uses a fresh discretisation
    Ad7, Bd7 = exact_zoh(*cwh_ab(), 7.5)
    assert rel_err(cwh.step(X0, [0.2, -0.1, 0.5], 7.5, None), Ad7 @ X0 + Bd7 @ [0.2, -0.1, 0.5]) <= 1e-9


def test_rollout_matches_exact_closed_loop(cwh):
    Ad, Bd = exact_zoh(*cwh_ab(), 1.0)
    tr = cwh.rollout(X0, LQR, LQR.initial_state(), 100, 1.0, None)
    assert tr.ok is True
    assert tr.xs.shape == (101, 6) and tr.us.shape == (100, 3)
    assert np.array_equal(tr.xs[0], X0)
    x = X0.copy()
    ref = [x]
    for k in range(100):
        u = np.clip(-K @ x, -1, 1)
        assert np.allclose(tr.us[k], u, rtol=1e-9, atol=1e-12)
        x = Ad @ x + Bd @ u
        ref.append(x)
    assert rel_err(tr.xs, np.array(ref)) <= 1e-9
    # the dynamics alone, with the applied controls
    xr = X0.copy()
    for k in range(100):
        xr = Ad @ xr + Bd @ tr.us[k]
    assert rel_err(tr.xs[-1], xr) <= 1e-9


def test_stateful_backup_states_are_stacked(cwh):
    counter = BackupController(lambda x, c, p: (jnp.zeros(3), c + 1), init=jnp.asarray(0), name="count")
    tr = cwh.rollout(X0, counter, counter.initial_state(), 10, 1.0, None)
    assert tr.ok
    assert np.array_equal(np.asarray(tr.cs), np.arange(11))


def test_substeps(cwh_any_path):
    Ad, Bd = exact_zoh(*cwh_ab(), 1.0)
    with FMUPropagator(cwh_any_path, state=CWH_STATE, inputs=CWH_INPUTS, step_size=0.1) as p:
        assert rel_err(p.step(X0, [1, 0, 0], 1.0), Ad @ X0 + Bd @ [1, 0, 0]) <= 1e-9


# --------------------------------------------------------------- rewinding
def _all_reals(p):
    names = [v.name for v in p.model_description.modelVariables if v.type in ("Real", "Float64")]
    return p.get(names)


@pytest.mark.parametrize("engine", ["xla", "python"])
def test_rollout_leaves_fmu_untouched_bit_exact(cwh_any_path, engine):
    kw = dict(state=CWH_STATE, inputs=CWH_INPUTS, parameters={"m": M}, x0=X0, rollout_engine=engine)
    with FMUPlant(cwh_any_path, **kw) as a, FMUPlant(cwh_any_path, **kw) as b:
        for k in range(3):
            a.advance([0.1 * k, -0.2, 0.3], 1.0)
            b.advance([0.1 * k, -0.2, 0.3], 1.0)
        before = _all_reals(a)
        t_before = a.time
        tr = a.rollout(X0 * 0.5, LQR, (), 100, 1.0, {"ignored": 1.0})
        assert tr.ok
        a.step(X0 * 0.25, [1, 1, 1], 3.0)
        after = _all_reals(a)
        assert np.array_equal(before, after)  # every variable, bit for bit
        assert a.time == t_before
        assert np.array_equal(a.advance([0.5, 0.5, -0.5], 1.0), b.advance([0.5, 0.5, -0.5], 1.0))
        assert np.array_equal(_all_reals(a), _all_reals(b))


def test_snapshot_serialise_restore(cwh_any_path):
    kw = dict(state=CWH_STATE, inputs=CWH_INPUTS, x0=X0)
    with FMUPlant(cwh_any_path, **kw) as a, FMUPlant(cwh_any_path, **kw) as b:
        a.advance([0.3, 0.0, 0.0], 1.0)
        snap = a.snapshot()
        assert isinstance(snap.data, bytes) and len(snap.data) > 0
        ref = [a.advance([0.0, 0.1, 0.0], 1.0) for _ in range(5)]
        a.restore(snap)
        assert np.array_equal(a.x, snap.x) and a.time == snap.time
        again = [a.advance([0.0, 0.1, 0.0], 1.0) for _ in range(5)]
        assert np.array_equal(np.array(ref), np.array(again))
        b.restore(snap)  # into another instance
        other = [b.advance([0.0, 0.1, 0.0], 1.0) for _ in range(5)]
        assert np.array_equal(np.array(ref), np.array(other))
        from rta_service.fmu import FMUSnapshot

        with pytest.raises(FMUCallError):
            a.restore(FMUSnapshot(time=0.0, x=X0, data=b"\x00" * 7))
        # the failed restore leaves the instance usable
        assert np.all(np.isfinite(a.advance([0, 0, 0], 1.0)))


def test_plant_reset_and_close(cwh_any_path):
    p = FMUPlant(cwh_any_path, state=CWH_STATE, inputs=CWH_INPUTS, x0=X0)
    p.advance([1, 1, 1], 10.0)
    assert not np.array_equal(p.x, X0)
    assert np.array_equal(p.reset(), X0) and p.time == 0.0
    assert np.array_equal(p.reset(X0 * 2), X0 * 2)
    p.close()
    p.close()  # idempotent
    with pytest.raises(FMUError):
        p.advance([0, 0, 0], 1.0)


# ------------------------------------------------------------- parameters
def test_mass_override(cwh_any_path):
    Ad12, Bd12 = exact_zoh(*cwh_ab(m=12.0), 1.0)
    Ad13, Bd13 = exact_zoh(*cwh_ab(m=13.2), 1.0)
    u = np.array([1.0, -0.5, 0.25])
    with FMUPropagator(cwh_any_path, state=CWH_STATE, inputs=CWH_INPUTS, parameters={"m": 13.2}, param_map={"mass": "m"}) as p:
        x13 = p.step(X0, u, 1.0, None)
        assert rel_err(x13, Ad13 @ X0 + Bd13 @ u) <= 1e-9
        assert not np.allclose(x13, Ad12 @ X0 + Bd12 @ u, rtol=0, atol=1e-6)
        # a per-call override through p (undone by the rewind)
        x12 = p.step(X0, u, 1.0, {"mass": 12.0})
        assert rel_err(x12, Ad12 @ X0 + Bd12 @ u) <= 1e-9
        assert p.get(["m"])[0] == 13.2
        tr = p.rollout(X0, LQR, (), 20, 1.0, None)
        xr = X0.copy()
        for k in range(20):
            xr = Ad13 @ xr + Bd13 @ tr.us[k]
        assert rel_err(tr.xs[-1], xr) <= 1e-9


# ---------------------------------------------------------------- failures
NAN_AFTER_4 = BackupController(
    lambda x, c, p: (jnp.where(c >= 4, jnp.nan, 0.0) * jnp.ones(3), c + 1), init=jnp.asarray(0), name="nan-after-4"
)


@pytest.mark.parametrize("engine", ["xla", "python"])
def test_failure_during_rollout_returns_not_ok(cwh_any_path, engine):
    kw = dict(state=CWH_STATE, inputs=CWH_INPUTS, parameters={"m": M, "n": N}, x0=X0, rollout_engine=engine)
    with FMUPropagator(cwh_any_path, **kw) as cwh:
        assert cwh.rollout_engine == engine
        _check_failure_during_rollout(cwh)


def _check_failure_during_rollout(cwh):
    bad = NAN_AFTER_4
    live = cwh.x
    tr = cwh.rollout(X0, bad, bad.initial_state(), 10, 1.0, None)
    assert tr.ok is False and fmi_name(cwh, "DoStep") in cwh.last_error
    assert np.all(np.isfinite(tr.xs[:5])) and np.all(np.isnan(tr.xs[5:]))
    assert tr.xs.shape == (11, 6) and np.asarray(tr.cs).shape == (11,)
    assert np.array_equal(cwh.x, live) and np.array_equal(cwh.get(CWH_STATE), live)
    again = cwh.rollout(X0, LQR, (), 10, 1.0, None)  # the next call retries
    assert again.ok and np.all(np.isfinite(again.xs))
    assert np.isnan(cwh.step(X0, [np.nan, 0, 0], 1.0)).all() and cwh.last_ok is False


def _nan_in(i: int) -> BackupController:
    """A backup whose 3rd command has NaN in component ``i`` only: the CWH FMU logs "non-finite input F[i]"."""
    mask = jnp.zeros(3).at[i].set(1.0)
    return BackupController(lambda x, c, p: (jnp.where((c >= 2) & (mask > 0), jnp.nan, 0.0), c + 1),
                            init=jnp.asarray(0), name=f"nan-in-{i}")


@pytest.mark.parametrize("engine", ["xla", "python"])
def test_each_instance_gets_its_own_fmu_log(cwh_any_path, tmp_path, engine):
    """Three live instances: what one FMU instance logs lands in its own log / last_error, never in another's.

    (fmpy's FMI 2 logger proxy is process-wide: before the ``componentEnvironment``
    routing every message went to the last-created instance.)
    """
    kw = dict(state=CWH_STATE, inputs=CWH_INPUTS, parameters={"m": M, "n": N}, x0=X0, rollout_engine=engine)
    with FMUPropagator(cwh_any_path, **kw) as a, FMUPropagator(cwh_any_path, **kw) as b, FMUPropagator(cwh_any_path, **kw) as c:
        props = [a, b, c]
        assert not any(p._log for p in props)
        do_step = fmi_name(a, "DoStep")

        def messages(p):
            return [m for _, m in p._log]

        for i in (0, 2, 1):  # the first, the last-created, then the middle instance
            p = props[i]
            tr = p.rollout(X0, _nan_in(i), None, 10, 1.0)
            assert tr.ok is False and p.last_ok is False
            assert p.last_error.startswith(f"{do_step} returned status 2 (Discard): ")
            assert f"non-finite input F[{i}]" in p.last_error
            assert messages(p) and all(f"F[{i}]" in m for m in messages(p)), messages(p)
            for j, q in enumerate(props):  # the others got nothing of it
                assert all(f"F[{i}]" not in m for m in messages(q)) if j != i else True
        assert [len(p._log) for p in props] == [1, 1, 1]
        # the Python loop's single step, and a failed step of the middle one again
        assert np.isnan(b.step(X0, [0.0, np.nan, 0.0], 1.0)).all() and "F[1]" in b.last_error
        assert [len(p._log) for p in props] == [1, 2, 1]
        # an instantiation that fails while the three are alive: its message is in its own error only
        bad = _rezip(cwh_any_path, tmp_path / "bad.fmu",
                     replace={"modelDescription.xml": lambda d: d.replace(b"c3a2e7d1000", b"c3a2e7d1999")})
        with pytest.raises(FMUCallError, match="mismatch") as ei:
            FMUPropagator(bad, state=CWH_STATE, inputs=CWH_INPUTS)
        assert "c3a2e7d1999" in str(ei.value)
        assert [len(p._log) for p in props] == [1, 2, 1]
        # and the live instances still log into their own logs afterwards
        assert not a.rollout(X0, _nan_in(0), None, 10, 1.0).ok and "F[0]" in a.last_error
        assert [len(p._log) for p in props] == [2, 2, 1]
        assert all("F[0]" in m for m in messages(a))


# ----------------------------------------------------------- generic FMUs
def test_second_fmu_reinit_mode(msd_path):
    kw = dict(
        state=["mass.s", "mass.v"],
        inputs=["f"],
        parameters={"mass.m": 2.0, "spring.c": 3.0, "damper.d": 0.4},
    )
    A = np.array([[0.0, 1.0], [-3.0 / 2.0, -0.4 / 2.0]])
    B = np.array([[0.0], [1.0 / 2.0]])
    Ad, Bd = exact_zoh(A, B, 0.5)
    with FMUPropagator(msd_path, **kw) as p:
        assert p.mode == "reinit" and p.state_setting == "reinit"
        assert p.setter_names == ["mass.s_start", "mass.v_start"]
        x = np.array([0.7, -0.2])
        assert np.allclose(p.step(x, [0.3], 0.5), Ad @ x + Bd @ [0.3], rtol=0, atol=1e-10)
        back = BackupController.stateless(lambda x, p: -1.0 * x[1:2], name="damp")
        tr = p.rollout(x, back, (), 20, 0.5, None)
        assert tr.ok
        xr = x.copy()
        for k in range(20):
            xr = Ad @ xr + Bd @ tr.us[k]
        assert np.allclose(tr.xs[-1], xr, rtol=0, atol=1e-9)
        # as a plant: the live state survives reinit-mode rollouts
        s1 = p.advance([0.0], 0.5)
        p.rollout(x, back, (), 5, 0.5, None)
        s2 = p.advance([0.0], 0.5)
    with FMUPlant(msd_path, **kw) as q:
        assert np.allclose(q.advance([0.0], 0.5), s1, atol=1e-12)
        assert np.allclose(q.advance([0.0], 0.5), s2, atol=1e-12)
    with pytest.raises(FMUKindError):
        FMUPropagator(msd_path, mode="rewind", **kw)


def test_third_party_pythonfmu(tmp_path):
    pytest.importorskip("pythonfmu")
    src = tmp_path / "Lag.py"
    src.write_text(
        textwrap.dedent(
            '''
            from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real

            class Lag(Fmi2Slave):
                """tau dy/dt = u - y, explicit Euler over the step."""

                def __init__(self, **kwargs):
                    super().__init__(**kwargs)
                    self.u = 0.0
                    self.y = 0.0
                    self.y_start = 0.0
                    self.tau = 2.0
                    self.register_variable(Real("u", causality=Fmi2Causality.input))
                    self.register_variable(Real("y", causality=Fmi2Causality.output))
                    self.register_variable(Real("y_start", causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable))
                    self.register_variable(Real("tau", causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable))

                def exit_initialization_mode(self):
                    self.y = self.y_start

                def do_step(self, current_time, step_size):
                    self.y += step_size * (self.u - self.y) / self.tau
                    return True
            '''
        )
    )
    proc = subprocess.run(
        [sys.executable, "-m", "pythonfmu", "build", "-f", str(src), "-d", str(tmp_path)], capture_output=True, text=True
    )
    if proc.returncode != 0:
        pytest.skip(f"pythonfmu build failed: {proc.stderr[-500:]}")
    with FMUPropagator(tmp_path / "Lag.fmu", state=["y"], inputs=["u"], parameters={"tau": 4.0}) as p:
        assert p.mode == "reinit" and p.setter_names == ["y_start"]
        assert p.step([1.0], [3.0], 0.5)[0] == pytest.approx(1.25, abs=1e-14)
        zero = BackupController.stateless(lambda x, p: jnp.zeros(1), name="zero")
        tr = p.rollout([2.0], zero, (), 4, 1.0, None)
        assert tr.ok and np.allclose(tr.xs[:, 0], 2.0 * 0.75 ** np.arange(5))
        with pytest.raises(FMUVariableError, match="y_start"):
            FMUPropagator(tmp_path / "Lag.fmu", state=["w"], inputs=["u"])


# ------------------------------------------------------------------ errors
def test_missing_file(tmp_path):
    with pytest.raises(FMUNotFoundError):
        FMUPropagator(tmp_path / "nope.fmu", state=CWH_STATE, inputs=CWH_INPUTS)


def test_random_bytes(tmp_path):
    f = tmp_path / "junk.fmu"
    f.write_bytes(os.urandom(4096))
    with pytest.raises(FMUFormatError, match="not a zip"):
        FMUPropagator(f, state=CWH_STATE, inputs=CWH_INPUTS)


def _rezip(src, dst, drop=(), replace=None):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.namelist():
            if any(item.startswith(d) for d in drop):
                continue
            data = zin.read(item)
            if replace and item in replace:
                data = replace[item](data)
            zout.writestr(item, data)
    return dst


def test_zip_without_model_description(cwh_path, tmp_path):
    f = _rezip(cwh_path, tmp_path / "nomd.fmu", drop=("modelDescription.xml",))
    with pytest.raises(FMUFormatError, match="modelDescription"):
        FMUPropagator(f, state=CWH_STATE, inputs=CWH_INPUTS)


def test_missing_binary(cwh_any_path, tmp_path):
    f = _rezip(cwh_any_path, tmp_path / "nobin.fmu", drop=("binaries/",))
    with pytest.raises(FMUPlatformError, match="no binary"):
        FMUPropagator(f, state=CWH_STATE, inputs=CWH_INPUTS)


def test_model_exchange_only(cwh_path, tmp_path):
    import re

    def to_me(data):
        s = data.decode()
        s = re.sub(r"<CoSimulation.*?</CoSimulation>", '<ModelExchange modelIdentifier="cwh"/>', s, flags=re.S)
        return s.encode()

    f = _rezip(cwh_path, tmp_path / "me.fmu", replace={"modelDescription.xml": to_me})
    with pytest.raises(FMUKindError, match="co-simulation"):
        FMUPropagator(f, state=CWH_STATE, inputs=CWH_INPUTS)


def test_broken_model_description(cwh_path, tmp_path):
    f = _rezip(cwh_path, tmp_path / "bad.fmu", replace={"modelDescription.xml": lambda d: b"<not xml"})
    with pytest.raises(FMUFormatError):
        FMUPropagator(f, state=CWH_STATE, inputs=CWH_INPUTS)


def test_wrong_variable_names(cwh_any_path):
    with pytest.raises(FMUVariableError) as ei:
        FMUPropagator(cwh_any_path, state=["x", "y", "z", "vx", "vy", "speed"], inputs=CWH_INPUTS)
    msg = str(ei.value)
    assert "'speed'" in msg and "vz" in msg and "Fx" in msg  # lists the available names
    with pytest.raises(FMUVariableError, match="thrust"):
        FMUPropagator(cwh_any_path, state=CWH_STATE, inputs=["thrust"])
    with pytest.raises(FMUVariableError, match="mass"):
        FMUPropagator(cwh_any_path, state=CWH_STATE, inputs=CWH_INPUTS, parameters={"mass": 3.0})
    with pytest.raises(FMUVariableError, match="input"):
        FMUPropagator(cwh_any_path, state=CWH_STATE, inputs=["x", "y", "z"])  # outputs are not inputs


def test_bad_parameter_value_raises_at_load(cwh_any_path):
    with pytest.raises(FMUCallError, match="m must be positive"):
        FMUPropagator(cwh_any_path, state=CWH_STATE, inputs=CWH_INPUTS, parameters={"m": -1.0})


def test_unknown_guid_fails_at_instantiate(cwh_path, tmp_path):
    f = _rezip(
        cwh_path,
        tmp_path / "guid.fmu",
        replace={"modelDescription.xml": lambda d: d.replace(b"{6f1c3a52-5d0e-4b8e-9a51-c3a2e7d10001}", b"{00000000-0000-0000-0000-000000000000}")},
    )
    with pytest.raises(FMUCallError, match="fmi2Instantiate"):
        FMUPropagator(f, state=CWH_STATE, inputs=CWH_INPUTS)


# ----------------------------------------------------------------- FMI 3.0
def _variables(md):
    return {(v.name, v.valueReference, v.causality, v.variability, v.start, v.unit) for v in md.modelVariables}


def test_fmi3_build_validates_caches_and_keeps_its_own_sources(fmu_dir, cwh_path, cwh3_path):
    import fmpy
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    assert cwh3_path.name == "cwh-fmi3.fmu" and cwh3_path.is_file() and cwh_path.is_file()
    assert validate_fmu(str(cwh3_path)) == []
    md3, md2 = read_model_description(str(cwh3_path)), read_model_description(str(cwh_path))
    assert (md2.fmiVersion, md3.fmiVersion) == ("2.0", "3.0")
    cs = md3.coSimulation
    assert cs.modelIdentifier == "cwh" and cs.canGetAndSetFMUstate and cs.canSerializeFMUstate
    assert {v.type for v in md3.modelVariables} == {"Float64"}
    assert _variables(md3) == _variables(md2)  # same names, value references, causalities, starts, units
    assert {u.name for u in md3.unitDefinitions} == {u.name for u in md2.unitDefinitions}
    lib = f"cwh{fmpy.sharedLibraryExtension}"
    n3 = set(zipfile.ZipFile(cwh3_path).namelist())
    assert {"sources/cwh3.c", "sources/cwh_model.c", "sources/cwh_model.h", "sources/buildDescription.xml",
            f"binaries/{fmpy.platform_tuple}/{lib}"} <= n3
    assert "sources/cwh.c" not in n3
    n2 = set(zipfile.ZipFile(cwh_path).namelist())
    assert {"sources/cwh.c", "sources/cwh_model.c", f"binaries/{fmpy.platform}/{lib}"} <= n2
    assert "sources/cwh3.c" not in n2 and "sources/buildDescription.xml" not in n2
    mtime = cwh3_path.stat().st_mtime_ns
    assert build_fmu(fmu_dir, fmi_version="3.0") == cwh3_path
    assert cwh3_path.stat().st_mtime_ns == mtime  # cached


def test_each_build_is_rebuilt_only_when_its_inputs_change(tmp_path, monkeypatch):
    from rta_service.fmu.build import source_dir

    src = tmp_path / "src"
    shutil.copytree(source_dir("cwh"), src / "cwh")
    monkeypatch.setenv("RTA_SERVICE_FMU_SOURCES", str(src))
    out = tmp_path / "out"

    def fingerprints():
        return tuple(
            zipfile.ZipFile(build_fmu(out, fmi_version=v)).read("sources/rta_service_fingerprint.txt") for v in ("2.0", "3.0")
        )

    def touch(name):
        with open(src / "cwh" / name, "a") as f:
            f.write("\n/* changed */\n")

    fp2, fp3 = fingerprints()
    assert fp2 != fp3
    assert fingerprints() == (fp2, fp3)  # nothing changed: nothing rebuilt
    touch("cwh.c")  # the FMI 2 wrapper: only the FMI 2 archive is rebuilt
    fp2b, fp3b = fingerprints()
    assert fp2b != fp2 and fp3b == fp3
    touch("cwh3.c")  # the FMI 3 wrapper: only the FMI 3 archive is rebuilt
    fp2c, fp3c = fingerprints()
    assert fp2c == fp2b and fp3c != fp3b
    touch("cwh_model.c")  # the shared physics: both are rebuilt
    fp2d, fp3d = fingerprints()
    assert fp2d != fp2c and fp3d != fp3c


def test_fmi3_cli_build_and_clear_build_errors(tmp_path, capsys):
    from rta_service.cli import main
    from rta_service.fmu import FMUBuildError

    assert main(["fmu", "build", "--out", str(tmp_path), "--fmi-version", "3.0"]) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "cwh-fmi3.fmu")
    assert main(["fmu", "build", "--out", str(tmp_path), "--model", "msd", "--fmi-version", "3.0"]) == 2
    err = capsys.readouterr().err
    assert "FMUVersionUnavailableError" in err and "modelDescription3.xml" in err and "--fmi-version 2.0" in err and "fmi_version=" not in err
    with pytest.raises(FMUBuildError, match="choose one of 2.0, 3.0"):
        build_fmu(tmp_path, fmi_version="1.0")


def test_fmi3_and_fmi2_builds_agree_bit_for_bit(cwh_path, cwh3_path):
    kw = dict(state=CWH_STATE, inputs=CWH_INPUTS, parameters={"m": M, "n": N}, x0=X0)
    with FMUPropagator(cwh_path, **kw) as a, FMUPropagator(cwh3_path, **kw) as b:
        assert (a.fmi_version, b.fmi_version) == ("2.0", "3.0")
        assert b.mode == "rewind" and b.state_setting == "live"
        ta, tb = a.rollout(X0, LQR, (), 50, 1.0), b.rollout(X0, LQR, (), 50, 1.0)
        assert ta.ok and tb.ok
        assert np.array_equal(ta.xs, tb.xs) and np.array_equal(ta.us, tb.us)
        u = [0.1, -0.2, 0.3]
        assert np.array_equal(a.step(X0, u, 7.5), b.step(X0, u, 7.5))
        assert np.array_equal(a.advance(u, 2.0), b.advance(u, 2.0)) and a.time == b.time == 2.0


def test_fmi3_reinit_mode_and_start_time(cwh3_path):
    Ad, Bd = exact_zoh(*cwh_ab(), 1.0)
    with FMUPropagator(cwh3_path, state=CWH_STATE, inputs=CWH_INPUTS, mode="reinit", start_time=100.0, x0=X0) as p:
        assert p.mode == "reinit" and p.state_setting == "reinit"
        assert p.get(["time"])[0] == 100.0  # fmi3EnterInitializationMode got the start time
        x = X0 * 0.5
        assert rel_err(p.step(x, [1.0, 0.0, 0.0], 1.0), Ad @ x + Bd @ [1.0, 0.0, 0.0]) <= 1e-9
        assert p.get(["time"])[0] == 101.0  # re-initialised at the start time, then one step
        # as a plant: the live state survives the reinit-mode rollout
        assert rel_err(p.advance([0.0, 0.0, 0.0], 1.0), Ad @ X0) <= 1e-9
        assert p.time == 101.0


def test_fmi3_step_turns_terminate_or_early_return_into_a_failed_step():
    from collections import deque

    from rta_service.fmu.bindings import _FMI3Binding

    answer = {}

    def fake_do_step(comp, t, h, no_set_prior, event, terminate, early, last):
        terminate._obj.value = answer.get("terminate", False)
        early._obj.value = answer.get("early", False)
        last._obj.value = t + h / 2 if answer.get("early") else t + h
        return answer.get("status", 0)

    log = deque(maxlen=5)
    step = _FMI3Binding._step_call(fake_do_step, log)
    assert step(None, 0.0, 1.0, 0) == 0 and not log
    answer.update(status=3)
    assert step(None, 0.0, 1.0, 0) == 3  # an error stays an error
    answer.update(status=0, terminate=True)
    assert step(None, 0.0, 1.0, 0) == 2 and "terminateSimulation" in log[-1][1]
    answer.update(terminate=False, early=True)
    assert step(None, 0.0, 1.0, 0) == 2 and "early at t=0.5" in log[-1][1]


def _edit_md(src, dst, edit):
    return _rezip(src, dst, replace={"modelDescription.xml": lambda d: edit(d.decode()).encode()})


def test_fmi3_load_errors(cwh3_path, tmp_path):
    import re

    me = _edit_md(cwh3_path, tmp_path / "me.fmu", lambda s: re.sub(r"<CoSimulation[^>]*/>", '<ModelExchange modelIdentifier="cwh"/>', s, flags=re.S))
    with pytest.raises(FMUKindError, match="not a co-simulation FMU.*model exchange"):
        FMUPropagator(me, state=CWH_STATE, inputs=CWH_INPUTS)
    token = _edit_md(cwh3_path, tmp_path / "token.fmu", lambda s: s.replace("d10003}", "d19999}"))
    with pytest.raises(FMUCallError, match="fmi3InstantiateCoSimulation.*instantiation token mismatch"):
        FMUPropagator(token, state=CWH_STATE, inputs=CWH_INPUTS)
    f32 = _edit_md(cwh3_path, tmp_path / "f32.fmu", lambda s: s.replace('<Float64 name="vz" ', '<Float32 name="vz" '))
    with pytest.raises(FMUVariableError, match="'vz' has type Float32, not Float64"):
        FMUPropagator(f32, state=CWH_STATE, inputs=CWH_INPUTS)
    import fmpy

    with pytest.raises(FMUPlatformError, match=f"no binary for this platform \\(binaries/{fmpy.platform_tuple}/"):
        FMUPropagator(_rezip(cwh3_path, tmp_path / "nobin.fmu", drop=("binaries/",)), state=CWH_STATE, inputs=CWH_INPUTS)


def test_a_default_experiment_tolerance_reaches_the_setup_call(cwh_any_path, tmp_path):
    """fmpy reads ``tolerance`` as text; fmi2SetupExperiment / fmi3EnterInitializationMode take a double."""
    f = _edit_md(cwh_any_path, tmp_path / "tol.fmu", lambda s: s.replace('stopTime="2000"/>', 'stopTime="2000" tolerance="1e-6"/>'))
    kw = dict(state=CWH_STATE, inputs=CWH_INPUTS, x0=X0)
    with FMUPropagator(f, **kw) as p, FMUPropagator(cwh_any_path, **kw) as q:
        assert p.model_description.defaultExperiment.tolerance == "1e-6"
        assert np.array_equal(p.step(X0, [0.1, 0.0, 0.0], 1.0), q.step(X0, [0.1, 0.0, 0.0], 1.0))
        assert np.array_equal(p.advance([0.1, 0.0, 0.0], 1.0), q.advance([0.1, 0.0, 0.0], 1.0))


def test_fmi3_without_fmu_state_reinitialises(cwh3_path, tmp_path):
    f = _edit_md(cwh3_path, tmp_path / "nostate.fmu",
                 lambda s: s.replace('canGetAndSetFMUState="true"', 'canGetAndSetFMUState="false"')
                            .replace('canSerializeFMUState="true"', 'canSerializeFMUState="false"'))
    with pytest.raises(FMUKindError, match="canGetAndSetFMUState"):
        FMUPropagator(f, state=CWH_STATE, inputs=CWH_INPUTS, mode="rewind")
    Ad, Bd = exact_zoh(*cwh_ab(), 1.0)
    with FMUPropagator(f, state=CWH_STATE, inputs=CWH_INPUTS, x0=X0) as p:
        assert p.mode == "reinit" and p.state_setting == "reinit"
        tr = p.rollout(X0, LQR, (), 20, 1.0, None)
        assert tr.ok
        xr = X0.copy()
        for k in range(20):
            xr = Ad @ xr + Bd @ tr.us[k]
        assert rel_err(tr.xs[-1], xr) <= 1e-9
        with pytest.raises(FMUKindError, match="serialise"):
            p.snapshot()


# ------------------------------------------------- rollout engines (XLA FFI)
def _engines(path, **kw):
    """An XLA-engine and a Python-engine propagator on the same FMU (same configuration)."""
    kw = {"state": CWH_STATE, "inputs": CWH_INPUTS, "parameters": {"m": M, "n": N}, "x0": X0, **kw}
    return FMUPropagator(path, rollout_engine="xla", **kw), FMUPropagator(path, rollout_engine="python", **kw)


def _same_trajectory(a, b):
    assert a.ok is b.ok
    assert np.array_equal(a.xs, b.xs, equal_nan=True) and np.array_equal(a.us, b.us, equal_nan=True)
    la, lb = __import__("jax").tree_util.tree_leaves(a.cs), __import__("jax").tree_util.tree_leaves(b.cs)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        assert np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(x, y)


COUNT_LQR = BackupController(  # stateful: a step counter that also scales the command
    lambda x, c, p: (jnp.clip(-K_J @ x * (1.0 + 1e-3 * c[0]), -1.0, 1.0), (c[0] + 1, c[1] + x[0])),
    init=(jnp.asarray(0), jnp.asarray(0.0)), name="count-lqr")


def test_engines_are_bit_identical(cwh_any_path):
    """Same FMU calls, same controls: the XLA and the Python engine agree bit for bit."""
    xla, py = _engines(cwh_any_path)
    with xla, py:
        assert (xla.rollout_engine, py.rollout_engine) == ("xla", "python")
        assert "rollout_engine='xla'" in repr(xla) and "rollout_engine='python'" in repr(py)
        for backup in (LQR, COUNT_LQR):
            for x0 in (X0, X0 * 0.1):
                _same_trajectory(xla.rollout(x0, backup, None, 100, 1.0), py.rollout(x0, backup, None, 100, 1.0))
        assert xla.last_ok and xla.last_error is None
    # clipped to the bounds, with substeps, and an init-only override through p (reinit placement)
    loud = BackupController.stateless(lambda x, p: -50.0 * K_J @ x, name="loud-lqr")
    xla, py = _engines(cwh_any_path, u_min=-0.5, u_max=[0.2, 0.3, 0.4], step_size=0.25, param_map={"mass": "m"})
    with xla, py:
        a, b = xla.rollout(X0, loud, (), 40, 1.0, {"mass": 13.2}), py.rollout(X0, loud, (), 40, 1.0, {"mass": 13.2})
        _same_trajectory(a, b)
        assert a.us.max() == 0.4 and a.us.min() == -0.5
        _same_trajectory(xla.rollout(X0, loud, (), 40, 1.0), py.rollout(X0, loud, (), 40, 1.0))


def _fail_nth_do_step(prop, nth: int) -> list:
    """Make the ``nth`` FMI 2 ``doStep`` of this instance return Error (3), for either engine; returns the call log."""
    import ctypes

    calls = []
    raw = prop._instance.api.raw_step if prop.rollout_engine == "xla" else prop._instance.f_step

    def do_step(comp, t, h, flag):
        calls.append(t)
        return 3 if len(calls) == nth else raw(comp, t, h, flag)

    if prop.rollout_engine == "xla":
        proto = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int)
        prop._instance.api.raw_step = prop._fault_hook = proto(do_step)
    else:
        prop._instance.f_step = do_step
    return calls


def test_engines_agree_in_reinit_mode_and_recover_after_a_failure(msd_path):
    kw = dict(state=["mass.s", "mass.v"], inputs=["f"], parameters={"mass.m": 2.0, "spring.c": 3.0, "damper.d": 0.4})
    damp = BackupController(lambda x, c, p: (-1.0 * x[1:2] + 0.01 * c, c + 1), init=jnp.asarray(0), name="damp")
    x = np.array([0.7, -0.2])
    out = {}
    for engine in ("xla", "python"):
        with FMUPropagator(msd_path, rollout_engine=engine, **kw) as p:
            assert p.mode == "reinit" and p.rollout_engine == engine
            ref = p.rollout(x, damp, None, 20, 0.5)
            live = p.advance([0.1], 0.5)
            calls = _fail_nth_do_step(p, 8)
            bad = p.rollout(x, damp, None, 20, 0.5)
            assert len(calls) == 8  # nothing stepped after the failure
            err = p.last_error
            again = p.rollout(x, damp, None, 20, 0.5)  # a re-created instance (the fault is gone with the old one)
            assert again.ok and p.last_ok
            out[engine] = (ref, bad, again, err, live, p.advance([0.1], 0.5))
    (ra, ba, aa, ea, la, na), (rb, bb, ab, eb, lb, nb) = out["xla"], out["python"]
    for a, b in ((ra, rb), (ba, bb), (aa, ab)):
        _same_trajectory(a, b)
    assert ba.ok is False and np.isnan(ba.xs[8:]).all() and np.isfinite(ba.xs[:8]).all()
    _same_trajectory(aa, ra)
    assert ea == eb == "fmi2DoStep returned status 3 (Error)"
    assert np.array_equal(la, lb) and np.array_equal(na, nb)  # the plant's live state survived the failure


def test_xla_failure_matches_the_python_loop(cwh_any_path):
    """A step failing mid-rollout: same Trajectory, same last_error (message and FMU log tail), retry works."""
    runs = []
    kw = dict(state=CWH_STATE, inputs=CWH_INPUTS, x0=X0)
    with FMUPropagator(cwh_any_path, rollout_engine="xla", **kw) as px, FMUPropagator(cwh_any_path, rollout_engine="python", **kw) as pp:
        for p in (px, pp):  # both alive: each gets its own FMU log tail
            before = _all_reals(p)
            tr = p.rollout(X0, NAN_AFTER_4, None, 30, 1.0)
            runs.append((tr, p.last_error, p.last_ok))
            do_step = fmi_name(p, "DoStep")
            assert np.array_equal(_all_reals(p), before)  # rewound
            assert p.rollout(X0, LQR, (), 30, 1.0).ok and p.last_ok and p.last_error is None
    (ta, ea, oka), (tb, eb, okb) = runs
    _same_trajectory(ta, tb)
    assert ta.ok is False and oka is okb is False
    assert ea == eb and ea.startswith(f"{do_step} returned status 2 (Discard): ") and "non-finite input" in ea
    assert np.isfinite(ta.us[:4]).all() and np.isnan(ta.us[4:]).all()  # the 5th command (NaN) made doStep fail
    assert np.isfinite(ta.xs[:5]).all() and np.isnan(ta.xs[5:]).all()
    assert np.array_equal(np.asarray(ta.cs), np.r_[np.arange(6), np.full(25, 5)])


def test_xla_fmi3_terminate_or_early_return_is_a_failed_step(cwh3_path):
    """The C++ handler's FMI 3 doStep rule: OK plus terminateSimulation / early return is a Discard."""
    import ctypes

    b, d = ctypes.POINTER(ctypes.c_bool), ctypes.POINTER(ctypes.c_double)
    proto = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_bool, b, b, b, d)
    with FMUPropagator(cwh3_path, state=CWH_STATE, inputs=CWH_INPUTS, x0=X0, rollout_engine="xla") as p:
        raw, calls, answer = p._instance.api.raw_step, [], {}

        def do_step(comp, t, h, flag, event, terminate, early, last):
            st = raw(comp, t, h, flag, event, terminate, early, last)
            calls.append(t)
            if len(calls) == 3:
                terminate[0] = answer.get("terminate", False)
                early[0] = answer.get("early", False)
                last[0] = t + h / 2
            return st

        p._instance.api.raw_step = hook = proto(do_step)
        for key, msg in (("terminate", "requested terminateSimulation"), ("early", "returned early at t=2.5")):
            calls.clear()
            answer = {key: True}
            tr = p.rollout(X0, LQR, (), 10, 1.0)
            assert tr.ok is False and calls == [0.0, 1.0, 2.0]  # no FMI call after the failed step
            assert p.last_error.startswith("fmi3DoStep returned status 2 (Discard): ")  # then the log tail,
            assert p.last_error.endswith(f"fmi3DoStep: the FMU {msg}")  # newest message last
            assert np.isfinite(tr.xs[:3]).all() and np.isnan(tr.xs[3:]).all()
        calls.clear()
        answer = {}
        assert p.rollout(X0, LQR, (), 10, 1.0).ok and len(calls) == 10
        del hook


def test_xla_program_is_compiled_once_across_instances(cwh_path):
    """The FMU's pointers are runtime operands: new instances reuse the compiled rollout."""
    from rta_service.fmu.engines import xla_program

    back = BackupController.stateless(lambda x, p: jnp.clip(-K_J @ x, -0.7, 0.7), name="once")
    results = []
    for _ in range(3):
        with FMUPropagator(cwh_path, state=CWH_STATE, inputs=CWH_INPUTS, rollout_engine="xla") as p:
            results.append(p.rollout(X0, back, (), 25, 1.0))
            p._recover()  # a fresh instance (new component pointer) within the same propagator
            results.append(p.rollout(X0, back, (), 25, 1.0))
    assert all(r.ok for r in results) and all(np.array_equal(r.xs, results[0].xs) for r in results)
    assert xla_program(back, True, None, None, 25, 6, 3)._cache_size() == 1


def test_engine_selection_and_fallback(cwh_path, monkeypatch):
    from rta_service.fmu import xla_rollout

    with pytest.raises(ValueError, match="rollout_engine"):
        FMUPropagator(cwh_path, state=CWH_STATE, inputs=CWH_INPUTS, rollout_engine="numba")
    with FMUPropagator(cwh_path, state=CWH_STATE, inputs=CWH_INPUTS) as p:
        assert p.rollout_engine == "xla" and p.rollout_engine_note is None  # this machine has a C++ compiler
    monkeypatch.setattr(xla_rollout, "_state", ("error", "FMUBuildError: no C++ compiler found"))
    with FMUPropagator(cwh_path, state=CWH_STATE, inputs=CWH_INPUTS) as p:
        assert p.rollout_engine == "python" and "no C++ compiler" in p.rollout_engine_note
        assert "rollout_engine='python'" in repr(p) and p.rollout(X0, LQR, (), 5, 1.0).ok
    with pytest.raises(FMUError, match="rollout_engine='xla' is not available: FMUBuildError: no C\\+\\+ compiler"):
        FMUPropagator(cwh_path, state=CWH_STATE, inputs=CWH_INPUTS, rollout_engine="xla")


def test_ffi_library_build_is_cached_and_reports_a_missing_compiler(tmp_path, monkeypatch):
    from rta_service.fmu import FMUBuildError
    from rta_service.fmu.build import build_ffi_library

    lib = build_ffi_library()  # the engine above built it already: a cache hit
    mtime = lib.stat().st_mtime_ns
    assert build_ffi_library() == lib and lib.stat().st_mtime_ns == mtime
    assert lib.parent.name == "xla" and lib.name.startswith("rta_fmu_ffi-")
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-c++"))
    with pytest.raises(FMUBuildError, match="no-such-c\\+\\+"):
        build_ffi_library(tmp_path)  # another fingerprint (compiler) and folder: it must compile, and cannot
    assert not list((tmp_path / "xla").iterdir())  # no half-written library left behind


_WORKER_THREAD_SCRIPT = r"""
import ctypes, sys, threading
import numpy as np
import rta_service  # noqa: F401
import jax, jax.numpy as jnp
from rta_service.backup import BackupController
from rta_service.fmu import CWH_INPUTS, CWH_STATE, FMUPropagator

assert jax.config.read("jax_cpu_enable_async_dispatch")
bad = BackupController(lambda x, c, p: (jnp.where(c >= 4, jnp.nan, 0.0) * p["g"], c + 1), init=jnp.asarray(0), name="nan")
prop = FMUPropagator(sys.argv[1], state=CWH_STATE, inputs=CWH_INPUTS, rollout_engine="xla")
other = FMUPropagator(sys.argv[1], state=CWH_STATE, inputs=CWH_INPUTS, rollout_engine="xla")  # created last, alive
threads = []
raw = prop._instance.api.raw_step
proto = ctypes.CFUNCTYPE(raw.restype, *raw.argtypes)  # the FMU's own doStep signature (FMI 2 or 3)
def spy(*args):  # Python code inside the XLA program, on whatever thread runs it
    threads.append(threading.get_ident())
    return raw(*args)
prop._instance.api.raw_step = hook = proto(spy)

@jax.jit
def slow(m):  # ~1 s: the rollout's input is not ready when it is dispatched, so XLA runs it on a worker thread
    for _ in range(3):
        m = m @ m / jnp.linalg.norm(m)
    return jnp.ones(3) + 0.0 * m.sum()

big = jnp.ones((1500, 1500)) / 1500
prop.rollout(np.ones(6), bad, None, 10, 1.0, {"g": slow(big)})  # compile everything first
threads.clear()
tr = prop.rollout(np.ones(6), bad, None, 10, 1.0, {"g": slow(big)})
assert tr.ok is False and "non-finite input" in prop.last_error, prop.last_error  # the FMU logged from doStep
assert not other._log, list(other._log)  # into prop's log only
assert len(threads) == 5, threads
print("worker" if set(threads) != {threading.get_ident()} else "caller")
"""


def test_xla_engine_with_a_logging_fmu_does_not_deadlock_on_a_worker_thread(cwh_any_path):
    """With JAX's async CPU dispatch the program (FMU calls, the FMU's Python logger) runs on an XLA worker thread."""
    env = {**os.environ, "JAX_CPU_ENABLE_ASYNC_DISPATCH": "true", "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", _WORKER_THREAD_SCRIPT, str(cwh_any_path)], capture_output=True, text=True,
                          timeout=180, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "worker"  # the thread case really was exercised
