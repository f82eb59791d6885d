"""Unrolled small reductions (rta_service.small): same values as jnp, and no reduce ops left in the program."""

import re

import numpy as np
import pytest

import rta_service._x64  # noqa: F401
import jax
import jax.numpy as jnp

from rta_service import small
from rta_service.small import unroll_small_reductions


def _reduce_lines(fn, *args) -> list[str]:
    """The reduce instructions of XLA's optimised program for ``fn``."""
    return [line for line in jax.jit(fn).lower(*args).compile().as_text().splitlines() if " reduce(" in line]


def _reduce_ops(fn, *args) -> int:
    return len(_reduce_lines(fn, *args))


SIZES = [1, 2, 3, 7, 16, small.UNROLL_LIMIT, small.UNROLL_LIMIT + 1, 50]


@pytest.mark.parametrize("n", SIZES)
def test_vector_reductions_match_jnp(n):
    rng = np.random.default_rng(n)
    v = rng.normal(size=n)
    M = rng.normal(size=(4, n))
    r = rng.normal(size=4)
    np.testing.assert_allclose(small.sum_(v), np.sum(v), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(small.dot(v, v), v @ v, rtol=1e-13)
    np.testing.assert_allclose(small.matvec(M, v), M @ v, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(small.vecmat(r, M), r @ M, rtol=1e-12, atol=1e-13)
    for flags in (v > 0, np.ones(n, bool), np.zeros(n, bool)):
        assert bool(small.all_(flags)) == bool(np.all(flags))
        assert bool(small.any_(flags)) == bool(np.any(flags))
    assert int(small.argmin(v)) == int(np.argmin(v))


def test_argmin_ties_and_nan_follow_jnp():
    cases = [
        [3.0, 1.0, 1.0, 2.0],  # tie: the first
        [np.inf, np.inf, np.inf],  # all +inf: index 0
        [2.0, np.nan, 0.0, np.nan],  # NaN counts as smallest: the first NaN
        [np.nan, 1.0],
        [5.0, 4.0, 3.0, 2.0, 1.0, 0.0, -1.0],  # odd length, last wins
        [-np.inf, 0.0, -np.inf],
    ]
    for c in cases:
        v = jnp.asarray(c)
        assert int(small.argmin(v)) == int(jnp.argmin(v)), c


def test_all_finite_and_matrix_folds():
    A = np.ones((10, 3))
    assert bool(small.all_finite(A, np.zeros(3), np.zeros(0)))
    A[7, 2] = np.nan
    assert not bool(small.all_finite(np.zeros(3), A))
    assert not bool(small.all_finite(np.array([1.0, np.inf])))
    assert bool(small.all_finite())
    big = np.ones((40, 40))
    big[39, 39] = np.inf
    assert not bool(small.all_(np.isfinite(big)))  # falls back to jnp.all past the limit


def test_helpers_compile_without_reduce_ops():
    x = np.arange(16.0)
    assert _reduce_ops(lambda v: jnp.stack([small.sum_(v), small.dot(v, v)]), x) == 0
    assert _reduce_ops(lambda v: small.all_(v > 3) | small.any_(v < 0), x) == 0
    assert _reduce_ops(small.argmin, x) == 0
    assert _reduce_ops(lambda v: jnp.all(v > 3), x) == 1  # the check above can see a reduce


def user_function(x, M):
    """Plain-JAX user code: vector dots, a norm (a nested jit), matrix products, reductions, a loop, a cond."""
    d = x[:3] - jnp.array([1.0, 2.0, 3.0])
    r = jnp.sqrt(d @ d + 1e-5)
    speed = jnp.linalg.norm(x[3:])
    loop = jax.lax.fori_loop(0, 3, lambda i, c: c + 0.1 * (x[3:] @ x[3:]), 0.0)
    branch = jax.lax.cond(x[0] > 0, lambda: jnp.max(x), lambda: jnp.min(x))
    return r + speed + loop + branch + jnp.sum(M @ x) + (x @ M.T).sum() + d @ x[3:] / r


def test_rewrite_keeps_values_gradients_and_transforms():
    rng = np.random.default_rng(0)
    M = rng.normal(size=(4, 6))
    vg = jax.value_and_grad(user_function)
    fast = unroll_small_reductions(vg)
    # the reference is the same user code jitted without the rewrite: run eagerly, its fori_loop and
    # cond are traced again on every call (about a second each on two loaded cores, 40 s for this test)
    ref, fast_jit = jax.jit(vg), jax.jit(fast)
    for x in rng.normal(size=(20, 6)):
        (v0, g0), (v1, g1) = ref(x, M), fast_jit(x, M)
        np.testing.assert_allclose(v1, v0, rtol=1e-12)
        np.testing.assert_allclose(g1, g0, rtol=1e-11, atol=1e-12)
    xs = rng.normal(size=(5, 6))
    batched = jax.jit(jax.vmap(fast, in_axes=(0, None)))(xs, M)[1]
    np.testing.assert_allclose(batched, jax.jit(jax.vmap(vg, in_axes=(0, None)))(xs, M)[1], rtol=1e-11)
    # differentiating the rewritten function still works (second derivatives of the user code)
    h0 = jax.jit(jax.hessian(user_function))(xs[0], M)
    h1 = jax.jit(jax.hessian(lambda x, M: unroll_small_reductions(user_function)(x, M)))(xs[0], M)
    np.testing.assert_allclose(h1, h0, rtol=1e-9, atol=1e-10)


def test_rewrite_removes_the_top_level_reduce_ops():
    M = np.ones((4, 6))
    x = np.linspace(-1.0, 1.0, 6)
    vg = jax.value_and_grad(user_function)
    before, after = _reduce_ops(vg, x, M), _reduce_lines(unroll_small_reductions(vg), x, M)
    assert before >= 9
    # what stays is inside the cond's branches (max/min and their gradients), which run as traced
    assert len(after) == 4 and all("/cond/branch_" in line for line in after), after


def test_rewrite_leaves_large_contractions_alone():
    A = np.random.default_rng(1).normal(size=(64, 64))
    f = unroll_small_reductions(lambda x: jnp.sum(A @ x))
    x = np.ones(64)
    np.testing.assert_allclose(f(x), np.sum(A @ x), rtol=1e-12)
    assert " dot(" in jax.jit(f).lower(x).compile().as_text()


def test_rewrite_keeps_pytrees_and_integer_dots():
    def fn(tree, k):
        return {"s": tree["a"] @ tree["b"], "i": k @ k, "pair": (jnp.sum(tree["a"]), k)}

    tree = {"a": np.arange(3.0), "b": np.ones(3)}
    k = np.arange(4)
    out = unroll_small_reductions(fn)(tree, k)
    assert set(out) == {"s", "i", "pair"}
    assert float(out["s"]) == 3.0 and int(out["i"]) == 14 and float(out["pair"][0]) == 3.0
    assert out["i"].dtype == jnp.asarray(k @ k).dtype


def test_filter_object_form_program_has_no_reduce_ops():
    """The compiled program behind ``rta.filter`` (user constraints, QP, checks) holds no reduce op."""
    import rta_service as rta

    sys = rta.LinearSystem(np.block([[np.zeros((3, 3)), np.eye(3)], [np.zeros((3, 6))]]),
                           np.vstack([np.zeros((3, 3)), np.eye(3)]), u_min=-1.0, u_max=1.0)

    def keep_out(x, p):
        d = x[:3] - jnp.array([5.0, 0.0, 0.0])
        r = jnp.sqrt(d @ d + 1e-6)
        return jnp.sqrt(2.0 * 0.8 * jnp.maximum(r - 1.0, 0.0) + 1e-9) + d @ x[3:] / r

    cons = [rta.Constraint("keep_out", keep_out, alpha=(0.5, 0.1)),
            rta.Constraint("speed", lambda x, p: 4.0 - jnp.linalg.norm(x[3:]) ** 2, alpha=1.0)]
    f = rta.ExplicitASIF(sys, cons)
    x, u = np.array([0.0, 0.1, 0.0, 1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])
    f.filter(x, u, 0.1)
    inputs = np.concatenate([f._flat, x, u, [0.1]])  # [state, x, u_des, dt]
    assert _reduce_ops(f._packed_step(), inputs, f._device_params()) == 0
    plain = jax.jit(lambda inputs, p: jnp.concatenate(f.step(f.init(), inputs[-10:-4], inputs[-4:-1], 0.1, p)[:1]))
    assert _reduce_ops(plain, inputs, f._device_params()) > 0  # the functional step, not rewritten, has them


def test_rewrite_passes_through_solves_custom_derivatives_and_batched_contractions():
    """Primitives the rewrite does not touch (custom_jvp, linear solves, while loops, batched einsum) still run."""

    def fn(x, M):
        y = jnp.linalg.solve(M @ M.T + jnp.eye(3), x[:3])  # custom_linear_solve / LU inside
        soft = jnp.sum(jax.nn.softplus(x))  # a custom_jvp rule
        relu = jnp.max(jax.nn.relu(x), axis=0, keepdims=True)[0]
        batched = jnp.einsum("bi,bi->b", x.reshape(2, 3), x.reshape(2, 3)).sum()  # batch dims: left as a dot
        loop = jax.lax.while_loop(lambda c: c[0] < 3, lambda c: (c[0] + 1, c[1] + jnp.mean(x)), (0, 0.0))[1]
        return y @ y + soft + relu + batched + loop

    rng = np.random.default_rng(3)
    M = rng.normal(size=(3, 3))
    both = lambda x, M: (fn(x, M), jax.jacfwd(fn)(x, M))  # noqa: E731  (forward mode: the while loop)
    ref, fast = jax.jit(both), jax.jit(unroll_small_reductions(both))  # compiled once, not traced per point
    for x in rng.normal(size=(5, 6)):
        (v0, g0), (v1, g1) = ref(x, M), fast(x, M)
        np.testing.assert_allclose(v1, v0, rtol=1e-12)
        np.testing.assert_allclose(g1, g0, rtol=1e-10, atol=1e-12)
