"""docs/safety.md, row by row: each test builds its row's case and checks the result against the row as written."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rta_service as rta
from conftest import WALL, braking_h, double_integrator

ROOT = Path(__file__).resolve().parents[1]
DT = 0.05
NAN = float("nan")


def contract_table() -> dict[str, dict[str, str]]:
    """The rows of docs/safety.md's table (its section "## The table", up to the next heading), by row id."""
    lines = (ROOT / "docs" / "safety.md").read_text().splitlines()
    start = lines.index("## The table")
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    rows = [ln for ln in lines[start:end] if ln.startswith("| ") and not ln.startswith("| row ")]
    header = ["row", "filter", "failure", "action", "status", "fallback", "mode", "test"]
    table = {}
    for ln in rows:
        cells = [c.strip() for c in ln.strip().strip("|").split("|")]
        assert len(cells) == len(header), f"malformed row in docs/safety.md: {ln}"
        table[cells[0]] = dict(zip(header, cells))
    return table


TABLE = contract_table()


def expect(row: str, status: str, fallback, mode: str) -> None:
    """``(status, fallback, mode)`` equals what docs/safety.md's row ``row`` says."""
    want = TABLE[row]
    got = {"status": status, "fallback": "None" if fallback is None else fallback, "mode": mode}
    assert got == {k: want[k] for k in got}, f"row {row}: the filter gave {got}, docs/safety.md says {want}"


def expect_result(row: str, res: rta.FilterResult, lo=-1.0, hi=1.0) -> None:
    assert np.all(np.isfinite(res.u)) and np.all(res.u >= lo) and np.all(res.u <= hi), res.u
    expect(row, res.status, res.fallback, res.mode)


def expect_info(row: str, u, info: rta.FilterInfo) -> None:
    u = np.asarray(u)
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.0), u
    mode = rta.filters.records.MODE_NAMES[int(info.mode)]
    expect(row, rta.status.STATUS_NAMES[int(info.status)], mode if bool(info.fallback) else None, mode)


def refused(row: str, match: str):
    """``pytest.raises`` for the error class docs/safety.md's build row ``row`` names (``error: `X` ...``)."""
    m = re.match(r"error: `(\w+)`", TABLE[row]["action"])
    assert m, f"row {row}: its action should name the error, got {TABLE[row]['action']!r}"
    return pytest.raises({"ValueError": ValueError, "TypeError": TypeError}[m.group(1)], match=match)


def test_every_row_names_a_test_that_exists():
    assert len(TABLE) >= 20
    defined: dict[str, set[str]] = {}
    for row in TABLE.values():
        fname, func = row["test"].split("::")
        path = ROOT / "tests" / fname
        assert path.exists(), f"row {row['row']}: no test file {fname}"
        if fname not in defined:
            tree = ast.parse(path.read_text())
            defined[fname] = {n.name for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
        assert func in defined[fname], f"row {row['row']}: {fname} defines no {func}"


def test_every_filter_row_is_checked_here():
    """Each row whose test lives in this file calls ``expect`` (or ``pytest.raises``) with its own id."""
    source = Path(__file__).read_text()
    tree = ast.parse(source)
    funcs = {n.name: ast.get_source_segment(source, n) for n in tree.body if isinstance(n, ast.FunctionDef)}
    for row in TABLE.values():
        fname, func = row["test"].split("::")
        if fname != Path(__file__).name:
            continue
        body = funcs[func]
        assert f'"{row["row"]}"' in body, f"{func} does not check row {row['row']}"


# -- the cases ---------------------------------------------------------------
PARAMS = {"drag": 0.0, "bias": 0.0, "row_b": -10.0, "backup_u": -1.0}


def cart():
    """The double integrator, with parameters a test can poison."""
    return rta.ControlAffineSystem(
        f=lambda x, p: jnp.array([x[1], p["drag"] * x[1]]),
        g=lambda x, p: jnp.array([[0.0], [1.0]]),
        u_min=-1.0, u_max=1.0, params=PARAMS,
    )


def poisoned(**kw):
    return {**PARAMS, **kw}


WALL_C = rta.Constraint("wall", lambda x, p: braking_h(x, p) + p["bias"], alpha=(1.0, 0.0))
RATE_ROW = rta.InequalityRow("rate", a=lambda x, p: jnp.array([1.0]), b=lambda x, p: p["row_b"])
BRAKE = rta.BackupController.stateless(lambda x, p: jnp.array([p["backup_u"]]), name="brake")
STOP = rta.BackupController.stateless(lambda x, p: jnp.clip(-2.0 * x[1:2], -1.0, 1.0), name="stop")
POSITION = rta.Constraint("wall", lambda x, p: WALL - x[0] + p["bias"], alpha=1.0)
PAST_REACH = np.array([9.9, 2.0])  # braking at 1 m/s² cannot stop before the wall from here


def asif(**kw):
    return rta.ExplicitASIF(cart(), [WALL_C], rows=[RATE_ROW], **kw)


def implicit(kind, **kw):
    return kind(cart(), [POSITION], STOP, backup_window=40, **kw)


def test_asif_infeasible():
    expect_result("asif-infeasible", asif(backup=BRAKE).filter(PAST_REACH, np.array([1.0]), DT))


def test_asif_solver():
    res = asif(backup=BRAKE, qp_options={"max_iter": 1}).filter(np.array([9.0, 1.1]), np.array([1.0]), DT)
    expect_result("asif-solver", res)


def test_asif_state():
    f = asif(backup=BRAKE)
    u, _, info = jax.jit(lambda s, x, u: f.step(s, x, u, DT))(f.init(), jnp.array([NAN, 0.0]), jnp.array([1.0]))
    expect_info("asif-state", u, info)
    with pytest.raises(rta.InvalidInputError, match="NaN"):
        f.filter(np.array([NAN, 0.0]), np.array([1.0]), DT)


def test_asif_command():
    f = asif(backup=BRAKE)
    u, _, info = jax.jit(lambda s, x, u: f.step(s, x, u, DT))(f.init(), jnp.array([0.0, 0.0]), jnp.array([np.inf]))
    expect_info("asif-command", u, info)
    assert float(u[0]) == -1.0  # the backup's action
    with pytest.raises(rta.InvalidInputError, match="NaN/inf"):
        f.filter(np.array([0.0, 0.0]), np.array([np.inf]), DT)


def test_asif_huge_command():
    res = asif(backup=BRAKE).filter(np.array([0.0, 0.0]), np.array([1e308]), DT)
    expect_result("asif-huge-command", res)
    assert res.u.tolist() == [1.0] and res.intervening


def test_asif_parameter():
    res = asif(backup=BRAKE).filter(np.array([5.0, 0.5]), np.array([0.5]), DT, poisoned(drag=NAN))
    expect_result("asif-parameter", res)
    assert res.u.tolist() == [-1.0]


def test_asif_constraint():
    res = asif(backup=BRAKE).filter(np.array([5.0, 0.5]), np.array([0.5]), DT, poisoned(bias=np.inf))
    expect_result("asif-constraint", res)


def test_asif_row():
    res = asif(backup=BRAKE).filter(np.array([5.0, 0.5]), np.array([0.5]), DT, poisoned(row_b=NAN))
    expect_result("asif-row", res)


def test_asif_backup_fails():
    res = asif(backup=BRAKE).filter(PAST_REACH, np.array([1.0]), DT, poisoned(backup_u=NAN))
    expect_result("asif-backup-fails", res)
    assert res.u.tolist() == [0.0]  # the default fail-safe: zero, within the bounds


def test_asif_relaxed():
    res = asif().filter(PAST_REACH, np.array([1.0]), DT)
    expect_result("asif-relaxed", res)
    assert res.u.tolist() == pytest.approx([-1.0], abs=1e-6)  # least violation: full braking


def test_asif_relaxed_nonfinite():
    res = asif().filter(np.array([5.0, 0.5]), np.array([0.5]), DT, poisoned(bias=NAN))
    expect_result("asif-relaxed-nonfinite", res)
    assert res.u.tolist() == [0.0]


def test_simplex_unsafe():
    f = rta.ExplicitSimplex(cart(), [WALL_C], BRAKE)
    res = f.filter(np.array([9.0, 1.2]), np.array([1.0]), DT)
    expect_result("simplex-unsafe", res)
    assert res.u.tolist() == [-1.0]


def test_simplex_prediction():
    f = rta.ExplicitSimplex(cart(), [WALL_C], BRAKE)
    expect_result("simplex-prediction", f.filter(np.array([5.0, 0.5]), np.array([0.5]), DT, poisoned(drag=NAN)))


def test_isimplex_trajectory():
    f = implicit(rta.ImplicitSimplex)
    expect_result("isimplex-trajectory", f.filter(np.array([5.0, 0.5]), np.array([0.5]), DT, poisoned(drag=NAN)))


def test_iasif_no_authority():
    f = implicit(rta.ImplicitASIF)
    res = f.filter(np.array([WALL + 0.5, 0.0]), np.array([0.0]), DT)  # past the wall, at rest
    expect_result("iasif-no-authority", res)


def test_iasif_trajectory():
    f = implicit(rta.ImplicitASIF)
    expect_result("iasif-trajectory", f.filter(np.array([5.0, 0.5]), np.array([0.5]), DT, poisoned(bias=NAN)))


class LyingSimulator(rta.ExternalPropagator):
    """An exact cart simulator that can be told to return NaN (and claim success) or to raise."""

    def __init__(self):
        super().__init__(-1.0, 1.0)
        self.lie = None

    def step(self, x, u, dt, p):
        if self.lie == "raise":
            raise RuntimeError("simulator crashed")
        nxt = np.array([x[0] + dt * x[1] + 0.5 * dt * dt * u[0], x[1] + dt * u[0]])
        return nxt * np.nan if self.lie == "nan" else nxt


def simulator_case(row: str, lie: str) -> None:
    sim = LyingSimulator()
    f = implicit(rta.ImplicitASIF, propagator=sim)
    assert f.filter(np.array([0.0, 0.0]), np.array([0.0]), DT).trajectory == "external"
    sim.lie = lie
    res = f.filter(np.array([0.0, 0.0]), np.array([0.0]), DT)
    expect_result(row, res)
    assert res.trajectory == "model_fallback"


def test_iasif_simulator_nan():
    simulator_case("iasif-simulator-nan", "nan")


def test_iasif_simulator_raises():
    simulator_case("iasif-simulator-raises", "raise")


def test_build_relative_degree():
    position = rta.Constraint("wall", lambda x, p: WALL - x[0])  # left at relative_degree=1
    with refused("build-relative-degree", "relative_degree=2"):
        rta.ExplicitASIF(double_integrator(), [position])


class SixStateSimulator(rta.ExternalPropagator):
    """A simulator of some other plant: 6 states, 3 inputs."""

    def __init__(self):
        super().__init__(n=6, m=3)

    def step(self, x, u, dt, p):
        return np.zeros(6)


class ThreeInputModel(rta.RK4Propagator):
    """A JAX model of a plant with 2 states and 3 inputs."""

    def __init__(self):
        super().__init__(rta.ControlAffineSystem(lambda x, p: x, lambda x, p: jnp.ones((2, 3)), n=2))


def test_build_sizes():
    for kind in (rta.ImplicitASIF, rta.ImplicitSimplex):
        with refused("build-sizes", "has 6 states but the system has 2"):
            kind(cart(), [POSITION], STOP, propagator=SixStateSimulator())
    with refused("build-sizes", "has 3 inputs but the system has 1"):
        rta.ExplicitSimplex(cart(), [WALL_C], BRAKE, propagator=ThreeInputModel())
