import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import rta_service as rta


def test_dimensions_are_inferred(di):
    assert (di.n, di.m) == (2, 1)
    np.testing.assert_array_equal(di.control_lower, [-1.0])
    np.testing.assert_array_equal(di.control_upper, [1.0])


def test_dimension_inference_for_a_larger_state():
    A = np.kron(np.eye(5), np.array([[0.0, 1.0], [0.0, 0.0]]))
    s = rta.ControlAffineSystem(lambda x, p: jnp.asarray(A) @ x, lambda x, p: jnp.zeros((10, 3)))
    assert (s.n, s.m) == (10, 3)
    assert np.all(np.isinf(s.control_upper))


def test_bad_bounds_and_shapes_are_rejected():
    f = lambda x, p: jnp.array([x[1], 0.0])  # noqa: E731
    g = lambda x, p: jnp.array([[0.0], [1.0]])  # noqa: E731
    with pytest.raises(ValueError, match="u_min must not exceed u_max"):
        rta.ControlAffineSystem(f, g, u_min=1.0, u_max=-1.0)
    with pytest.raises(ValueError, match="u_max has 2 entries"):
        rta.ControlAffineSystem(f, g, u_max=[1.0, 2.0])
    with pytest.raises(ValueError, match="must be square"):
        rta.LinearSystem(np.zeros((2, 3)), np.zeros((2, 1)))


def test_linear_system_step_is_the_exact_discretisation():
    n_orb = 0.001027
    A = np.zeros((6, 6))
    A[0:3, 3:6] = np.eye(3)
    A[3, 0], A[3, 4], A[4, 3], A[5, 2] = 3 * n_orb**2, 2 * n_orb, -2 * n_orb, -(n_orb**2)
    B = np.vstack([np.zeros((3, 3)), np.eye(3) / 12.0])
    sys = rta.LinearSystem(A, B, u_min=-1, u_max=1)
    M = np.zeros((9, 9))
    M[:6, :6], M[:6, 6:] = A, B
    E = scipy.linalg.expm(M * 1.0)
    x = np.array([100.0, -50.0, 20.0, 0.5, -0.2, 0.1])
    u = np.array([0.3, -0.7, 1.0])
    np.testing.assert_allclose(sys.step(x, u, 1.0), E[:6, :6] @ x + E[:6, 6:] @ u, rtol=1e-13, atol=1e-12)
    # traced dt (inside jit) goes through the in-graph exponential and agrees
    np.testing.assert_allclose(jax.jit(sys.step)(x, u, 1.0), E[:6, :6] @ x + E[:6, 6:] @ u, rtol=1e-11, atol=1e-10)


def test_rk4_matches_the_exact_solution(di):
    x, u = np.array([1.0, 2.0]), np.array([-0.5])
    exact = np.array([1.0 + 2.0 * 0.7 - 0.25 * 0.49, 2.0 - 0.35])
    np.testing.assert_allclose(di.step(x, u, 0.7), exact, rtol=1e-14)
    pend = rta.ControlAffineSystem(lambda x, p: jnp.array([x[1], -jnp.sin(x[0])]), lambda x, p: jnp.array([[0.0], [1.0]]), substeps=50)
    coarse = rta.RK4Propagator(pend, substeps=5).step(np.array([1.0, 0.0]), np.zeros(1), 1.0)
    fine = pend.step(np.array([1.0, 0.0]), np.zeros(1), 1.0)
    assert np.max(np.abs(coarse - fine)) < 1e-5


def test_params_are_traced_not_baked_in():
    s = rta.ControlAffineSystem(
        lambda x, p: jnp.array([x[1], -p["k"] * x[0]]), lambda x, p: jnp.array([[0.0], [1.0]]), params={"k": 1.0}
    )
    traces = []

    @jax.jit
    def run(x, p):
        traces.append(1)
        return s.step(x, jnp.zeros(1), 0.1, p)

    a = run(jnp.array([1.0, 0.0]), {"k": 1.0})
    b = run(jnp.array([1.0, 0.0]), {"k": 4.0})
    assert len(traces) == 1
    assert not np.allclose(a, b)


def test_rollout_shapes_and_vmap(di):
    brake = rta.BackupController.stateless(lambda x, p: jnp.array([-1.0]))
    traj = di.rollout(jnp.array([0.0, 2.0]), brake, (), 20, 0.1)
    assert traj.xs.shape == (21, 2) and traj.us.shape == (20, 1)
    np.testing.assert_allclose(traj.xs[0], [0.0, 2.0])
    np.testing.assert_allclose(traj.xs[-1], [0.0 + 2.0 * 2.0 - 0.5 * 4.0, 0.0], atol=1e-12)
    many = jax.vmap(lambda x0: di.rollout(x0, brake, (), 20, 0.1).xs[-1])(jnp.array([[0.0, 2.0], [1.0, 1.0]]))
    assert many.shape == (2, 2)


def test_stateful_backup_rollout_carries_controller_state(di):
    # integral action: c accumulates the velocity error
    integ = rta.BackupController(lambda x, c, p: (jnp.array([-0.5 * x[1] - 0.1 * c]), c + x[1]), init=jnp.array(0.0))
    traj = jax.jit(lambda x0: di.rollout(x0, integ, integ.initial_state(), 10, 0.1))(jnp.array([0.0, 1.0]))
    assert traj.cs.shape == (11,)
    assert traj.cs[0] == 0.0 and traj.cs[-1] > 0.0


def test_exact_discretisation_first_requested_inside_a_trace():
    s = rta.LinearSystem([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]])
    x = jax.jit(lambda x: s.step(x, jnp.ones(1), 0.1))(jnp.zeros(2))
    np.testing.assert_allclose(x, [0.005, 0.1], rtol=1e-12)


def test_the_stepping_modules_sit_below_the_models_and_propagators():
    """system and propagators share Trajectory and the stepping through modules that import neither
    (no import circle between them, no imports inside functions to hide one)."""
    import ast
    from pathlib import Path

    import rta_service
    from rta_service import propagators, stepping, system, zoh

    def imported(path):
        tree = ast.parse(Path(path).read_text())
        top, inner = set(), set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module:
                (top if node in tree.body else inner).add(node.module)
            elif isinstance(node, ast.Import):
                (top if node in tree.body else inner).update(a.name for a in node.names)
        return top, inner

    ours = {"rta_service.system", "rta_service.propagators", "rta_service.stepping", "rta_service.zoh"}
    for mod in (stepping, zoh):
        top, inner = imported(mod.__file__)
        assert not (top | inner) & ours, mod.__name__
    assert not imported(system.__file__)[0] & {"rta_service.propagators"}
    for mod in (system, propagators):
        assert not imported(mod.__file__)[1] & ours, f"{mod.__name__} imports inside a function"
    # the names others import keep their meaning
    assert rta_service.Trajectory is propagators.Trajectory is system.Trajectory is stepping.Trajectory
    assert system.rk4_step is propagators.rk4_step is stepping.rk4_step


def test_one_exponential_for_a_fixed_and_a_traced_dt():
    """The table (a number dt) and the in-graph exponential (a traced dt) are one computation."""
    from rta_service.zoh import zoh_exponential

    A = np.array([[-0.3, 2.0, 0.1], [-1.0, -0.2, 0.0], [0.5, 0.0, -4.0]])
    B = np.array([[1.0, 0.0], [0.0, 1.0], [0.3, -0.2]])
    s = rta.LinearSystem(A, B)
    for dt in (0.1, 2.5):
        Ad, Bd = s.discretize(dt)
        eager = zoh_exponential(A, B, dt)
        np.testing.assert_array_equal(Ad, eager[0])
        np.testing.assert_array_equal(Bd, eager[1])
        M = np.zeros((5, 5))
        M[:3, :3], M[:3, 3:] = A, B
        np.testing.assert_allclose(np.hstack([Ad, Bd]), scipy.linalg.expm(M * dt)[:3], rtol=1e-9, atol=1e-11)


def test_a_user_jit_with_a_traced_dt_takes_the_series_only_where_it_is_exact():
    """Outside the object form nothing checks the series' range: a nilpotent A (exact for every dt) gets the
    series, any other A the exponential; both equal the fixed-dt table."""
    import jax
    import jax.numpy as jnp

    integrator = rta.LinearSystem(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]))
    damped = rta.LinearSystem(np.array([[0.0, 1.0], [-2.0, -0.3]]), np.array([[0.0], [1.0]]))
    x, u = jnp.array([0.3, -1.2]), jnp.array([0.7])
    for system, expm_expected in ((integrator, False), (damped, True)):
        step = lambda dt, s=system: s.step(x, u, dt)  # noqa: E731
        jaxpr = str(jax.make_jaxpr(step)(0.1))
        assert ("_calc_P_Q" in jaxpr) is expm_expected, system.A  # jax.scipy.linalg.expm's Padé step
        for dt in (0.1, 3.0, 40.0):
            np.testing.assert_allclose(jax.jit(step)(dt), system.step(x, u, dt), rtol=1e-12, atol=1e-12)
