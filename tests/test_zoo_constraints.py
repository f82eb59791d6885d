"""Every constraint of every zoo scenario against an independent computation.

The reference h, φ and α below are written from the paper's table
(/work/shared/reference/inspection-scenario.md), docs/zoo.md and the zoo's
docstrings, over the *canonical* full state (no deputy-first reordering), and
never call the zoo's own functions. For every filter kind each scenario builds,
at random states: the reported h (``values``) and φ equal the reference, and each
constraint's QP row equals the row built from the reference h:
``a = ∇h·g``, ``b = −(∇h·f + α(h))`` with the constraint's declared α (the
inspection's custom rows: the shared-responsibility half for deputy pairs, and
the continuous row tightened by the sampled-data row for speed and velocity).
"""

from __future__ import annotations

import ast
import inspect
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rta_service.zoo import get_scenario

TOL = dict(rtol=1e-7, atol=1e-7)

# -- constants, from the reference text --------------------------------------------
n, MASS, UMAX = 0.001027, 12.0, 1.0
R_MAX, V_LIM, V0, V1 = 1000.0, 2.0, 0.2, 4 * 0.001027
AMAX = UMAX / MASS - 3 * n**2 * R_MAX - 2 * n * min(V_LIM, V0 + V1 * R_MAX)  # ≈ 0.0760611
THETA_S = np.pi / 6
# the table's α (c1, c3)
ALPHA = {"chief_collision": (0.01, 0.001), "deputy_collision": (0.01, 0.001), "dynamic_speed": (0.1, 0.1),
         "sun_avoidance": (0.001, 0.0001), "velocity": (0.1, 0.01)}


def poly(c):
    c1, c3 = c
    return lambda h: c1 * h + c3 * h**3


def declared_alpha(c):
    """The constraint's declared α as (c1, c3) (a pair or a PolynomialAlpha)."""
    a = c.alpha
    if isinstance(a, tuple):
        return float(a[0]), float(a[1])
    if isinstance(a, (int, float)):
        return float(a), 0.0
    return float(a.c1), float(a.c3)


def ssqrt(z):
    return jnp.sign(z) * jnp.sqrt(jnp.abs(z))


def smooth_norm(v):
    return jnp.sqrt(v @ v + 1e-5)


def cwh_A(dim=3):
    A = np.zeros((2 * dim, 2 * dim))
    A[:dim, dim:] = np.eye(dim)
    A[dim, 0] = 3 * n**2
    A[dim, dim + 1] = 2 * n
    A[dim + 1, dim] = -2 * n
    if dim == 3:
        A[5, 2] = -(n**2)
    return A


A1 = cwh_A(3)


# -- inspection: the reference functions over the canonical full state ---------------
def own(x, i):
    return x[6 * i: 6 * i + 3], x[6 * i + 3: 6 * i + 6]


def chief_h(x, i):
    p, v = own(x, i)
    r = jnp.linalg.norm(p)
    return ssqrt(2 * AMAX * (r - 10.0)) + p @ v / r


def chief_phi(x, i):
    return jnp.linalg.norm(own(x, i)[0]) - 10.0


def pair_h(x, i, j):
    (pi, vi), (pj, vj) = own(x, i), own(x, j)
    dp, dv = pi - pj, vi - vj
    d = jnp.linalg.norm(dp)
    return ssqrt(4 * AMAX * (d - 10.0)) + dp @ dv / d


def pair_phi(x, i, j):
    return jnp.linalg.norm(own(x, i)[0] - own(x, j)[0]) - 10.0


def speed(x, i):
    p, v = own(x, i)
    return V0 + V1 * jnp.linalg.norm(p) - smooth_norm(v)


def sun_e(theta):
    return -jnp.array([jnp.cos(theta), jnp.sin(theta), 0.0])


def sun_beta(p, theta):
    return jnp.arccos(p @ sun_e(theta) / jnp.linalg.norm(p))


def sun_phi(x, i, N):
    return sun_beta(own(x, i)[0], x[6 * N]) - THETA_S


def cone_d(p, theta):
    gap = sun_beta(p, theta) - THETA_S
    r = jnp.linalg.norm(p)
    return jnp.where(gap < np.pi / 2, r * jnp.sin(gap), r)


def sun_h(x, i, N):
    p, v = own(x, i)
    theta = x[6 * N]
    # the distance's rate along the motion, the cone rotating with θ̇ = −n
    d, d_dot = jax.jvp(cone_d, (p, theta), (v, jnp.asarray(-n)))
    return ssqrt(2 * AMAX * d) + d_dot


def vel(x, i, k):
    return V_LIM**2 - own(x, i)[1][k] ** 2


def full_drift(x, N):
    X = x[: 6 * N].reshape(N, 6)
    return jnp.concatenate([(X @ A1.T).ravel(), jnp.array([-n])])


def full_g(i, N):
    G = np.zeros((6 * N + 1, 3))
    G[6 * i + 3: 6 * i + 6] = np.eye(3) / MASS
    return jnp.asarray(G)


def cbf_row(hfn, x, fx, gx, alpha):
    val, grad = jax.value_and_grad(hfn)(x)
    return grad @ gx, -(grad @ fx + alpha(val))


def zoh_bounds(p, v, dt=1.0):
    """docs/zoo.md "Sampled data": a0, a_b, ρ."""
    a0 = A1[3:, :3] @ p + A1[3:, 3:] @ v
    a_b = jnp.linalg.norm(a0) + np.sqrt(3.0) * UMAX / MASS + dt * (3 * n**2 * (jnp.linalg.norm(v) + 0.2 * dt) + 2 * n * 0.2)
    rho = 0.5 * dt**2 * (3 * n**2 * (jnp.linalg.norm(v) + dt * a_b) + 2 * n * a_b)
    return a0, a_b, rho


def inspection_reference(x, i, N, hocbf):
    """{name: (h, φ, a, b)} for deputy i at the canonical full state x."""
    x = jnp.asarray(x)
    fx, gx = full_drift(x, N), full_g(i, N)
    p, v = own(x, i)
    out = {}
    if hocbf:
        psi0 = lambda z: chief_phi(z, i)  # noqa: E731
        a1 = poly((0.01, 0.01))
        psi1 = lambda z: jax.grad(psi0)(z) @ full_drift(z, N) + a1(psi0(z))  # noqa: E731
        a, b = cbf_row(psi1, x, fx, gx, a1)
        out["chief_collision"] = (psi0(x), psi0(x), a, b)
    else:
        a, b = cbf_row(lambda z: chief_h(z, i), x, fx, gx, poly(ALPHA["chief_collision"]))
        out["chief_collision"] = (chief_h(x, i), chief_phi(x, i), a, b)
    dep_alpha = poly(ALPHA["deputy_collision"])
    for k in range(1, N):
        j = (i + k) % N
        h = pair_h(x, i, j)
        grad = jax.grad(lambda z: pair_h(z, i, j))(x)
        gi = grad[6 * i: 6 * i + 6]  # own block only; own drift, half the strengthening
        out[f"deputy_collision_{k}"] = (h, pair_phi(x, i, j), gi[3:] / MASS,
                                        -(gi @ (A1 @ x[6 * i: 6 * i + 6]) + 0.5 * dep_alpha(h)))
    # dynamic speed: continuous row, tightened by the sampled-data row (docs/zoo.md)
    a, b_cbf = cbf_row(lambda z: speed(z, i), x, fx, gx, poly(ALPHA["dynamic_speed"]))
    a0, a_b, rho = zoh_bounds(p, v)
    r, s, dt = jnp.linalg.norm(p), smooth_norm(v), 1.0
    C = jnp.maximum(V0 + V1 * (r + dt * p @ v / r) - 0.5 * dt**2 * V1 * a_b - rho, 0.0)
    b_dt = (v @ v + 2 * dt * v @ a0 + dt**2 * a_b**2 - C**2) / (2 * dt * s)
    out["dynamic_speed"] = (speed(x, i), speed(x, i), a, jnp.maximum(b_cbf, b_dt))
    a, b = cbf_row(lambda z: sun_h(z, i, N), x, fx, gx, poly(ALPHA["sun_avoidance"]))
    out["sun_avoidance"] = (sun_h(x, i, N), sun_phi(x, i, N), a, b)
    for k, axis in enumerate("xyz"):
        a, b_cbf = cbf_row(lambda z, k=k: vel(z, i, k), x, fx, gx, poly(ALPHA["velocity"]))
        vk = v[k]
        b_dt = 2 * jnp.abs(vk) * (jnp.abs(vk) + jnp.sign(vk) * dt * a0[k] - (V_LIM - rho)) / dt
        out[f"velocity_{axis}"] = (vel(x, i, k), vel(x, i, k), a, jnp.maximum(b_cbf, b_dt))
    return out


def inspection_states(N, rng, count):
    xs = []
    for _ in range(count):
        d = rng.normal(size=(N, 3))
        pos = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(15, 1000, size=(N, 1))
        velo = rng.uniform(-2.5, 2.5, size=(N, 3))
        xs.append(np.concatenate([np.concatenate([pos, velo], axis=1).ravel(), [rng.uniform(0, 2 * np.pi)]]))
    x = get_scenario("inspection").initial_state()  # the state: deputy 1 at v = (2.5, 0, 0)
    x[3:6] = [2.5, 0.0, 0.0]
    xs.append(x)
    return xs


def _rta_x(f, x):
    x = jnp.asarray(x, jnp.float64)
    return x if f.rta_state is None else jnp.asarray(f.rta_state(x, f.params), jnp.float64)


def check_filter(f, x, ref, u_des):
    """Reported h/φ, every constraint's row, and (explicit ASIF) the QP's rows, against ``ref``."""
    res = f.filter(np.asarray(x), np.asarray(u_des), 1.0)
    assert set(res.values) == set(ref) == set(f.constraint_names)
    z = _rta_x(f, x)
    rows = None
    if hasattr(f, "barrier_rows"):
        A, b, _, _ = f.barrier_rows(f.init(), z, f.params)
        rows = {name: (A[k], b[k]) for k, name in enumerate(f.constraint_names)}
    for c in f.constraints:
        h, phi, a_ref, b_ref = (np.asarray(v) for v in ref[c.name])
        np.testing.assert_allclose(res.values[c.name], h, **TOL, err_msg=f"h of {c.name}")
        np.testing.assert_allclose(res.phi[c.name], phi, **TOL, err_msg=f"φ of {c.name}")
        a, b = c.barrier_row(f.system, z, f.params)
        np.testing.assert_allclose(np.asarray(a), a_ref, **TOL, err_msg=f"row a of {c.name}")
        np.testing.assert_allclose(float(b), b_ref, **TOL, err_msg=f"row b of {c.name}")
        if rows is not None:
            np.testing.assert_allclose(np.asarray(rows[c.name][0]), a_ref, **TOL, err_msg=f"QP row a of {c.name}")
            np.testing.assert_allclose(float(rows[c.name][1]), b_ref, **TOL, err_msg=f"QP row b of {c.name}")


@pytest.mark.parametrize("hocbf", [False, True])
def test_inspection_constraints_match_reference(hocbf):
    N = 5
    sc = get_scenario("inspection", hocbf=hocbf)
    rng = np.random.default_rng(13 + hocbf)
    xs = inspection_states(N, rng, 3)
    for i in (0, 2):
        f = sc.make_filter(sc.agents[i], "explicit_asif")
        for c in f.constraints:  # the declared α is the table's
            fam = "deputy_collision" if c.name.startswith("deputy_collision") else c.name.split("_")[0] if c.name.startswith("velocity") else c.name
            expect = (0.01, 0.01) if hocbf and c.name == "chief_collision" else ALPHA[fam]
            assert declared_alpha(c) == pytest.approx(expect), c.name
        for x in xs:
            check_filter(f, x, inspection_reference(x, i, N, hocbf), np.zeros(3))


def test_inspection_velocity_barrier_reports_its_own_axis():
    """At v = (2.5, 0, 0) velocity_x is violated (h = 4 − 6.25), not reported as z's 4.0."""
    sc = get_scenario("inspection")
    x = sc.initial_state()
    x[3:6] = [2.5, 0.0, 0.0]
    r = sc.make_filter("deputy1").filter(x, np.zeros(3), 1.0)
    assert r.values["velocity_x"] == pytest.approx(4.0 - 2.5**2)
    assert r.values["velocity_y"] == pytest.approx(4.0)
    assert r.values["velocity_z"] == pytest.approx(4.0)
    x[3:6] = [0.0, 1.5, -1.0]
    r = sc.make_filter("deputy1").filter(x, np.zeros(3), 1.0)
    np.testing.assert_allclose([r.values[f"velocity_{a}"] for a in "xyz"], [4.0, 4.0 - 2.25, 3.0], atol=1e-12)


# -- docking ------------------------------------------------------------------------
DOCK_V0, DOCK_V1, DOCK_VLIM, DOCK_MARGIN = 0.2, 2 * n, 2.0, 0.05


def docking_reference(x, dim, implicit, alphas):
    x = jnp.asarray(x)
    A = jnp.asarray(cwh_A(dim))
    gx = jnp.asarray(np.vstack([np.zeros((dim, dim)), np.eye(dim) / MASS]))
    fx = A @ x

    def speed_phi(z):
        return DOCK_V0 + DOCK_V1 * jnp.linalg.norm(z[:dim]) - smooth_norm(z[dim:])

    phis = {"speed_limit": speed_phi}
    for k, a in enumerate("xyz"[:dim]):
        phis[f"velocity_{a}"] = lambda z, k=k: DOCK_VLIM**2 - z[dim + k] ** 2
    hs = {}
    for name, phi in phis.items():
        if implicit:  # the allowable set, tightened by 0.2·margin
            hs[name] = lambda z, phi=phi: phi(z) - 0.2 * DOCK_MARGIN
        elif name == "speed_limit":  # explicit: the margin against sampling
            hs[name] = lambda z, phi=phi: phi(z) - DOCK_MARGIN
        else:
            hs[name] = phi
    out = {}
    for name in phis:
        a, b = cbf_row(hs[name], x, fx, gx, poly(alphas[name]))
        out[name] = (hs[name](x), phis[name](x), a, b)
    return out


def docking_states(dim, rng, count):
    return [np.concatenate([rng.uniform(-1000, 1000, dim), rng.uniform(-2.5, 2.5, dim)]) for _ in range(count)]


KINDS4 = ("explicit_asif", "explicit_simplex", "implicit_asif", "implicit_simplex")


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("kind", KINDS4)
def test_docking_constraints_match_reference(dim, kind):
    sc = get_scenario(f"docking-{dim}d")
    assert set(sc.kinds) == set(KINDS4)
    f = sc.make_filter("deputy", kind)
    implicit = kind.startswith("implicit")
    alphas = {c.name: declared_alpha(c) for c in f.constraints}
    assert set(alphas.values()) == {(0.5, 0.0) if implicit else (0.05, 0.1)}
    for x in docking_states(dim, np.random.default_rng(dim), 3):
        check_filter(f, x, docking_reference(x, dim, implicit, alphas), np.zeros(dim))


# -- integrators ----------------------------------------------------------------------
WALL, A_BRAKE, WALL_MARGIN = 5.0, 0.5, 0.01


def integrator_reference(x, dim, implicit, alphas):
    x = jnp.asarray(x)
    fx = jnp.concatenate([x[dim:], jnp.zeros(dim)])
    gx = jnp.asarray(np.vstack([np.zeros((dim, dim)), np.eye(dim)]))
    out = {}
    for k, axis in enumerate("xyz"[:dim]):
        for side, s in (("upper", 1.0), ("lower", -1.0)):
            name = f"wall_{axis}_{side}"
            phi = lambda z, k=k, s=s: WALL - s * z[k]  # noqa: E731
            if implicit:
                h = phi
            else:  # still able to stop (braking at a = 0.5) before the wall, 0.01 short of it
                h = lambda z, k=k, s=s: ssqrt(2 * A_BRAKE * (WALL - WALL_MARGIN - s * z[k])) - s * z[dim + k]  # noqa: E731
            a, b = cbf_row(h, x, fx, gx, poly(alphas[name]))
            out[name] = (h(x), phi(x), a, b)
    return out


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("kind", KINDS4)
def test_integrator_constraints_match_reference(dim, kind):
    sc = get_scenario(f"integrator-{dim}d")
    assert set(sc.kinds) == set(KINDS4)
    f = sc.make_filter("agent", kind)
    implicit = kind.startswith("implicit")
    alphas = {c.name: declared_alpha(c) for c in f.constraints}
    assert set(alphas.values()) == {(5.0, 0.0) if implicit else (1.0, 0.0)}
    rng = np.random.default_rng(10 + dim)
    for _ in range(3):
        x = np.concatenate([rng.uniform(-4.9, 4.9, dim), rng.uniform(-3, 3, dim)])
        check_filter(f, x, integrator_reference(x, dim, implicit, alphas), np.zeros(dim))


# -- no closures in loops (issue 14 item 1) ----------------------------------------------
ZOO = pathlib.Path(inspect.getfile(get_scenario)).parent


def _loop_closures(tree):
    """Functions/lambdas defined inside a for/while loop or a comprehension of a module."""
    hits = []

    def visit(node, in_loop):
        for child in ast.iter_child_nodes(node):
            loop = in_loop or isinstance(child, (ast.For, ast.While, ast.ListComp, ast.SetComp, ast.DictComp, ast.GeneratorExp))
            if in_loop and isinstance(child, (ast.FunctionDef, ast.Lambda)):
                hits.append(child.lineno)
            # a function body is a new scope: loops outside it do not bind its free variables late
            visit(child, False if isinstance(child, (ast.FunctionDef, ast.Lambda)) else loop)

    visit(tree, False)
    return hits


def test_no_closures_defined_in_loops_in_the_zoo():
    found = {}
    for path in sorted(ZOO.glob("*.py")):
        hits = _loop_closures(ast.parse(path.read_text()))
        if hits:
            found[path.name] = hits
    assert found == {}, f"closures defined inside loops/comprehensions (use a module-level factory): {found}"
