"""Clohessy–Wiltshire spacecraft scenarios: the paper's N-deputy inspection and 2D/3D docking.

Everything here is user-level code over the public ``rta`` API: a system
(``rta.ControlAffineSystem`` / ``rta.LinearSystem``), constraints
(``rta.Constraint`` with h, φ and α), a backup controller, and a filter.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

import rta_service as rta
from rta_service.zoo.scenario import Scenario, axis_labels, snorm, sroot, standard_factory

MEAN_MOTION = 0.001027  # n [rad/s]
MASS = 12.0  # m [kg]
U_MAX = 1.0  # [N]


def cwh_matrices(dim: int = 3, n: float = MEAN_MOTION, m: float = MASS):
    """``(A, B)`` of the CWH equations; state ``[p, v]`` (2D: x, y; 3D: x, y, z)."""
    if dim == 3:
        A = np.zeros((6, 6))
        A[0:3, 3:6] = np.eye(3)
        A[3, 0], A[3, 4], A[4, 3], A[5, 2] = 3 * n**2, 2 * n, -2 * n, -(n**2)
        B = np.vstack([np.zeros((3, 3)), np.eye(3) / m])
    elif dim == 2:
        A = np.zeros((4, 4))
        A[0:2, 2:4] = np.eye(2)
        A[2, 0], A[2, 3], A[3, 2] = 3 * n**2, 2 * n, -2 * n
        B = np.vstack([np.zeros((2, 2)), np.eye(2) / m])
    else:
        raise ValueError(f"CWH dimension must be 2 or 3, got {dim}")
    return A, B


def cwh_system(dim: int = 3) -> rta.LinearSystem:
    """A single CWH spacecraft with exact zero-order-hold propagation and ``|u| ≤ 1 N``."""
    A, B = cwh_matrices(dim)
    return rta.LinearSystem(A, B, u_min=-U_MAX, u_max=U_MAX)


def lqr_gain(A, B, Q, R) -> np.ndarray:
    """Continuous-time LQR gain ``K`` (``u = −K x``)."""
    P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ P)


# -- the paper's inspection problem ---------------------------------------------
R_COLLIDE = 10.0  # chief radius + deputy radius [m]
V0, V1 = 0.2, 4 * MEAN_MOTION  # dynamic speed limit v0 + v1‖p‖
V_MAX = 2.0  # velocity limit per axis [m/s]
R_MAX = 1000.0
A_MAX = U_MAX / MASS - 3 * MEAN_MOTION**2 * R_MAX - 2 * MEAN_MOTION * min(V_MAX, V0 + V1 * R_MAX)
SUN_HALF_ANGLE = np.pi / 6
INSPECTION_X0 = np.array([
    [-726.02371369, 468.57059501, -276.955184],
    [-9.92771938, -642.69600232, -626.99606681],
    [733.01511413, -445.64516233, 133.1485955],
    [-841.26561104, 27.0420982, -3.48942661],
    [366.531211, -660.69545305, -325.17854097],
])
THETA_SUN0 = 1.36751792
T_SWITCH = 1250.0  # the primary turns to the sun side of the chief [s]


def deputy_first(x, p):
    """The RTA state of one deputy's filter: the full state reordered so that this deputy's
    6-vector comes first, the others cyclically after it, θ_sun last (``p['perm']``).

    Given to the filter as ``rta_state``, so the reordering happens once per decision; the
    constraints and the model below are written for this order and index it statically.
    """
    return x[p["perm"]]


def sun_vector(theta):
    return -jnp.array([jnp.cos(theta), jnp.sin(theta), 0.0])


def sun_angle(pos, theta):
    """Angle [rad] between the deputy position and the chief-to-sun vector."""
    e = sun_vector(theta)
    return jnp.arctan2(snorm(jnp.cross(pos, e), 1e-12), pos @ e)


def cone_distance(pos, theta):
    """Signed distance from ``pos`` to the 30° sun exclusion cone (negative inside)."""
    gap = sun_angle(pos, theta) - SUN_HALF_ANGLE
    r = snorm(pos, 1e-12)
    return jnp.where(gap < np.pi / 2, r * jnp.sin(gap), r)


def cone_distance_and_rate(pos, vel, theta, theta_dot):
    """``cone_distance`` and its time derivative along ``(vel, theta_dot)``, in closed form.

    With ``s = p·e`` and ``w = ‖p × e‖`` (the angle β to the sun vector has
    ``r·cos β = s``, ``r·sin β = w``): ``d = r·sin(β − θs) = w·cos θs − s·sin θs``
    while ``β − θs < 90°``, else ``d = r``. Equal to ``jax.jvp(cone_distance, ...)``
    (same smoothing), without differentiating through ``arctan2``: the barrier row
    then needs first-order autodiff only, which matters in the hot path.
    """
    e = sun_vector(theta)
    e_dot = theta_dot * jnp.array([jnp.sin(theta), -jnp.cos(theta), 0.0])
    c = jnp.cross(pos, e)
    w = snorm(c, 1e-12)
    r = snorm(pos, 1e-12)
    s, s_dot = pos @ e, vel @ e + pos @ e_dot
    w_dot = c @ (jnp.cross(vel, e) + jnp.cross(pos, e_dot)) / w
    cs, sn = np.cos(SUN_HALF_ANGLE), np.sin(SUN_HALF_ANGLE)
    inside_quarter = s * cs + w * sn > 0  # cos(β − θs) > 0
    d = jnp.where(inside_quarter, w * cs - s * sn, r)
    d_dot = jnp.where(inside_quarter, w_dot * cs - s_dot * sn, pos @ vel / r)
    return d, d_dot


SAMPLING_MARGIN = 0.0  # optional extra tightening of the chief/sun/speed/velocity h (0: the reference h)


def _zoh_bounds(z, dt):
    """Bounds over one zero-order-hold step from the own 6-state ``z`` (any admissible ``u``).

    ``a_b``: bound on the acceleration ``‖a‖ = ‖A21 p + A22 v + u/m‖`` (``‖u‖ ≤ √3·u_max`` in the
    box); ``rho``: bound on how far ``v(s)`` strays from the straight line ``v + s·a(0)`` for
    ``s ∈ [0, dt]``, ``½·dt²·sup‖ȧ‖`` with ``ȧ = A21 v + A22 a`` (``u`` is held):
    ``‖A21‖ = 3n²``, ``‖A22‖ = 2n``.
    """
    n = MEAN_MOTION
    p, v = z[:3], z[3:6]
    a0 = jnp.array([3 * n**2 * p[0] + 2 * n * v[1], -2 * n * v[0], -(n**2) * p[2]])
    # ‖a0(s) − a0(0)‖ ≤ s·(3n²‖v(s)‖ + 2n‖a(s)‖), with the generous ‖a‖ ≤ 0.2 m/s² inside the bound
    a_b = jnp.linalg.norm(a0) + np.sqrt(3.0) * U_MAX / MASS + dt * (3 * n**2 * (jnp.linalg.norm(v) + 0.2 * dt) + 2 * n * 0.2)
    adot_b = 3 * n**2 * (jnp.linalg.norm(v) + dt * a_b) + 2 * n * a_b
    return a0, a_b, 0.5 * dt**2 * adot_b


def _pair_h(zi, zj, a_max=A_MAX):
    """Deputy-pair h: ``sqrt(4·a_max·(‖Δp‖ − 10)) + Δp·Δv/‖Δp‖`` (both deputies brake)."""
    dp, dv = zi[:3] - zj[:3], zi[3:6] - zj[3:6]
    d = jnp.linalg.norm(dp)
    return sroot(4 * a_max * (d - R_COLLIDE)) + dp @ dv / d


def deputy_collision(k: int, alpha, a_max: float = A_MAX) -> rta.Constraint:
    """``deputy_collision_k``: collision with the k-th next deputy (cyclically), over the
    deputy-first state; its row is this deputy's half of ``ḣ + α(h) ≥ 0`` (see
    :func:`inspection_constraints`)."""
    A1j = jnp.asarray(cwh_matrices(3)[0])
    lo, hi = 6 * k, 6 * k + 6

    def h(x, p):
        return _pair_h(x[:6], x[lo:hi], a_max)

    def phi(x, p):
        return jnp.linalg.norm(x[:3] - x[lo : lo + 3]) - R_COLLIDE

    def row(x, p):
        zi, zj = x[:6], x[lo:hi]
        val, gi = jax.value_and_grad(_pair_h)(zi, zj, a_max)  # own block's gradient only
        return gi[3:6] / MASS, -(gi @ (A1j @ zi) + 0.5 * alpha(val))

    return rta.Constraint(f"deputy_collision_{k}", h, alpha=alpha, phi=phi, row=row)


def velocity_limit(k: int, alpha, margin: float = SAMPLING_MARGIN, dt: float = 1.0) -> rta.Constraint:
    """``velocity_<axis>``: ``φ = v_max² − v_k²`` of this deputy's own axis ``k`` (h: φ − margin);
    the row is the continuous CBF row tightened by the sampled-data row (docs/zoo.md)."""
    axis = "xyz"[k]

    def phi(x, p):
        return V_MAX**2 - x[3 + k] ** 2

    def h(x, p):
        return phi(x, p) - margin

    def row(x, p):
        vk = x[3 + k]
        a0, _, rho = _zoh_bounds(x, dt)
        e = jnp.zeros(3).at[k].set(1.0)
        # continuous CBF: ḣ = −2·v_k·(a0_k + u_k/m) ≥ −α(h)
        a = -2 * vk * e / MASS
        b_cbf = 2 * vk * a0[k] - alpha(h(x, p))
        # sampled data (exact up to rho, linear in u): σ·(v_k + dt·a_k(0)) ≤ V' = √(V² − margin) − rho
        sig, vlim = jnp.sign(vk), jnp.sqrt(V_MAX**2 - margin) - rho
        b_dt = 2 * jnp.abs(vk) * (jnp.abs(vk) + sig * dt * a0[k] - vlim) / dt
        return a, jnp.maximum(b_cbf, b_dt)

    return rta.Constraint(f"velocity_{axis}", h, alpha=alpha, phi=phi, row=row)


def inspection_constraints(N: int, hocbf: bool = False, margin: float = SAMPLING_MARGIN,
                           dt: float = 1.0, a_max: float = A_MAX) -> list[rta.Constraint]:
    """The ten (for N = 5) constraints of one deputy, over the reordered full state.

    h and φ are the reference forms of the table (``margin`` > 0 tightens them by a constant;
    0, the default, gives the reference h exactly). Three rows are custom (``row=``):

    - ``deputy_collision_k``: decentralised responsibility sharing (Wang, Ames & Egerstedt 2017).
      h is symmetric and already assumes both deputies brake (``4·a_max``); this deputy enforces
      only its own half, ``∇_{x_i}h·(A x_i + B u_i) + ½·α(h) ≥ 0``; the other deputy's filter
      enforces the mirror half, so together ``ḣ + α(h) ≥ 0`` whatever both do.
    - ``dynamic_speed`` and ``velocity_*``: the continuous CBF row, tightened (never loosened)
      by a sampled-data row that keeps φ ≥ 0 over the whole 1 s zero-order-hold step
      (derivation in docs/zoo.md, "Sampled data"). Both rows have the same direction in u,
      so one row with the larger right-hand side enforces both.
    """
    dep_alpha = rta.PolynomialAlpha(0.01, 0.001)
    speed_alpha = rta.PolynomialAlpha(0.1, 0.1)
    vel_alpha = rta.PolynomialAlpha(0.1, 0.01)

    def chief(x, p):
        z = x
        r = jnp.linalg.norm(z[:3])
        return sroot(2 * a_max * (r - R_COLLIDE - 20 * margin)) + z[:3] @ z[3:6] / r

    def chief_phi(x, p):
        return jnp.linalg.norm(x[:3]) - R_COLLIDE

    if hocbf:  # ψ0 = ‖p‖ − 10 with relative degree 2: the CBF chain is built by autodiff
        cs = [rta.Constraint("chief_collision", chief_phi, alpha=(0.01, 0.01), relative_degree=2)]
    else:
        cs = [rta.Constraint("chief_collision", chief, alpha=(0.01, 0.001), phi=chief_phi)]

    cs += [deputy_collision(k, dep_alpha, a_max) for k in range(1, N)]  # the k-th next deputy (cyclically)

    def speed(x, p):
        z = x
        return V0 + V1 * jnp.linalg.norm(z[:3]) - snorm(z[3:6])

    def speed_h(x, p):
        return speed(x, p) - margin

    def speed_row(x, p):
        z = x
        pos, v = z[:3], z[3:6]
        r, s = jnp.linalg.norm(pos), snorm(v)
        a0, a_b, rho = _zoh_bounds(z, dt)
        h = speed_h(x, p)
        # continuous CBF: ḣ = v1·p̂·v − v·(a0 + u/m)/s ≥ −α(h)
        a = -v / (s * MASS)
        b_cbf = -(V1 * pos @ v / r - v @ a0 / s + speed_alpha(h))
        # sampled data: ‖v + dt·a(0)‖² ≤ C², C = v0 + v1(r + dt·ṙ) − ½dt²·v1·a_b − rho − margin
        C = jnp.maximum(V0 + V1 * (r + dt * pos @ v / r) - 0.5 * dt**2 * V1 * a_b - rho - margin, 0.0)
        # ‖v‖² + 2dt·v·a0 + (2dt/m)·v·u + dt²·a_b² ≤ C²  ⇔  a·u ≥ b_dt (same a, divided by 2dt·s)
        b_dt = (v @ v + 2 * dt * v @ a0 + dt**2 * a_b**2 - C**2) / (2 * dt * s)
        return a, jnp.maximum(b_cbf, b_dt)

    cs.append(rta.Constraint("dynamic_speed", speed_h, alpha=speed_alpha, phi=speed, row=speed_row))

    def sun(x, p):
        z = x
        # distance to the rotating cone and its rate (the cone turns with θ̇ = −n)
        d, d_dot = cone_distance_and_rate(z[:3], z[3:6], z[-1], -MEAN_MOTION)
        return sroot(2 * a_max * (d - 200 * margin)) + d_dot

    def sun_phi(x, p):
        z = x
        return sun_angle(z[:3], z[-1]) - SUN_HALF_ANGLE

    cs.append(rta.Constraint("sun_avoidance", sun, alpha=(0.001, 0.0001), phi=sun_phi))
    cs += [velocity_limit(k, vel_alpha, margin, dt) for k in range(3)]  # one per own axis
    return cs


def inspection(deputies: int = 5, hocbf: bool = False, x0=None, steps: int = 2000,
               margin: float = SAMPLING_MARGIN, a_max: float | None = None,
               thrust_limit: float | None = None) -> Scenario:
    """The paper's multi-deputy inspection (explicit ASIF, one filter per deputy).

    ``a_max`` (default :data:`A_MAX`, derived from the thrust limit) is the braking acceleration the
    constraints assume; ``thrust_limit`` (default :data:`U_MAX`) the actuator's bound, applied to the
    system, the brake and the primary, while the constraints keep their ``a_max``. Either one changed alone
    is a user changing a bound without re-deriving the constraints: ``rta-service check`` finds it.
    """
    N = int(deputies)
    a_max = A_MAX if a_max is None else float(a_max)
    u_lim = U_MAX if thrust_limit is None else float(thrust_limit)
    if not (np.isfinite(a_max) and a_max > 0 and np.isfinite(u_lim) and u_lim > 0):
        raise ValueError(f"inspection: a_max and thrust_limit must be positive numbers, got {a_max!r}, {u_lim!r}")
    n_full = 6 * N + 1
    A1, B1 = cwh_matrices(3)
    A = scipy.linalg.block_diag(*([A1] * N), np.zeros((1, 1)))
    B = scipy.linalg.block_diag(*([B1] * N))
    B = np.vstack([B, np.zeros((1, 3 * N))])
    c = np.zeros(n_full)
    c[-1] = -MEAN_MOTION  # θ_sun drifts at −n
    if x0 is None:
        pos = _default_positions(N)
        x0 = np.concatenate([np.concatenate([pos, np.zeros((N, 3))], axis=1).ravel(), [THETA_SUN0]])
    x0 = np.asarray(x0, np.float64)

    params = []
    for i in range(N):
        order = [(i + k) % N for k in range(N)]
        perm = np.concatenate([np.arange(6 * j, 6 * j + 6) for j in order] + [[6 * N]])
        params.append({"perm": perm.astype(np.int32)})

    # The model in the deputy-first order: the same for every deputy (identical CWH blocks,
    # θ_sun last), with this deputy's thrust entering the first block.
    # f blockwise: the same ẋ = A x + c, but no (6N+1)² matrix in the compiled filter (see
    # rta.constraints.lie_derivative_g for why small buffers matter on the CPU).
    A1j, Gj = jnp.asarray(A1), jnp.asarray(B[:, :3])

    def drift(x, p):
        blocks = x[: 6 * N].reshape(N, 6) @ A1j.T
        return jnp.concatenate([blocks.ravel(), jnp.full(1, -MEAN_MOTION)])

    system = rta.ControlAffineSystem(
        f=drift, g=lambda x, p: Gj, u_min=-u_lim, u_max=u_lim, params=params[0], n=n_full
    )
    constraints = inspection_constraints(N, hocbf, margin, dt=1.0, a_max=a_max)

    # Used only when the QP is infeasible (the constraints are invariant one at a time, not
    # jointly): stop relative to the chief, cancelling the CWH drift of the own block.
    A21, A22 = jnp.asarray(A1[3:, :3]), jnp.asarray(A1[3:, 3:])

    def brake(x, p):
        z = x
        return jnp.clip(MASS * (-A21 @ z[:3] - A22 @ z[3:6] - 0.1 * z[3:6]), -u_lim, u_lim)

    # Joint infeasibility comes from deputy pairs (e.g. a deputy squeezed between two others):
    # the fallback keeps every chief/sun/speed/velocity row hard and makes only the deputy rows
    # soft (heavily weighted slack, so they are kept as far as the others allow), with the brake
    # as its desired action; the brake is the last resort if even that QP fails.
    relaxed = rta.ExplicitASIF(
        system, [dataclasses.replace(c, slack_weight=1e6) if c.name.startswith("deputy_collision") else c
                 for c in constraints],
        params=params[0], backup=rta.BackupController.stateless(brake, name="brake"),
    )

    def fallback(x, p):
        u, _, _ = relaxed.step(relaxed.init(), x, brake(x, p), 1.0, p)
        return u

    backup = rta.BackupController.stateless(fallback, name="relaxed_qp")

    def factory(kind, p, **opts):
        if kind != "explicit_asif":
            raise ValueError(f"inspection supports explicit_asif, not {kind!r}")
        opts.setdefault("backup", backup)
        return rta.ExplicitASIF(system, constraints, params=p, rta_state=deputy_first, **opts)

    K = lqr_gain(A1, B1, 0.05 * np.eye(6), 1000.0 * np.eye(3))
    r0 = np.linalg.norm(x0[: 6 * N].reshape(N, 6)[:, :3], axis=1)

    def primary(xp, x, t):
        X = x[: 6 * N].reshape(N, 6)
        th = x[6 * N]
        side = xp.stack([xp.cos(th), xp.sin(th), 0.0 * th])
        target = xp.concatenate([-r0[:, None] * side[None, :], xp.zeros((N, 3))], axis=1)
        target = xp.where(t < T_SWITCH, 0.0 * target, target)
        return xp.clip(-(X - target) @ K.T, -u_lim, u_lim)

    def sampler(rng, count):
        # positions uniform in the ball ‖p‖ ≤ r_max (a_max, hence every h, is derived for r ≤ r_max)
        d = rng.normal(size=(count, N, 3))
        pos = d / np.linalg.norm(d, axis=2, keepdims=True) * R_MAX * rng.uniform(size=(count, N, 1)) ** (1 / 3)
        vel = rng.uniform(-0.5, 0.5, size=(count, N, 3))
        th = rng.uniform(0, 2 * np.pi, size=(count, 1))
        return np.concatenate([np.concatenate([pos, vel], axis=2).reshape(count, -1), th], axis=1)

    agents = [f"deputy{i + 1}" for i in range(N)]
    blocks = [axis_labels(f"{a}.", 3) for a in agents]
    return Scenario(
        name="inspection", agents=agents, state_dim=n_full, control_dim=3,
        agent_slices={a: slice(6 * i, 6 * i + 6) for i, a in enumerate(agents)}, shared_slice=slice(6 * N, 6 * N + 1),
        dt=1.0, x0=x0, A=A, B=B, c=c, primary_fn=primary, filter_factory=factory, agent_params=params,
        steps=steps, kinds=("explicit_asif",), options={"deputies": N, "hocbf": hocbf, "margin": margin, "a_max": a_max, "thrust_limit": u_lim}, sampler=sampler,
        state_names=[n for names, _ in blocks for n in names] + ["theta_sun"],
        state_units=[u for _, units in blocks for u in units] + ["rad"],
        control_names=["Fx", "Fy", "Fz"], control_units=["N"] * 3,
    )


def _default_positions(N: int) -> np.ndarray:
    if N <= 5:
        return INSPECTION_X0[:N]
    rng = np.random.default_rng(N)  # more deputies: extra starts 600–900 m out, ≥ 100 m apart
    pos = list(INSPECTION_X0)
    while len(pos) < N:
        d = rng.normal(size=3)
        cand = d / np.linalg.norm(d) * rng.uniform(600, 900)
        if min(np.linalg.norm(cand - q) for q in pos) > 100:
            pos.append(cand)
    return np.asarray(pos)


# -- docking -----------------------------------------------------------------------
DOCK_V0, DOCK_V1 = 0.2, 2 * MEAN_MOTION  # speed limit v0 + v1‖p‖
DOCK_V_LIMIT = 2.0  # per-axis velocity limit [m/s]


def docking_velocity_limit(dim: int, k: int):
    """``h(x, p) = v_limit² − v_k²`` of axis ``k`` of a ``dim``-D docking state ``[p, v]``."""

    def h(x, p):
        return DOCK_V_LIMIT**2 - x[dim + k] ** 2

    return h


def tightened(fn, offset: float):
    """``h(x, p) = fn(x, p) − offset`` (an allowable set shrunk by a constant)."""

    def h(x, p):
        return fn(x, p) - offset

    return h


def docking(dim: int = 3, steps: int = 1500, x0=None, margin: float = 0.05) -> Scenario:
    """Docking at the chief: distance-dependent speed limit and per-axis velocity limits.

    ``margin`` [m/s] tightens the explicit speed-limit h against sampling error (φ is the true limit).
    """
    system = cwh_system(dim)
    A, B = cwh_matrices(dim)

    def speed(x, p):
        return DOCK_V0 + DOCK_V1 * snorm(x[:dim]) - snorm(x[dim:])

    axes = "xyz"[:dim]
    explicit = [rta.Constraint("speed_limit", lambda x, p: speed(x, p) - margin, alpha=(0.05, 0.1), phi=speed)]
    explicit += [rta.Constraint(f"velocity_{a}", docking_velocity_limit(dim, k), alpha=(0.05, 0.1)) for k, a in enumerate(axes)]
    implicit = [rta.Constraint(c.name, tightened(c.monitor, 0.2 * margin), alpha=(0.5, 0.0), phi=c.monitor)
                for c in explicit]

    # Backup: stop. Cancel the CWH drift and damp the velocity (LQR on v̇ = w, Q = I, R = 100·I).
    k_stop = float(lqr_gain(np.zeros((1, 1)), np.ones((1, 1)), np.eye(1), 100 * np.eye(1))[0, 0])
    A21, A22 = jnp.asarray(A[dim:, :dim]), jnp.asarray(A[dim:, dim:])
    backup = rta.BackupController.stateless(
        lambda x, p: jnp.clip(MASS * (-A21 @ x[:dim] - A22 @ x[dim:] - k_stop * x[dim:]), -U_MAX, U_MAX), name="stop"
    )
    K = lqr_gain(A, B, np.eye(2 * dim), np.eye(dim))  # aggressive primary: straight at the chief

    def primary(xp, x, t):
        return xp.clip(-(K @ x), -U_MAX, U_MAX)[None, :]

    if x0 is None:
        x0 = np.array([800.0, 600.0, 400.0][:dim] + [0.0] * dim)

    def sampler(rng, count):
        pos = rng.uniform(-1000, 1000, size=(count, dim))
        vel_ = rng.uniform(-2, 2, size=(count, dim))
        return np.concatenate([pos, vel_], axis=1)

    return Scenario(
        name=f"docking-{dim}d", agents=["deputy"], state_dim=2 * dim, control_dim=dim,
        agent_slices={"deputy": slice(0, 2 * dim)}, shared_slice=slice(2 * dim, 2 * dim), dt=1.0,
        x0=np.asarray(x0, np.float64), A=A, B=B, c=np.zeros(2 * dim), primary_fn=primary,
        filter_factory=standard_factory(system, explicit, implicit, backup, backup_window=60),
        agent_params=[None], steps=steps, options={"dim": dim}, sampler=sampler,
        state_names=axis_labels("", dim)[0], state_units=axis_labels("", dim)[1],
        control_names=[f"F{a}" for a in "xyz"[:dim]], control_units=["N"] * dim,
    )
