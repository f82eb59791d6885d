"""rta.check / rta-service check: the zoo passes as shipped; a bound changed without re-deriving h is caught.

Fast tests use the 1-D integrator (walls |p| ≤ 5, brake h derived for 0.5 of the 1.0 actuator); the
inspection's (a_max raised 20 %, the thrust limit halved, as shipped) take minutes on two cores: RTA_LONG=1.
"""

from __future__ import annotations

import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

import rta_service as rta
from rta_service.analysis.regions import scenario_region
from rta_service.cli import main
from rta_service.zoo import get_scenario
from rta_service.zoo.integrators import A_BRAKE

FAST = dict(samples=256, boundary_starts=64, ascent_starts=8, ascent_steps=20)
LONG = pytest.mark.skipif(os.environ.get("RTA_LONG") != "1", reason="minutes on two cores: RTA_LONG=1")


def _cli(tmp_path, *args):
    return main(["check", *args, "--samples", "256", "--ascent-steps", "20", "--out", str(tmp_path)])


def test_integrator_passes_as_shipped_exit_0_with_report_and_figure(tmp_path, capsys):
    assert _cli(tmp_path, "integrator", "--dim", "1") == 0
    assert capsys.readouterr().out.startswith("VALID")
    report = json.loads((tmp_path / "check.json").read_text())
    assert report["valid"] is True and report["exit_status"] == 0 and report["counterexamples"] == []
    for name in ("wall_x_upper", "wall_x_lower"):
        t = report["targets"][name]
        assert t["near_boundary_states"] > 20  # the boundary was searched, not only the interior
        # at the boundary the best brake leaves u_max − a_brake = 0.5 of margin
        assert t["least_margin"] == pytest.approx(1.0 - A_BRAKE, abs=1e-6)
    assert (tmp_path / "figures" / "violation_slice.png").stat().st_size > 10_000


def test_a_weaker_actuator_than_h_assumes_is_a_counterexample_exit_1(tmp_path, capsys):
    """u_max 0.4 < a_brake 0.5: on the braking curve no admissible control keeps ḣ + α(h) ≥ 0 (margin −0.1)."""
    assert _cli(tmp_path, "integrator", "--dim", "1", "--u-max", "0.4") == 1
    assert capsys.readouterr().out.startswith("NOT VALID")
    report = json.loads((tmp_path / "check.json").read_text())
    assert report["valid"] is False and report["exit_status"] == 1
    found = {c["constraint"] for c in report["counterexamples"]}
    assert found == {"wall_x_upper", "wall_x_lower"}
    for c in report["counterexamples"]:
        assert c["margin"] == pytest.approx(0.4 - A_BRAKE, abs=1e-6)
        assert 0.0 <= c["value"] <= report["coverage"]["band"]  # on the boundary band, inside the safe set
        p, v = c["state"]
        h = np.sign(5 - 0.01 - p) * np.sqrt(2 * A_BRAKE * abs(5 - 0.01 - p)) - v if c["constraint"] == "wall_x_upper" \
            else np.sign(5 - 0.01 + p) * np.sqrt(2 * A_BRAKE * abs(5 - 0.01 + p)) + v
        assert h == pytest.approx(c["value"], abs=1e-6)


def test_the_implicit_backup_that_cannot_stop_in_time_is_a_counterexample():
    """A quarter of the thrust: braking from 3 m/s takes 12 s, the 6 s horizon accepts states that hit the wall later."""
    sc = get_scenario("integrator", dim=1, u_max=0.25)
    filt = sc.make_filter("agent", "implicit_asif")
    region = scenario_region(sc, filt)
    report = rta.check(filt, region.low, region.high, dt=sc.dt, extend=1, **FAST)  # 6 s more: enough to stop
    assert not report.valid and report.kind == "implicit" and report.exit_status == 1
    worst = min(report.counterexamples, key=lambda c: c.margin)
    assert worst.margin < -0.05  # metres past the wall, after the horizon
    # the filter's own test passes there: its horizon is safe, the extension is not
    xs = filt.model.rollout(np.asarray(worst.state), filt.backup, filt.init().c, 2 * filt.backup_window, sc.dt).xs
    wall = np.minimum(5.0 - np.asarray(xs)[:, 0], 5.0 + np.asarray(xs)[:, 0])
    assert wall[: filt.backup_window + 1].min() >= 0 > wall.min()


def test_a_region_that_never_reaches_a_boundary_is_inconclusive_not_valid():
    sc = get_scenario("integrator", dim=1)
    filt = sc.make_filter("agent")
    report = rta.check(filt, [-5.0, 0.0], [-4.9, 0.1], only=("wall_x_upper",), **FAST)  # h ≈ 3 everywhere
    assert report.counterexamples == []
    assert not report.valid and report.exit_status == 1
    assert report.verdict.startswith("INCONCLUSIVE") and report.coverage["uncovered"] == ["wall_x_upper"]


def test_bad_inputs_are_clear_errors(tmp_path, capsys):
    sc = get_scenario("integrator", dim=1)
    filt = sc.make_filter("agent")
    with pytest.raises(ValueError, match="low has 3 entries but the filter's state has 2"):
        rta.check(filt, [0, 0, 0], [1, 1])
    with pytest.raises(ValueError, match=r"low\[1\] = 2.0 exceeds high\[1\] = 1.0"):
        rta.check(filt, [0, 2], [1, 1])
    with pytest.raises(ValueError, match="must be finite"):
        rta.check(filt, [0, -np.inf], [1, 1])
    with pytest.raises(ValueError, match="only= names \\['nope'\\]"):
        rta.check(filt, [0, 0], [1, 1], only=("nope",))
    with pytest.raises(TypeError, match="not Cascade"):
        rta.check(rta.Cascade([filt, filt]), [0, 0], [1, 1])
    with pytest.raises(ValueError, match="pass dt="):
        rta.check(sc.make_filter("agent", "implicit_asif"), [0, 0], [1, 1])
    assert main(["check", "no_such_module_xyz:make", "--out", str(tmp_path)]) == 2
    assert "error: ModuleNotFoundError" in capsys.readouterr().err
    assert main(["check", "docking-2d", "--u-max", "0.5"]) == 2  # an option docking does not take
    assert "takes no option(s) u_max" in capsys.readouterr().err


# -- the inspection (the paper's derivation of a_max): minutes, opt-in ------------------------------------------
def _inspection_check(only=None, **options):
    sc = get_scenario("inspection", deputies=2, **options)
    filt = sc.make_filter("deputy1")
    region = scenario_region(sc, filt)
    return rta.check(filt, region.low, region.high, samples=1024, ascent_steps=100, only=only, domain=region.domain,
                     shared=region.shared, team=region.team)


@LONG
def test_inspection_passes_as_shipped():
    report = _inspection_check()
    assert report.valid, report.verdict


@LONG
def test_inspection_a_max_raised_20_percent_is_caught_at_the_chief():
    report = _inspection_check(only=("chief_collision",), a_max=1.2 * 0.0760611)
    assert not report.valid and {c.constraint for c in report.counterexamples} == {"chief_collision"}
    assert min(c.margin for c in report.counterexamples) < 0


@LONG
def test_inspection_thrust_limit_halved_is_caught():
    report = _inspection_check(only=("chief_collision", "sun_avoidance"), thrust_limit=0.5)
    assert not report.valid
    assert {c.constraint for c in report.counterexamples} == {"chief_collision", "sun_avoidance"}


def test_a_hocbf_is_checked_at_the_row_of_its_last_order_on_states_where_every_order_holds():
    """ψ0 = 5 − p, ψ1 = −v + ψ0 (α = identity): the row is −u ≥ v − ψ1, so over |u| ≤ 1 the margin is 1 − v + ψ1,
    negative for v > 1 + ψ1 (a linear α with a bounded input): found, with ψ0, ψ1 ≥ 0 at every counterexample."""
    di = rta.ControlAffineSystem(lambda x, p: jnp.array([x[1], 0.0]), lambda x, p: jnp.array([[0.0], [1.0]]),
                                 u_min=-1.0, u_max=1.0)
    c = rta.Constraint("wall", lambda x, p: 5.0 - x[0], alpha=1.0, relative_degree=2)
    filt = rta.ExplicitASIF(di, [c])
    report = rta.check(filt, [-5.0, 0.0], [5.0, 3.0], **FAST)
    assert not report.valid and report.coverage["region"]["members"] == ["wall", "wall.psi1"]
    for cx in report.counterexamples:
        p, v = cx.state
        psi1 = -v + (5.0 - p)
        assert 5.0 - p >= 0 and psi1 >= 0 and cx.value == pytest.approx(psi1, abs=1e-9)
        assert cx.margin == pytest.approx(1.0 - v + psi1, abs=1e-9) and v > 1.0
