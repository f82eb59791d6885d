"""The multirotor scenario: adversarial closed loops at every boundary never violate (and the same commands
unfiltered do), the rows' promises, the options' checks, and fence items → options → scenario.

One scenario (two vehicles, every constraint kind) and its team filter are built once per module: the
closed loops reuse its compiled program with their own desired commands and initial states.
"""

import math

import numpy as np
import pytest

import rta_service as rta
from rta_mavlink import fence
from rta_service.zoo import get_scenario
from rta_service.zoo import multirotor as mr

FENCE = [-40.0, 40.0, -40.0, 40.0]
ALT = (2.0, 30.0)
KEEP_OUT = (0.0, 15.0, 5.0)
SPEED, SEP = 8.0, 4.0
OPTS = dict(n_vehicles=2, fence_box=FENCE, alt_min=ALT[0], alt_max=ALT[1], keep_outs=[list(KEEP_OUT)],
            speed_max=SPEED, separation=SEP, x0=[-20, 0, -10, 0, 0, 0, 20, 0, -10, 0, 0, 0])


@pytest.fixture(scope="module")
def world():
    sc = get_scenario("multirotor", **OPTS)
    return sc, sc.make_team_filter()


def margins(x):
    """Independent of the filter: every vehicle's distance to each boundary (negative = violated) and speed slack."""
    X = x.reshape(-1, 6)
    p, v = X[:, :3], X[:, 3:]
    fence_d = np.min(np.stack([p[:, 0] - FENCE[0], FENCE[1] - p[:, 0], p[:, 1] - FENCE[2], FENCE[3] - p[:, 1]]), axis=0)
    alt = -p[:, 2]
    out = {"fence": fence_d.min(), "floor": (alt - ALT[0]).min(), "ceiling": (ALT[1] - alt).min(),
           "keep_out": (np.hypot(p[:, 0] - KEEP_OUT[0], p[:, 1] - KEEP_OUT[1]) - KEEP_OUT[2]).min(),
           "speed": (SPEED - np.linalg.norm(v, axis=1)).min()}
    out["separation"] = np.linalg.norm(p[0] - p[1]) - SEP
    return out


def fly(sc, tf, x0, desired, steps, filtered=True):
    """Closed loop (exact ZOH plant); returns the worst margin of each kind over the run."""
    x, worst = np.asarray(x0, np.float64), margins(np.asarray(x0, np.float64))
    lim = np.array([3.0, 3.0, 2.0])
    for k in range(steps):
        U_des = np.asarray(desired(x, k * sc.dt), np.float64)
        if filtered:
            res = tf.filter(x, U_des, sc.dt)
            U = np.stack([r.u for r in res])
            assert all(r.status == "ok" for r in res), [r.status for r in res]
            assert np.all(np.abs(U) <= lim + 1e-9), U  # every action within the bounds
        else:
            U = U_des
        x = sc.plant_step(x, {a: U[i] for i, a in enumerate(sc.agents)}, sc.dt)
        worst = {key: min(worst[key], val) for key, val in margins(x).items()}
    return worst


def full_at(target_fn):
    """Full acceleration (the box corner) toward ``target_fn(x, t)`` for each vehicle: the worst desired command."""
    lim = np.array([3.0, 3.0, 2.0])

    def desired(x, t):
        X = x.reshape(-1, 6)
        return np.sign(np.asarray(target_fn(X, t)) - X[:, :3]) * lim

    return desired


PARK = np.array([-30.0, 30.0, -10.0])  # the other vehicle parks here (zero desired acceleration)


def one(target):
    """uav1 goes at ``target`` at full acceleration, uav2 holds still at PARK."""
    def fn(X, t):
        return np.stack([np.asarray(target(X, t) if callable(target) else target, np.float64), X[1, :3]])
    return full_at(fn)


def start(p1, v1=(0.0, 0.0, 0.0)):
    return np.concatenate([p1, v1, PARK, [0.0, 0.0, 0.0]])


def test_keep_out_never_entered(world):
    sc, tf = world
    x0, des = start([0.0, 0.0, -10.0]), one([0.0, 30.0, -10.0])  # straight through the cylinder's centre
    assert fly(sc, tf, x0, des, 200, filtered=False)["keep_out"] < -4  # the command alone goes in
    worst = fly(sc, tf, x0, des, 200)
    assert 0 <= worst["keep_out"] < 0.5, worst  # right up to it, never in
    assert min(worst.values()) >= 0, worst


def test_fence_corner_never_crossed(world):
    sc, tf = world
    x0, des = start([20.0, -20.0, -10.0]), one([200.0, -200.0, -10.0])  # out through the n_max/e_min corner
    assert fly(sc, tf, x0, des, 200, filtered=False)["fence"] < -10
    worst = fly(sc, tf, x0, des, 200)
    assert 0 <= worst["fence"] < 0.5 and min(worst.values()) >= 0, worst


def test_floor_then_ceiling_never_crossed(world):
    sc, tf = world
    # down into the ground for 6 s, then up through the ceiling
    des = one(lambda X, t: [0.0, 0.0, 100.0] if t < 6.0 else [0.0, 0.0, -200.0])
    x0 = start([0.0, -10.0, -10.0])
    assert fly(sc, tf, x0, one([0.0, 0.0, 100.0]), 120, filtered=False)["floor"] < -5
    assert fly(sc, tf, x0, one([0.0, 0.0, -200.0]), 120, filtered=False)["ceiling"] < -5
    worst = fly(sc, tf, x0, des, 360)
    assert 0 <= worst["floor"] < 0.5 and 0 <= worst["ceiling"] < 0.5 and min(worst.values()) >= 0, worst


def test_speed_limit_kept_along_a_long_run(world):
    sc, tf = world
    x0, des = start([-35.0, -35.0, -10.0]), one([200.0, 200.0, -10.0])  # diagonal, then the fence corner
    assert fly(sc, tf, x0, des, 160, filtered=False)["speed"] < -4
    worst = fly(sc, tf, x0, des, 240)
    assert 0 <= worst["speed"] < 0.3 and min(worst.values()) >= 0, worst


def test_head_on_vehicles_keep_separation(world):
    sc, tf = world
    x0 = [-20.0, -10.0, -10.0, 0, 0, 0, 20.0, -10.0, -10.0, 0, 0, 0]
    des = full_at(lambda X, t: X[::-1, :3])  # each at full acceleration at the other
    assert fly(sc, tf, x0, des, 200, filtered=False)["separation"] < -3
    worst = fly(sc, tf, x0, des, 200)
    assert 0 <= worst["separation"] < 0.5 and min(worst.values()) >= 0, worst


def test_moving_fast_at_a_boundary_is_caught_in_time(world):
    """At the speed limit toward the keep-out, 22 m from it (just inside h ≥ 0): it stops in time."""
    sc, tf = world
    x0 = start([0.0, -12.0, -10.0], [0.0, 7.9, 0.0])
    worst = fly(sc, tf, x0, one([0.0, 30.0, -10.0]), 120)
    assert min(worst.values()) >= 0, worst


def test_speed_row_is_exact_over_a_step():
    """The discrete speed row's promise: any a in the box that satisfies it gives ‖v + dt·a‖ ≤ V."""
    o = mr.parse_options(dict(speed_max=SPEED))
    c = mr.speed_limit(SPEED, o["dt"], mr.accel_norm_max(o), o["alpha"])
    rng = np.random.default_rng(0)
    lim, kept = np.array([3.0, 3.0, 2.0]), 0
    for _ in range(400):
        v = rng.normal(size=3)
        v *= rng.uniform(0.9, 1.0) * SPEED / np.linalg.norm(v)
        x = np.concatenate([np.zeros(3), v])
        a_row, b = (np.asarray(t) for t in c.row(x, None))
        a = rng.uniform(-lim, lim)
        if a_row @ a >= b:
            kept += 1
            assert np.linalg.norm(v + o["dt"] * a) <= SPEED + 1e-12
    assert kept > 50  # the check ran on many admissible commands


def test_braking_h_needs_at_most_a_b_on_its_boundary():
    """On h = 0 of a half-space, the row's required deceleration is ≤ a_b < the bound (the CBF is valid)."""
    o = mr.parse_options(dict(fence_box=FENCE))
    (c, _), a_b = mr.constraints_for(o)[0], o["brake_fraction"] * o["accel_horizontal"]
    assert c.name == "fence_n_max"
    system = rta.LinearSystem(np.block([[np.zeros((3, 3)), np.eye(3)], [np.zeros((3, 6))]]),
                              np.vstack([np.zeros((3, 3)), np.eye(3)]))
    for dist in (0.05, 0.5, 5.0, 30.0):
        # the approach speed that puts the state on h = 0 (bisection on h's closed form)
        lo, hi = 0.0, 50.0
        for _ in range(80):
            w = 0.5 * (lo + hi)
            lo, hi = (w, hi) if float(c.value(np.array([FENCE[1] - dist, 0, -10, w, 0, 0]), None)) > 0 else (lo, w)
        x = np.array([FENCE[1] - dist, 0.0, -10.0, lo, 0.0, 0.0])
        a_row, b = (np.asarray(t) for t in c.barrier_row(system, x, None))
        need = b / -a_row[0]  # a_row = [-1, 0, 0]: the row is -an >= b, a deceleration of b
        assert a_row[0] == pytest.approx(-1.0) and need <= a_b + 1e-9, (dist, need)


@pytest.mark.parametrize("options, match", [
    (dict(wind=3), "takes no option.*wind"),
    (dict(fence_box=[40, -40, -40, 40]), "fence_box is \\[n_min, n_max, e_min, e_max\\]"),
    (dict(fence_box=[-40, 40, -40]), "fence_box must be a list"),
    (dict(fence_box=FENCE, fence_polygon=[[0, 0], [1, 0], [0, 1]]), "not both"),
    (dict(fence_polygon=[[0, 0], [10, 0], [2, 2], [0, 10]]), "must be convex"),
    (dict(fence_polygon=[[0, 0], [10, 0], [20, 0]]), "degenerate"),
    (dict(keep_outs=[[0, 0, -1]]), "radius must be > 0"),
    (dict(keep_outs=[[0, 0]]), "keep_outs must be a list"),
    (dict(alt_min=10, alt_max=5), "alt_min .* must be below alt_max"),
    (dict(alt_min=float("nan")), "alt_min must be a finite number"),
    (dict(alt_min="2"), "alt_min must be a finite number"),
    (dict(separation=3), "separation needs n_vehicles >= 2"),
    (dict(n_vehicles=0, alt_min=1), "n_vehicles must be an integer"),
    (dict(n_vehicles=True, alt_min=1), "n_vehicles must be an integer"),
    (dict(brake_fraction=0.8, alt_min=1), "brake_fraction must be in"),
    (dict(speed_max=0.01), "speed_max must exceed"),
    (dict(alt_min=1, x0=[0, 0, -5, 0, 0]), "x0 must be a list"),
    (dict(n_vehicles=2, alt_min=1, targets=[[0, 0, -5]]), "targets must be a list of at least 2 rows"),
    (dict(alt_min=1, dt=0), "dt must be in \\(0, 1.0\\]"),
])
def test_bad_options_refused_with_the_reason(options, match):
    with pytest.raises(mr.ScenarioOptionError, match=match):
        get_scenario("multirotor", **options)


def test_unsafe_start_refused_naming_vehicle_and_constraint():
    with pytest.raises(mr.ScenarioOptionError, match="uav1 starts outside constraint keep_out_0"):
        get_scenario("multirotor", keep_outs=[[0.0, 0.0, 5.0]], x0=[1.0, 0, -10, 0, 0, 0])
    with pytest.raises(mr.ScenarioOptionError, match="uav1 starts outside constraint fence_n_max"):  # too fast at it
        get_scenario("multirotor", fence_box=FENCE, x0=[39.0, 0, -10, 8.0, 0, 0])


def test_registry_entry_and_contract(world):
    sc, _ = world
    entry = rta.registry.scenario_entry("multirotor")
    assert set(entry.parameters) == set(mr.DEFAULTS)  # every option a user may set is registered
    assert sc.agents == ["uav1", "uav2"] and sc.state_dim == 12 and sc.control_dim == 3
    assert sc.state_names[:6] == ["uav1.n", "uav1.e", "uav1.d", "uav1.vn", "uav1.ve", "uav1.vd"]
    assert sc.kinds == ("explicit_asif",)
    with pytest.raises(ValueError, match="supports filter kinds"):
        sc.make_filter("uav1", "explicit_simplex")
    # uav2's filter sees its own block first: its keep-out φ is its own distance
    x = sc.initial_state()
    r = sc.make_filter("uav2").filter(x, np.zeros(3), sc.dt)
    assert r.phi["keep_out_0"] == pytest.approx(math.hypot(20 - 0, 0 - 15) - 5, abs=1e-6)
    assert r.phi["separation_1"] == pytest.approx(40 - SEP, abs=1e-6)
    # the fail-safe brakes (zero acceleration would keep flying), within the bounds
    x[3:6] = [2.0, -5.0, 0.01]
    u = sc.fail_safe("uav1", x)
    assert np.all(u * x[3:6] < 0) and np.all(np.abs(u) <= [3, 3, 2])
    # options are reported as plain data (TOML / JSON)
    assert sc.options["fence_box"] == FENCE and isinstance(sc.options["keep_outs"], list)


def test_default_arena_without_geometry_options():
    sc = get_scenario("multirotor")
    assert sc.options["fence_box"] == mr.ARENA["fence_box"] and sc.options["keep_outs"] == mr.ARENA["keep_outs"]
    sc2 = get_scenario("multirotor", keep_outs=[[10.0, 10.0, 2.0]])  # any geometry option: only what is given
    assert sc2.options["fence_box"] is None and sc2.options["alt_min"] is None


def test_fence_items_become_scenario_options():
    home = fence.Home(47.397742, 8.545594, 488.0)
    poly = [[-30.0, -30.0], [30.0, -20.0], [35.0, 25.0], [-25.0, 30.0]]
    items = fence.fence_items(home, polygon=poly, keep_outs=[[5.0, 5.0, 4.0]])
    opts = fence.fence_options(items, home)
    np.testing.assert_allclose(np.array(opts["fence_polygon"]), poly, atol=0.02)  # degE7 rounding ≈ 1 cm
    np.testing.assert_allclose(opts["keep_outs"], [[5.0, 5.0, 4.0]], atol=0.02)
    sc = get_scenario("multirotor", **opts, alt_min=2.0, x0=[0, 0, -10, 0, 0, 0])
    names = sc.make_filter("uav1").constraint_names
    assert names == ("fence_edge_0", "fence_edge_1", "fence_edge_2", "fence_edge_3", "alt_floor", "keep_out_0")


def test_options_from_a_toml_service_config(tmp_path):
    """Plain data all the way: a service config's [scenario] options table builds the scenario."""
    from rta_service.service import config
    from rta_service.service.scenario import load_scenario

    path = tmp_path / "svc.toml"
    path.write_text('[scenario]\nname = "multirotor"\n'
                    'options = { n_vehicles = 2, fence_polygon = [[-30, -30], [30, -20], [35, 25], [-25, 30]], '
                    'alt_min = 2, alt_max = 30, keep_outs = [[5.0, 12.0, 3]], separation = 4, margin = 0.5, k_v = 2.5 }\n')
    cfg = config.load(str(path))
    sc = load_scenario(cfg.scenario, cfg.scenario_options)
    assert sc.agents == ["uav1", "uav2"] and sc.options["k_v"] == 2.5 and sc.options["margin"] == 0.5
    assert config.check_against_scenario(cfg, sc) == ["uav1", "uav2"]
    assert sc.make_filter("uav2").constraint_names == (
        "fence_edge_0", "fence_edge_1", "fence_edge_2", "fence_edge_3", "alt_floor", "alt_ceiling", "keep_out_0",
        "separation_1")
