"""Simulation: scan and loop modes agree; every zoo configuration stays safe; the CLI writes its files."""

import functools
import json

import jax
import numpy as np
import pytest

from rta_service.cli import main
from rta_service.sim import simulate_batch, simulate_loop, simulate_scan
from rta_service.filters.fail_safe import is_intervening
from rta_service.sim.runner import FALLBACK_BATCH, _stack_states, make_step
from rta_service.zoo import get_scenario

KINDS = ("explicit_asif", "explicit_simplex", "implicit_asif", "implicit_simplex")


@functools.lru_cache(maxsize=None)
def _scan(name, kind, steps):
    """The scan the loop tests compare with, in 3 chunks, run once per configuration for all of them
    (its compile is most of a test: 13-19 s loaded for the inspection's; chunking changes nothing,
    test_chunked_scan_equals_single_scan)."""
    return simulate_scan(get_scenario(name), kind=kind, steps=steps, chunks=3)


@pytest.mark.parametrize("name,kind,steps", [
    ("inspection", "explicit_asif", 150),
    ("docking-2d", "implicit_asif", 60),
    ("docking-3d", "explicit_simplex", 60),
    ("integrator", "implicit_simplex", 80),
])
def test_scan_and_loop_agree(name, kind, steps):
    sc = get_scenario(name)
    a = _scan(name, kind, steps)
    b = simulate_loop(sc, kind=kind, steps=steps)
    np.testing.assert_allclose(a.xs, b.xs, rtol=0, atol=1e-9 * (1 + np.abs(a.xs).max()))
    np.testing.assert_allclose(a.us, b.us, atol=1e-9)
    np.testing.assert_allclose(a.phi, b.phi, atol=1e-9 * (1 + np.abs(a.phi).max()))
    assert np.array_equal(a.intervening, b.intervening)


@pytest.mark.parametrize("name,kind,steps", [("inspection", "explicit_asif", 150), ("docking-3d", "implicit_simplex", 40)])
def test_team_loop_agrees_with_scan(name, kind, steps):
    # one TeamFilter call per step (all agents vmapped) decides as the per-agent calls do
    sc = get_scenario(name)
    a = _scan(name, kind, steps)
    b = simulate_loop(sc, kind=kind, steps=steps, team=True)
    assert b.mode == "loop-team"
    np.testing.assert_allclose(a.xs, b.xs, rtol=0, atol=1e-9 * (1 + np.abs(a.xs).max()))
    np.testing.assert_allclose(a.us, b.us, atol=1e-9)
    np.testing.assert_allclose(a.h, b.h, atol=1e-9 * (1 + np.abs(a.h).max()))
    assert np.array_equal(a.intervening, b.intervening) and np.array_equal(a.status, b.status)


def test_chunked_scan_equals_single_scan():
    sc = get_scenario("integrator", dim=2)
    a = simulate_scan(sc, steps=50, chunks=1)
    b = simulate_scan(sc, steps=50, chunks=7)
    np.testing.assert_array_equal(a.xs, b.xs)


CONFIGS = [(n, k) for n in ("docking-2d", "docking-3d") for k in KINDS]
CONFIGS += [(f"integrator-{d}d", k) for d in (1, 2, 3) for k in KINDS]


@pytest.mark.parametrize("name,kind", CONFIGS)
def test_zero_violations(name, kind):
    sc = get_scenario(name)
    steps = 400 if name.startswith("docking") else 120
    res = simulate_scan(sc, kind=kind, steps=steps)
    s = res.summary()
    assert s["violations"] == 0, s["min_phi"]
    assert s["interventions"] > 0  # the primary is unsafe: the filter had to act


def test_batch_matches_single_runs():
    sc = get_scenario("integrator", dim=1)
    x0s = np.array([[0.0, 0.0], [2.0, 1.0], [-3.0, -1.5]])
    st = simulate_batch(sc, x0s, kind="explicit_asif", steps=60, batch=2)
    for e, x0 in enumerate(x0s):
        r = simulate_scan(sc, kind="explicit_asif", steps=60, x0=x0)
        np.testing.assert_allclose(st["min_phi"][e], r.phi.min(axis=(0, 1)), atol=1e-12)
        assert st["interventions"][e] == r.intervening.sum()
    assert st["violations"].sum() == 0


class _ForcedFallback:
    """An inspection filter whose decision fails for the deputies where ``need`` (a bool per deputy) is set."""

    supports_deferred_fallback = True

    def __init__(self, filt, need):
        self.filt, self.need = filt, need

    def step(self, state, x, u_des, dt, p, defer_fallback=False):
        u, state, info = self.filt.step(state, x, u_des, dt, p, defer_fallback=defer_fallback)
        return u, state, info._replace(fallback=info.fallback | self.need[p["perm"][0] // 6])

    def fallback_action(self, state, x, p):
        return self.filt.fallback_action(state, x, p)


N_FALLBACK = 10


@pytest.fixture(scope="module")
def forced_fallback():
    """The scan's step with the failing deputies as an input (one compile for every case), and the
    reference: each deputy's deferred step and its backup, vmapped over every deputy."""
    sc = get_scenario("inspection", deputies=N_FALLBACK)
    filt = sc.make_filter(sc.agents[0])
    x, fs = jax.numpy.asarray(sc.initial_state()), _stack_states(filt, N_FALLBACK)

    @jax.jit
    def forced_step(x, fs, need):
        step, _ = make_step(sc, _ForcedFallback(filt, need), sc.dt)
        return step(x, fs, 0)

    def reference(x, fs, U_des):  # eager: about as fast as compiling it, for the three calls
        P = sc.stacked_params()
        u0, fs0, info0 = jax.vmap(lambda s, u, p: filt.step(s, x, u, sc.dt, p, defer_fallback=True))(fs, U_des, P)
        Ub, fsb, mode_b = jax.vmap(filt.fallback_action, in_axes=(0, None, 0))(fs0, x, P)
        return u0, fs0, info0, Ub, fsb, mode_b

    return x, fs, forced_step, reference


@pytest.mark.parametrize("failing", [[], [3], [0, 2, 3, 4, 5, 6, 7, 8, 9]])
def test_scan_fallback_only_for_failing_agents(forced_fallback, failing):
    """The scan evaluates the backup for the failing agents only, in batches of FALLBACK_BATCH:
    the same actions, modes and states as the backup vmapped over every agent and picked."""
    N = N_FALLBACK
    assert len(failing) <= N and FALLBACK_BATCH < 9  # the last case needs two batches
    x, fs, forced_step, reference = forced_fallback
    need = np.isin(np.arange(N), failing)
    _, fs1, (_, U, U_des, info) = forced_step(x, fs, need)
    np.testing.assert_array_equal(np.asarray(info.fallback), need)
    u0, fs0, info0, Ub, fsb, mode_b = reference(x, fs, U_des)
    np.testing.assert_allclose(np.asarray(U), np.where(need[:, None], Ub, u0), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(info.mode), np.where(need, mode_b, info0.mode))
    moved = np.asarray(jax.vmap(is_intervening)(U, U_des))
    np.testing.assert_array_equal(np.asarray(info.intervening), moved | need)  # a fallback is an intervention
    for a, b, o in zip(jax.tree_util.tree_leaves(fs1), jax.tree_util.tree_leaves(fsb), jax.tree_util.tree_leaves(fs0)):
        np.testing.assert_array_equal(np.asarray(a), np.where(need.reshape((N,) + (1,) * (np.ndim(o) - 1)), b, o))


def test_cli_simulate_writes_documented_files(tmp_path):
    out = tmp_path / "run"
    rc = main(["simulate", "inspection", "--out", str(out), "--steps", "40", "--deputies", "3", "--hocbf"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    for key in ("scenario", "deputies", "steps", "min_phi", "min_h", "interventions", "violations", "compile_s", "run_s"):
        assert key in s
    assert s["deputies"] == 3 and s["steps"] == 40 and s["violations"] == 0
    assert set(s["min_phi"]) == set(s["min_h"]) and "chief_collision" in s["min_phi"]
    z = np.load(out / "trajectory.npz")
    assert z["x"].shape == (41, 19) and z["u"].shape == (40, 3, 3)
    figs = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert figs == ["hocbf.png", "inspection.png", "trajectories_3d.png"]


def test_cli_simulate_loop_and_verify(tmp_path):
    rc = main(["simulate", "integrator", "--out", str(tmp_path / "a"), "--mode", "loop", "--filter-kind", "implicit_asif", "--steps", "30"])
    assert rc == 0
    assert (tmp_path / "a" / "figures" / "integrator.png").exists()
    rc = main(["verify", "docking-2d", "--samples", "20", "--steps", "100", "--batch", "10", "--out", str(tmp_path / "v")])
    assert rc == 0
    rep = json.loads((tmp_path / "v" / "verify.json").read_text())
    assert rep["violations"] == 0 and rep["samples"] == 20
    assert (tmp_path / "v" / "figures" / "min_phi_histogram.png").exists()


def test_cli_verify_inspection_zero_violations(tmp_path):
    rc = main(["verify", "inspection", "--samples", "32", "--batch", "32", "--out", str(tmp_path / "v")])
    rep = json.loads((tmp_path / "v" / "verify.json").read_text())
    assert rc == 0 and rep["violations"] == 0 and rep["steps"] == 2000, rep["worst_margin"]
