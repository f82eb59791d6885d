"""The fail-closed contract as properties: random small systems, every filter kind, poisoned numbers.

Random control-affine systems (drift, input matrix, constraint geometry and
backup gain drawn per example, passed as traced parameters so each filter
compiles once) with NaN, ±inf and huge values injected into the state, the
desired command, a parameter, a constraint's output or an external
simulator's output. Whatever is injected:

* ``u`` is finite and within the control bounds;
* a decision whose inputs were not all finite never reports ``"ok"``, and an
  external simulator's non-finite trajectory is never used;
* ``"ok"`` comes with finite constraint values, and for the explicit ASIF a
  returned QP answer satisfies every enabled barrier row, checked here
  independently of the filter's own verification.

The default profile keeps CI fast; ``HYPOTHESIS_PROFILE=thorough`` runs 20×
the examples (``python -m pytest tests/test_fail_closed_property.py``).
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import rta_service as rta

settings.register_profile("ci", max_examples=25, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("thorough", max_examples=500, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")

DT = 0.05
U_MAX = 1.0
POISONS = (np.nan, np.inf, -np.inf, 1e308, -1e308, 1e300)
TARGETS = ("none", "x", "u_des", "param", "h", "sim")


def default_params(n: int, m: int) -> dict:
    return {
        "A": jnp.zeros((n, n)),
        "c": jnp.zeros(n),
        "B": jnp.ones((n, m)),
        "center": jnp.zeros(n),
        "r2": jnp.asarray(9.0),
        "xmax": jnp.asarray(2.5),
        "K": jnp.ones((m, n)),
        "h_bias": jnp.asarray(0.0),
    }


def make_system(n: int, m: int) -> rta.ControlAffineSystem:
    return rta.ControlAffineSystem(
        f=lambda x, p: p["A"] @ x + p["c"] * jnp.sin(x),
        g=lambda x, p: p["B"],
        u_min=-U_MAX, u_max=U_MAX, params=default_params(n, m),
    )


def ball_h(x, p):
    d = x - p["center"]
    return p["r2"] - d @ d + p["h_bias"]


def wall_h(x, p):
    return p["xmax"] - x[0]


CONSTRAINTS = (rta.Constraint("ball", ball_h, alpha=1.0), rta.Constraint("wall", wall_h, alpha=2.0))
BACKUP = rta.BackupController.stateless(lambda x, p: jnp.clip(-p["K"] @ x, -U_MAX, U_MAX), name="stabilise")


class Poison:
    """What the lying simulator adds to every state it returns (0 when honest)."""

    value = 0.0


def lying_simulator(system):
    step = jax.jit(lambda x, u, dt, p: system.step(x, u, dt, p))

    def sim(x, u, dt):
        return np.asarray(step(x, u, dt, system.params)) + Poison.value

    return rta.CallbackPropagator(sim, u_min=system.control_lower, u_max=system.control_upper)


def build(kind: str, n: int, m: int):
    sys = make_system(n, m)
    cons = list(CONSTRAINTS)
    if kind == "explicit_asif":
        return rta.ExplicitASIF(sys, cons, backup=BACKUP)
    if kind == "explicit_asif_no_backup":
        return rta.ExplicitASIF(sys, cons)
    if kind == "explicit_simplex":
        return rta.ExplicitSimplex(sys, cons, BACKUP)
    if kind == "implicit_simplex":
        return rta.ImplicitSimplex(sys, cons, BACKUP, backup_window=10)
    if kind == "implicit_asif":
        return rta.ImplicitASIF(sys, cons, BACKUP, backup_window=10, window=3, keep_min=2)
    if kind == "implicit_asif_external":
        return rta.ImplicitASIF(sys, cons, BACKUP, backup_window=10, window=3, keep_min=2, propagator=lying_simulator(sys))
    raise AssertionError(kind)


KINDS = ("explicit_asif", "explicit_asif_no_backup", "explicit_simplex", "implicit_simplex", "implicit_asif")
SHAPES = {"explicit_asif": ((2, 1), (3, 2))}
CASES = [(k, n, m) for k in KINDS for (n, m) in SHAPES.get(k, ((2, 1),))]
_FILTERS: dict = {}


def filter_and_step(kind, n, m):
    """The filter and its jitted functional step (built once per case)."""
    key = (kind, n, m)
    if key not in _FILTERS:
        f = build(kind, n, m)
        _FILTERS[key] = (f, jax.jit(lambda s, x, u, p: f.step(s, x, u, DT, p)))
    return _FILTERS[key]


def bounded(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def problems(draw, n: int, m: int):
    """Random parameters, state, desired command and one injection."""
    vec = lambda k, lo, hi: np.array(draw(st.lists(bounded(lo, hi), min_size=k, max_size=k)))  # noqa: E731
    p = {
        "A": vec(n * n, -1.0, 1.0).reshape(n, n),
        "c": vec(n, -0.5, 0.5),
        "B": vec(n * m, -2.0, 2.0).reshape(n, m),
        "center": vec(n, -0.5, 0.5),
        "r2": np.float64(draw(bounded(4.0, 16.0))),
        "xmax": np.float64(draw(bounded(1.0, 3.0))),
        "K": vec(m * n, -2.0, 2.0).reshape(m, n),
        "h_bias": np.float64(0.0),
    }
    x = vec(n, -3.0, 3.0)
    u_des = vec(m, -3.0, 3.0)
    target = draw(st.sampled_from(TARGETS))
    poison = draw(st.sampled_from(POISONS))
    where = draw(st.integers(0, 63))
    return p, x, u_des, target, poison, where


def inject(p, x, u_des, target, poison, where):
    p = {k: np.array(v, dtype=np.float64) for k, v in p.items()}
    x, u_des = x.copy(), u_des.copy()
    if target == "x":
        x[where % x.size] = poison
    elif target == "u_des":
        u_des[where % u_des.size] = poison
    elif target == "param":  # the drift matrix: every filter kind uses f
        p["A"].flat[where % p["A"].size] = poison
    elif target == "h":
        p["h_bias"] = np.float64(poison)
    return p, x, u_des


def barrier_margins(filt, x, u, p):
    """``∇h·(f + g u) + α(h)`` of each constraint at ``(x, u)``, computed here from the definitions."""
    sys = filt.system
    xdot = sys.f(x, p) + sys.g(x, p) @ u
    return np.array([float(jax.grad(c.h)(x, p) @ xdot + c.strengthen(c.h(x, p))) for c in filt.constraints])


def check_decision(filt, kind, x, u_des, p, target, poison, u, status, h):
    lo, hi = filt.system.control_lower, filt.system.control_upper
    u = np.asarray(u)
    assert np.all(np.isfinite(u)), f"non-finite action {u}"
    assert np.all(u >= lo) and np.all(u <= hi), f"action {u} outside the bounds [{lo}, {hi}]"
    poisoned = target not in ("none", "sim") and not np.isfinite(poison)
    if poisoned:
        assert status != "ok", f"{target} poisoned with {poison} but the decision reports ok (u={u})"
    ok = status == "ok"
    assert not ok or np.all(np.isfinite(np.asarray(h))), f"ok with non-finite constraint values {h}"
    if kind.startswith("explicit_asif"):  # an ok answer satisfies every barrier row, checked here
        margins = barrier_margins(filt, jnp.asarray(x), jnp.asarray(u), p) if ok else np.zeros(0)
        assert np.all(margins >= -1e-6 * (1.0 + np.abs(margins))), f"ok, but a barrier row is violated: {margins}"
    outside = not np.array_equal(np.clip(np.where(np.isfinite(u_des), u_des, 0.0), lo, hi), u_des)
    assert not (outside and np.array_equal(u, u_des)), "a command outside the bounds was passed as given"
    return status


def assert_exercised(seen: list[str]) -> None:
    """The implications above were tested, not vacuous: some decisions were ok, some refused."""
    assert seen.count("ok") >= 3, seen
    assert len(seen) - seen.count("ok") >= 3, seen


@pytest.mark.parametrize("kind,n,m", CASES, ids=[f"{k}-{n}x{m}" for k, n, m in CASES])
def test_functional_step_fails_closed(kind, n, m):
    filt, step = filter_and_step(kind, n, m)
    seen: list[str] = []

    @settings(settings.get_profile(PROFILE))
    @given(problems(n, m))
    def prop(problem):
        p, x, u_des, target, poison, where = problem
        p, x, u_des = inject(p, x, u_des, "none" if target == "sim" else target, poison, where)
        u, _, info = step(filt.init(), jnp.asarray(x), jnp.asarray(u_des), p)
        status = rta.status.STATUS_NAMES[int(info.status)]
        seen.append(check_decision(filt, kind, x, u_des, p, target, poison, u, status, info.h))
        invalid = target in ("x", "u_des") and not np.isfinite(poison)
        assert (status == "invalid_input") == invalid, (target, poison, status)
        assert bool(info.fallback) == (status != "ok")

    prop()
    assert_exercised(seen)


def test_object_form_with_a_lying_simulator_fails_closed():
    filt = build("implicit_asif_external", 2, 1)
    seen: list[str] = []

    @settings(settings.get_profile(PROFILE))
    @given(problems(2, 1))
    def prop(problem):
        p, x, u_des, target, poison, where = problem
        p, x, u_des = inject(p, x, u_des, target, poison, where)
        Poison.value = poison if target == "sim" else 0.0
        try:
            if target in ("x", "u_des") and not np.isfinite(poison):
                with pytest.raises(rta.InvalidInputError):
                    filt.filter(x, u_des, DT, p)
                return
            filt.reset()
            res = filt.filter(x, u_des, DT, p)
        finally:
            Poison.value = 0.0
        seen.append(check_decision(filt, "implicit_asif_external", x, u_des, p, target, poison, res.u, res.status,
                                   list(res.values.values())))
        assert (res.fallback is None) == (res.status == "ok")
        lied = target == "sim" and not np.isfinite(poison)
        assert not lied or res.trajectory == "model_fallback", "the simulator's non-finite trajectory was used"
        assert target != "none" or res.trajectory == "external", res.trajectory

    prop()
    assert_exercised(seen)
