"""Multirotors as 3-D point masses in local NED: geofence, altitude band, keep-out cylinders, speed
limit and inter-vehicle separation (the scenario the MAVLink bridge serves).

Vehicle i (agent ``uav<i>``) has the state ``[n, e, d, vn, ve, vd]`` (m, m/s; ``d`` positive down,
altitude ``= −d``) and the control ``[an, ae, ad]`` (m/s²) within the box ``|an|, |ae| ≤ A_h``,
``|ad| ≤ A_v``: ``ṗ = v``, ``v̇ = a`` (the autopilot compensates gravity). A velocity-tracking vehicle
(``a = k_v·(v_sp − v)``) is driven with ``v_sp = v + a_safe/k_v``; the bridge's ``a_des = k_v·(v_sp − v)``
is the inverse (``k_v`` is an option). A vehicle that limits the horizontal acceleration in NORM to
``A`` gives every command of this box only if ``A_h ≤ A/√2``.

Every option is plain data (numbers and lists), so it can come from a TOML ``[scenario] options``
table or from a fence downloaded from a vehicle (``rta_mavlink.fence.fence_options``).

**Braking CBFs (why the margins are right under the bounds).** Every geometric constraint is "the
distance δ ≥ 0" to a boundary, approached at the speed ``w = −δ̇``. Its control-invariant h is "can
still brake before the boundary at the deceleration ``a_b``" (ε: see :func:`braking`)::

    h = sqrt(2·a_b·(δ − m) + ε²) − ε − w ≥ 0,    ḣ = −a_b·w/S − ẇ,   S = sqrt(2·a_b·(δ − m) + ε²)

On ``h = 0`` (``w = S − ε < S``) the first term is above ``−a_b``, so ``ḣ ≥ 0`` needs at most ``−ẇ ≥ a_b``: a
deceleration along the boundary's normal of ``a_b``; and h ≥ 0 gives ``w ≤ sqrt(2 a_b (δ − m))``. The box gives at least ``A_h`` along any horizontal
unit normal ``o`` (``a = A_h·sign(o)`` reaches ``A_h·‖o‖₁ ≥ A_h``) and ``A_v`` vertically, so
``a_b = brake_fraction·A`` (``brake_fraction ≤ ½``) leaves a slack ``A − a_b ≥ a_b`` at the boundary: ``h`` is
a valid CBF (its row ``∇h·(f + g a) + α·h ≥ 0`` is feasible wherever h ≥ 0) with α linear (``alpha``).

- fence (box or convex polygon) and altitude band: half-spaces ``o·p ≤ c``, ``δ = c − o·p``, ``w = o·v``,
  ``−ẇ = −o·a``: exactly the 1-D double integrator along ``o``.
- keep-out cylinder (centre q, radius R, vertical): ``ρ = ‖p_h − q‖``, ``δ = ρ − R``, ``w = −ρ̂·v``; then
  ``−ẇ = ρ̈ = ρ̂·a + v_t²/ρ ≥ ρ̂·a`` (``v_t`` the tangential speed): turning around the cylinder only helps,
  so the same ``a_b`` is right (the row carries the exact term, found by autodiff).
- separation of vehicles i, j (distance D): ``δ = ‖p_i − p_j‖ − D`` with BOTH vehicles braking,
  ``h = sqrt(4·a_p·(δ − m)) + Δ̂·Δv`` (relative deceleration ``2·a_p``). Responsibility is shared (Wang,
  Ames & Egerstedt 2017; as the inspection's deputies, docs/zoo.md): vehicle i's row is its own block's
  part of ``ḣ`` plus ``½·α(h)``, j's filter the mirror half, together ``ḣ + α(h) ≥ 0``. The half of a
  vehicle closing on a stopped one asks it for ``2·a_p`` alone, so ``a_p = brake_fraction·min(A_h, A_v)/2``
  keeps the same slack (the box holds the ball of radius ``min(A_h, A_v)``: any 3-D direction).
- speed ``‖v‖ ≤ V``, ``h = V² − ‖v‖²``: a DISCRETE row, exact over a zero-order-hold step of ``dt``:
  ``‖v + dt·a‖² = ‖v‖² + 2dt·v·a + dt²‖a‖² ≤ ‖v‖² + γ·h`` holds if ``2dt·v·a ≤ γ·h − dt²·a_max²``
  (``a_max² = 2A_h² + A_v²``, ``γ = min(1, alpha·dt)``); then the next speed is ≤ V, and between samples
  ``‖v(t)‖`` is convex along the straight velocity segment, so ≤ V throughout. Feasible on ``‖v‖ = V``
  when braking along ``−v`` at ``min(A_h, A_v)`` covers ``dt·a_max²/(2V)``: ``speed_max`` is refused below that.

**Sampling.** The rows hold at the samples. Over one step with any admissible ``a`` held, the distance
falls by at most ``w·dt + ½A_t·dt²`` (``A_t`` the most acceleration toward the boundary). If ``h ≥ 0`` at
the sample, ``w ≤ sqrt(2 a_b (δ − m))``: for ``w ≥ 2a_b·dt``, ``w·dt ≤ w²/(2a_b) ≤ δ − m``; otherwise
``w·dt < 2a_b·dt²``. So ``m ≥ m_dt = (2a_b + ½A_t)·dt²`` keeps ``δ ≥ 0`` over the whole step after any
sample with ``h ≥ 0``: the scenario adds ``m_dt`` to the user's ``margin`` (which is for the plant's
tracking error, position noise and latency). That ``h`` stays ≥ 0 from sample to sample is not proved
here: the slack ``A − a_b`` absorbs the one-step error of the row and ε bounds h's slope at the boundary
(``ε = 2·a_b·dt``; without it the vertical sqrt chattered across h = 0, h dipped to −0.24 m/s and the QP
failed near the keep-outs), and the closed-loop tests (adversarial commands at every boundary, and the
same commands unfiltered, which violate) and ``verify`` check it.

**Backup.** The QP of several rows can be infeasible although each row is feasible alone (a fence
corner against a keep-out, three vehicles converging). The explicit ASIF then takes its fallback: the
same rows, all soft (weights: fence and altitude 1e8, keep-outs 1e7, separation 1e6, speed 1e5) with the
per-axis brake as the desired action, so it keeps as much as the bounds allow; the per-axis brake
(``a_k = −clip(v_k/dt, ±A_k)``) is the last resort. ``Scenario.fail_safe`` is that brake too (not zero:
zero acceleration keeps flying). Kinds: ``explicit_asif`` (the QP's minimal change). ``explicit_simplex``
is not offered: it needs a backup that keeps every h, and no one braking law does for oblique
boundaries at speed.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

import rta_service as rta
from rta_service.zoo.scenario import Scenario, sroot

KINDS = ("explicit_asif",)
DEFAULTS = {
    "n_vehicles": 1, "dt": 0.05, "accel_horizontal": 3.0, "accel_vertical": 2.0, "k_v": 2.0, "brake_fraction": 0.5,
    "alpha": 2.0, "margin": 0.0, "cruise_speed": 6.0, "steps": 600,
    "fence_box": None, "fence_polygon": None, "alt_min": None, "alt_max": None, "keep_outs": None, "speed_max": None,
    "separation": None, "x0": None, "targets": None,
}
GEOMETRY = ("fence_box", "fence_polygon", "alt_min", "alt_max", "keep_outs", "speed_max", "separation")
# used when NO geometry option is given: the arena of `rta-service simulate multirotor`
ARENA = {"fence_box": [-40.0, 40.0, -40.0, 40.0], "alt_min": 2.0, "alt_max": 30.0, "keep_outs": [[15.0, 1.5, 5.0]],
         "speed_max": 8.0}
ARENA_SEPARATION = 4.0
MAX_VEHICLES = 16
EPS_STEPS = 2.0  # the braking h's ε = EPS_STEPS·a_b·dt (see braking)
SOFT_WEIGHTS = {"fence": 1e8, "alt": 1e8, "keep_out": 1e7, "separation": 1e6, "speed": 1e5}


class ScenarioOptionError(ValueError):
    """A multirotor option that is not valid; the message names it and says what it must be."""


def _num(name, v, *, positive=False, nonneg=False, lo=None, hi=None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ScenarioOptionError(f"multirotor option {name} must be a finite number, got {v!r}")
    v = float(v)
    if positive and not v > 0 or nonneg and v < 0 or lo is not None and v < lo or hi is not None and v > hi:
        need = (f"in (0, {hi}]" if hi is not None else "> 0") if positive else ">= 0" if nonneg else f"in [{lo}, {hi}]"
        raise ScenarioOptionError(f"multirotor option {name} must be {need}, got {v!r}")
    return v


def _rows(name, v, width: int, min_rows: int = 1) -> np.ndarray:
    """A list of ``width``-number rows as an array, or a clear error."""
    try:
        arr = np.array(v, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.ndim != 2 or arr.shape[1] != width or arr.shape[0] < min_rows or not np.all(np.isfinite(arr)):
        raise ScenarioOptionError(f"multirotor option {name} must be a list of at least {min_rows} rows of {width} "
                                  f"finite numbers, got {v!r}")
    return arr


def parse_options(options: dict) -> dict:
    """The options with defaults filled in and every value checked (:class:`ScenarioOptionError`)."""
    unknown = sorted(set(options) - set(DEFAULTS))
    if unknown:
        raise ScenarioOptionError(f"multirotor takes no option(s) {', '.join(unknown)}; its options: "
                                  f"{', '.join(DEFAULTS)}")
    o = {**DEFAULTS, **{k: v for k, v in options.items() if v is not None}}
    if not any(options.get(k) is not None for k in GEOMETRY):
        o.update(ARENA)
        if o["n_vehicles"] not in (1, True) and isinstance(o["n_vehicles"], int):
            o["separation"] = ARENA_SEPARATION
    n = o["n_vehicles"]
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_VEHICLES:
        raise ScenarioOptionError(f"multirotor option n_vehicles must be an integer in 1..{MAX_VEHICLES}, got {n!r}")
    o["dt"] = _num("dt", o["dt"], positive=True, hi=1.0)
    for k in ("accel_horizontal", "accel_vertical", "k_v", "alpha", "cruise_speed"):
        o[k] = _num(k, o[k], positive=True)
    o["brake_fraction"] = _num("brake_fraction", o["brake_fraction"], positive=True, hi=0.5)
    o["margin"] = _num("margin", o["margin"], nonneg=True)
    o["steps"] = int(_num("steps", o["steps"], positive=True))
    if o["fence_box"] is not None and o["fence_polygon"] is not None:
        raise ScenarioOptionError("multirotor: give fence_box or fence_polygon, not both")
    if o["fence_box"] is not None:
        b = _rows("fence_box", [o["fence_box"]], 4)[0]
        if not (b[0] < b[1] and b[2] < b[3]):
            raise ScenarioOptionError(f"multirotor option fence_box is [n_min, n_max, e_min, e_max] with n_min < n_max "
                                      f"and e_min < e_max, got {o['fence_box']!r}")
        o["fence_box"] = b
    if o["fence_polygon"] is not None:
        o["fence_polygon"] = convex_polygon(_rows("fence_polygon", o["fence_polygon"], 2, 3))
    for k in ("alt_min", "alt_max"):
        if o[k] is not None:
            o[k] = _num(k, o[k])
    if o["alt_min"] is not None and o["alt_max"] is not None and not o["alt_min"] < o["alt_max"]:
        raise ScenarioOptionError(f"multirotor: alt_min ({o['alt_min']}) must be below alt_max ({o['alt_max']})")
    if o["keep_outs"] is not None:
        k = _rows("keep_outs", o["keep_outs"], 3, 0) if len(o["keep_outs"]) else np.zeros((0, 3))
        if np.any(k[:, 2] <= 0):
            raise ScenarioOptionError(f"multirotor option keep_outs: every radius must be > 0 m, got {o['keep_outs']!r}")
        o["keep_outs"] = k
    if o["speed_max"] is not None:
        o["speed_max"] = _num("speed_max", o["speed_max"], positive=True)
        least = o["dt"] * accel_norm_max(o) ** 2 / (2 * min(o["accel_horizontal"], o["accel_vertical"]))
        if o["speed_max"] <= least:
            raise ScenarioOptionError(f"multirotor option speed_max must exceed dt·a_max²/(2·min(A_h, A_v)) = {least:.3g} "
                                      f"m/s for its one-step row to be feasible (smaller dt or a larger limit)")
    if o["separation"] is not None:
        o["separation"] = _num("separation", o["separation"], positive=True)
        if n < 2:
            raise ScenarioOptionError("multirotor option separation needs n_vehicles >= 2")
    if o["x0"] is not None:
        o["x0"] = _rows("x0", [o["x0"]], 6 * n)[0] if np.ndim(o["x0"]) == 1 else _rows("x0", o["x0"], 6, n).ravel()
        if o["x0"].shape != (6 * n,):
            raise ScenarioOptionError(f"multirotor option x0 must hold 6 numbers per vehicle ({6 * n}), got {o['x0'].size}")
    if o["targets"] is not None:
        o["targets"] = _rows("targets", o["targets"], 3, n)
        if len(o["targets"]) != n:
            raise ScenarioOptionError(f"multirotor option targets needs one [n, e, d] per vehicle ({n}), "
                                      f"got {len(o['targets'])}")
    return o


def convex_polygon(ne: np.ndarray) -> np.ndarray:
    """The vertices in positive orientation in (n, e) coordinates; refuses a non-convex or degenerate one."""
    k = len(ne)
    area = 0.5 * sum(ne[i, 0] * ne[(i + 1) % k, 1] - ne[(i + 1) % k, 0] * ne[i, 1] for i in range(k))
    if abs(area) < 1e-6:
        raise ScenarioOptionError(f"multirotor option fence_polygon is degenerate (area {area:.3g} m²)")
    ne = ne if area > 0 else ne[::-1]
    for i in range(k):
        a, b, c = ne[i], ne[(i + 1) % k], ne[(i + 2) % k]
        if (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]) < -1e-9:
            raise ScenarioOptionError("multirotor option fence_polygon must be convex (vertices in order, either "
                                      f"direction); vertex {(i + 1) % k} turns the other way")
        if np.linalg.norm(b - a) < 1e-6:
            raise ScenarioOptionError(f"multirotor option fence_polygon repeats vertex {i}")
    return ne


def accel_norm_max(o) -> float:
    return math.sqrt(2 * o["accel_horizontal"] ** 2 + o["accel_vertical"] ** 2)


def half_spaces(o) -> list[tuple[str, np.ndarray, float, str]]:
    """``(name, outward normal o (3,), c, group)``: the fence and altitude band as ``o·p ≤ c``."""
    out = []
    if o["fence_box"] is not None:
        n0, n1, e0, e1 = o["fence_box"]
        out += [("fence_n_max", np.array([1.0, 0, 0]), n1, "fence"), ("fence_n_min", np.array([-1.0, 0, 0]), -n0, "fence"),
                ("fence_e_max", np.array([0, 1.0, 0]), e1, "fence"), ("fence_e_min", np.array([0, -1.0, 0]), -e0, "fence")]
    if o["fence_polygon"] is not None:
        P = o["fence_polygon"]
        for i in range(len(P)):
            a, b = P[i], P[(i + 1) % len(P)]
            t = (b - a) / np.linalg.norm(b - a)
            normal = np.array([t[1], -t[0], 0.0])  # positive orientation: the interior is on the left
            out.append((f"fence_edge_{i}", normal, float(normal[:2] @ a), "fence"))
    if o["alt_min"] is not None:
        out.append(("alt_floor", np.array([0, 0, 1.0]), -o["alt_min"], "alt"))
    if o["alt_max"] is not None:
        out.append(("alt_ceiling", np.array([0, 0, -1.0]), o["alt_max"], "alt"))
    return out


def braking(dist, w, a_b, eps):
    """``sqrt(2·a_b·dist + ε²) − ε − w``: "can brake within ``dist`` at ``a_b``", with a finite slope at dist = 0.

    ``ε`` (m/s) trades at most ε of approach speed for a gradient ≤ a_b/ε at the boundary, where the plain
    ``sqrt(2·a_b·dist) − w`` is vertical and a sampled loop chatters across it. Still a valid CBF: on h = 0,
    ``w = S − ε`` with ``S = sqrt(2 a_b dist + ε²)``, and ``ḣ ≥ 0`` needs the deceleration ``a_b·w/S < a_b``.
    """
    return sroot(2 * a_b * dist + eps * eps) - eps - w


def sampling_margin(a_b: float, a_toward: float, dt: float) -> float:
    """``m_dt = (2·a_b + ½·A_t)·dt²``: keeps δ ≥ 0 through the step after a sample with h ≥ 0 (module docstring)."""
    return (2 * a_b + 0.5 * a_toward) * dt * dt


# -- constraints over the own-first state (own 6-vector first, the others cyclically after it) ----------------
def own_row(h, alpha):
    """The CBF row ``∇h·(f + g·a) + α(h) ≥ 0`` of an h of this vehicle's own block: ``f = [v, 0]``, ``g = [0; I]``.

    The same row autodiff over the full state gives; given explicitly, the filter skips its relative-degree
    probes (about a second of compiling per constraint and filter, twice with the soft fallback).
    """
    al = rta.constraints.as_alpha(alpha, "own_row")

    def row(x, p):
        val, grad = jax.value_and_grad(h)(x, p)
        return grad[3:6], -(grad[:3] @ x[3:6] + al(val))

    return row


def half_space(name, normal, c, a_b, m, alpha, eps) -> rta.Constraint:
    o = jnp.asarray(normal)

    def phi(x, p):  # the distance to the boundary
        return c - o @ x[:3]

    def h(x, p):  # still able to brake before it at a_b
        return braking(phi(x, p) - m, o @ x[3:6], a_b, eps)

    return rta.Constraint(name, h, alpha=alpha, phi=phi, row=own_row(h, alpha))


def keep_out(name, centre, radius, a_b, m, alpha, eps) -> rta.Constraint:
    q = jnp.asarray(centre, jnp.float64)

    def phi(x, p):
        return jnp.sqrt(jnp.sum((x[:2] - q) ** 2) + 1e-12) - radius

    def h(x, p):
        r = x[:2] - q
        rho = jnp.sqrt(r @ r + 1e-12)
        return braking(rho - radius - m, -(r @ x[3:5]) / rho, a_b, eps)

    return rta.Constraint(name, h, alpha=alpha, phi=phi, row=own_row(h, alpha))


def speed_limit(v_max, dt, a_max, alpha) -> rta.Constraint:
    gamma = min(1.0, alpha * dt)

    def h(x, p):
        return v_max**2 - x[3:6] @ x[3:6]

    def row(x, p):  # 2dt·v·a ≤ γ·h − dt²·a_max²  as  a_row·u ≥ b
        return -2 * dt * x[3:6], -(gamma * h(x, p) - dt * dt * a_max**2)

    return rta.Constraint("speed", h, alpha=alpha, phi=lambda x, p: v_max - jnp.sqrt(x[3:6] @ x[3:6] + 1e-12), row=row)


def _pair_h(zi, zj, a_p, dist, m, eps):
    dp, dv = zi[:3] - zj[:3], zi[3:6] - zj[3:6]
    d = jnp.sqrt(dp @ dp + 1e-12)
    return braking(d - dist - m, -(dp @ dv) / d, 2 * a_p, eps)


def separation(k, dist, a_p, m, alpha, eps) -> rta.Constraint:
    """``separation_k``: to the k-th next vehicle (cyclically); this vehicle's half of ``ḣ + α(h) ≥ 0``."""
    lo = 6 * k
    al = rta.constraints.as_alpha(alpha, f"separation_{k}")

    def h(x, p):
        return _pair_h(x[:6], x[lo:lo + 6], a_p, dist, m, eps)

    def phi(x, p):
        return jnp.sqrt(jnp.sum((x[:3] - x[lo:lo + 3]) ** 2) + 1e-12) - dist

    def row(x, p):
        val, gi = jax.value_and_grad(_pair_h)(x[:6], x[lo:lo + 6], a_p, dist, m, eps)
        return gi[3:6], -(gi[:3] @ x[3:6] + 0.5 * al(val))

    return rta.Constraint(f"separation_{k}", h, alpha=alpha, phi=phi, row=row)


def own_first(x, p):
    """This vehicle's 6-vector first, the others cyclically after it (``p['perm']``)."""
    return x[p["perm"]]


def constraints_for(o) -> list[tuple[rta.Constraint, str]]:
    """Every constraint of one vehicle, with its soft-fallback group."""
    Ah, Av, dt, f, alpha = o["accel_horizontal"], o["accel_vertical"], o["dt"], o["brake_fraction"], o["alpha"]
    out = []
    for name, normal, c, group in half_spaces(o):
        A = Av if group == "alt" else Ah
        a_b = f * A
        a_toward = Ah * float(np.abs(normal[:2]).sum()) + Av * abs(float(normal[2]))
        m = o["margin"] + sampling_margin(a_b, a_toward, dt)
        out.append((half_space(name, normal, c, a_b, m, alpha, EPS_STEPS * a_b * dt), group))
    for i, (n, e, r) in enumerate(o["keep_outs"] if o["keep_outs"] is not None else ()):
        m = o["margin"] + sampling_margin(f * Ah, math.sqrt(2) * Ah, dt)
        out.append((keep_out(f"keep_out_{i}", (n, e), r, f * Ah, m, alpha, EPS_STEPS * f * Ah * dt), "keep_out"))
    if o["speed_max"] is not None:
        out.append((speed_limit(o["speed_max"], dt, accel_norm_max(o), alpha), "speed"))
    if o["separation"] is not None:
        a_p = 0.5 * f * min(Ah, Av)
        m = o["margin"] + sampling_margin(2 * a_p, 2 * accel_norm_max(o), dt)
        eps = EPS_STEPS * 2 * a_p * dt
        out += [(separation(k, o["separation"], a_p, m, alpha, eps), "separation") for k in range(1, o["n_vehicles"])]
    return out


def brake(v, o, xp=jnp):
    """Per-axis brake: ``a_k = −clip(v_k/dt, ±A_k)`` (stops within the step where it can)."""
    lim = xp.asarray([o["accel_horizontal"], o["accel_horizontal"], o["accel_vertical"]])
    return xp.clip(-v / o["dt"], -lim, lim)


def _default_start(o) -> tuple[np.ndarray, float]:
    """The default formation's centre (n, e, d) and spacing: the fence's centre, mid altitude band."""
    if o["fence_box"] is not None:
        ne = np.array([o["fence_box"][:2].mean(), o["fence_box"][2:].mean()])
    elif o["fence_polygon"] is not None:
        ne = o["fence_polygon"].mean(axis=0)
    else:
        ne = np.zeros(2)
    lo, hi = o["alt_min"], o["alt_max"]
    alt = 0.5 * (lo + hi) if lo is not None and hi is not None else lo + 5 if lo is not None else hi - 5 if hi is not None else 10.0
    spacing = 2 * o["separation"] if o["separation"] is not None else 6.0
    return np.array([ne[0], ne[1], -alt]), spacing


def _plain(v):
    """Options as plain data (lists, numbers) for reports."""
    return v.tolist() if isinstance(v, np.ndarray) else v


@dataclasses.dataclass
class MultirotorScenario(Scenario):
    """The zoo Scenario whose fail-safe is the per-axis brake (zero acceleration would keep flying)."""

    def fail_safe(self, agent: str, x) -> np.ndarray:
        v = np.asarray(x, np.float64)[self.agent_slices[agent]][3:6]
        return np.asarray(brake(v, self.options, np), np.float64)


def make(**options) -> MultirotorScenario:
    """The multirotor scenario (options: module docstring and docs/zoo.md)."""
    o = parse_options(options)
    N, dt = o["n_vehicles"], o["dt"]
    A1 = np.block([[np.zeros((3, 3)), np.eye(3)], [np.zeros((3, 6))]])
    B1 = np.vstack([np.zeros((3, 3)), np.eye(3)])
    A, B = np.kron(np.eye(N), A1), scipy.linalg.block_diag(*([B1] * N))
    lim = np.array([o["accel_horizontal"], o["accel_horizontal"], o["accel_vertical"]])
    # the filter's model in the own-first order: the same A, this vehicle's acceleration in the first block
    system = rta.LinearSystem(A, B[:, :3], u_min=-lim, u_max=lim)
    params = [{"perm": np.concatenate([np.arange(6 * ((i + k) % N), 6 * ((i + k) % N) + 6) for k in range(N)]).astype(np.int32)}
              for i in range(N)]
    cons = constraints_for(o)
    explicit = [c for c, _ in cons]
    if not explicit:
        raise ScenarioOptionError("multirotor: no constraint; give at least one of " + ", ".join(GEOMETRY))
    centre, spacing = _default_start(o)
    offsets = (np.arange(N) - (N - 1) / 2) * spacing
    if o["x0"] is None:
        x0 = np.concatenate([np.concatenate([centre + [0.0, off, 0.0], np.zeros(3)]) for off in offsets])
    else:
        x0 = o["x0"]
    _check_start(explicit, params, x0)
    plain = {k: _plain(v) for k, v in o.items()}
    brake_backup = rta.BackupController.stateless(lambda x, p: brake(x[3:6], plain), name="brake")
    relaxed = rta.ExplicitASIF(system, [dataclasses.replace(c, slack_weight=SOFT_WEIGHTS[g]) for c, g in cons],
                               params=params[0], backup=brake_backup)

    def fallback(x, p):  # x is already own-first: the outer filter maps it before its fallback
        u, _, _ = relaxed.step(relaxed.init(), x, brake(x[3:6], plain), dt, p)
        return u

    backup = rta.BackupController.stateless(fallback, name="soft_qp")

    def factory(kind, p, **opts):
        if kind not in KINDS:
            raise ValueError(f"multirotor supports {', '.join(KINDS)}, not {kind!r}")
        opts.setdefault("backup", backup)
        return rta.ExplicitASIF(system, explicit, params=p, rta_state=own_first, **opts)

    targets = o["targets"] if o["targets"] is not None else x0.reshape(N, 6)[:, :3] + [100.0, 0.0, 0.0]
    k_v, cruise = o["k_v"], o["cruise_speed"]

    def primary(xp, x, t):  # fly at the targets at the cruise speed (an unsafe primary by default)
        X = x.reshape(N, 6)
        v_sp = 0.5 * (targets - X[:, :3])
        speed = xp.sqrt(xp.sum(v_sp * v_sp, axis=1, keepdims=True) + 1e-12)
        v_sp = v_sp * xp.minimum(1.0, cruise / speed)
        return xp.clip(k_v * (v_sp - X[:, 3:]), -lim, lim)

    box_lo, box_hi = _sample_box(o, centre)

    def sampler(rng, count):
        pos = rng.uniform(box_lo, box_hi, size=(count, N, 3))
        vel = rng.uniform(-3.0, 3.0, size=(count, N, 3))
        return np.concatenate([pos, vel], axis=2).reshape(count, 6 * N)

    agents = [f"uav{i + 1}" for i in range(N)]
    return MultirotorScenario(
        name="multirotor", agents=agents, state_dim=6 * N, control_dim=3,
        agent_slices={a: slice(6 * i, 6 * i + 6) for i, a in enumerate(agents)}, shared_slice=slice(6 * N, 6 * N),
        dt=dt, x0=x0, A=A, B=B, c=np.zeros(6 * N), primary_fn=primary, filter_factory=factory, agent_params=params,
        steps=o["steps"], kinds=KINDS, options=plain, sampler=sampler,
        state_names=[f"{a}.{s}" for a in agents for s in ("n", "e", "d", "vn", "ve", "vd")],
        state_units=[u for _ in agents for u in ("m", "m", "m", "m/s", "m/s", "m/s")],
        control_names=["an", "ae", "ad"], control_units=["m/s^2"] * 3,
    )


def _check_start(constraints, params, x0) -> None:
    """Refuse an initial state outside the control-invariant set (h < 0) of any vehicle, naming both."""
    values = jax.jit(lambda x, perm: jnp.stack([c.value(own_first(x, {"perm": perm}), None) for c in constraints]))
    for i, p in enumerate(params):
        hs = np.asarray(values(jnp.asarray(x0), jnp.asarray(p["perm"])))
        for c, h in zip(constraints, hs):
            if not h >= 0:
                raise ScenarioOptionError(f"multirotor: uav{i + 1} starts outside constraint {c.name} (h = {h:.3g}); "
                                          f"give an x0 inside every constraint with room to brake")


def _sample_box(o, centre) -> tuple[np.ndarray, np.ndarray]:
    """Where ``verify`` samples positions: the fence's bounding box and the altitude band (else ±50 m)."""
    if o["fence_box"] is not None:
        lo, hi = [o["fence_box"][0], o["fence_box"][2]], [o["fence_box"][1], o["fence_box"][3]]
    elif o["fence_polygon"] is not None:
        lo, hi = list(o["fence_polygon"].min(axis=0)), list(o["fence_polygon"].max(axis=0))
    else:
        lo, hi = list(centre[:2] - 50), list(centre[:2] + 50)
    d_lo = -o["alt_max"] if o["alt_max"] is not None else centre[2] - 20
    d_hi = -o["alt_min"] if o["alt_min"] is not None else centre[2] + 20
    return np.array(lo + [d_lo]), np.array(hi + [d_hi])
