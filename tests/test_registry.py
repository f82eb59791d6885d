"""The one registry of filter kinds and scenarios, and the flags every command shares."""

import argparse
import json

import pytest

import rta_service as rta
from rta_service import registry
from rta_service.cli import build_parser, main
from rta_service.service.config import ConfigError, ServiceConfig, check_against_scenario
from rta_service.sim.cli import RunOptions, main_verify
from rta_service.zoo import get_scenario

BUILTIN_KINDS = ("explicit_asif", "explicit_simplex", "implicit_asif", "implicit_simplex")


BUILT = []  # the recipes the user kind was built from


def _cautious_asif(recipe, **opts):
    """A user kind: an explicit ASIF over the recipe's control-invariant constraints, without a backup."""
    BUILT.append(recipe)
    return rta.ExplicitASIF(recipe.system, recipe.explicit, **opts)


@pytest.fixture
def user_kind():
    rta.register_filter_kind("cautious_asif", _cautious_asif, description="a test kind")
    try:
        yield "cautious_asif"
    finally:
        registry.unregister_filter_kind("cautious_asif")


@pytest.fixture
def user_scenario():
    rta.register_scenario("walls-2", "rta_service.zoo.integrators:integrator", fixed={"dim": 2}, parameters={"steps": 50},
                          description="a test scenario by module:function name")
    try:
        yield "walls-2"
    finally:
        registry.unregister_scenario("walls-2")


def test_builtins_are_registered():
    assert rta.filter_kinds()[:4] == BUILTIN_KINDS
    assert {"inspection", "docking-2d", "docking-3d", "integrator", "integrator-1d"} <= set(rta.scenario_names())
    assert set(rta.scenario_names("cwh-fmu")) == {"inspection", "docking-3d"}
    assert registry.filter_kind("implicit_asif").trajectory and not registry.filter_kind("explicit_asif").trajectory


def test_unknown_names_list_the_registered_ones():
    with pytest.raises(KeyError, match="unknown filter kind 'nope'.*explicit_asif"):
        registry.filter_kind("nope")
    with pytest.raises(KeyError, match="unknown scenario 'nope'.*docking-2d"):
        get_scenario("nope")


def test_registering_twice_needs_replace(user_kind):
    with pytest.raises(ValueError, match="already registered.*replace=True"):
        rta.register_filter_kind(user_kind, _cautious_asif)
    with pytest.raises(ValueError, match="already registered"):
        rta.register_scenario("inspection", "rta_service.zoo.cwh:inspection")
    again = rta.register_filter_kind(user_kind, _cautious_asif, replace=True)
    assert registry.filter_kind(user_kind) is again


@pytest.mark.parametrize("name", ["", " padded", None])
def test_bad_names_are_refused(name):
    with pytest.raises(ValueError, match="non-empty string"):
        rta.register_filter_kind(name, _cautious_asif)


def test_bad_factories_are_refused():
    with pytest.raises(TypeError, match="must be callable"):
        rta.register_filter_kind("broken", "not callable")
    with pytest.raises(TypeError, match="module:function"):
        rta.register_scenario("broken", "no_colon_here")
    assert "broken" not in rta.filter_kinds() and "broken" not in rta.scenario_names()


def test_a_user_kind_is_built_by_every_scenario_made_after_it(user_kind):
    sc = get_scenario("integrator-1d")
    assert user_kind in sc.kinds
    BUILT.clear()
    f = sc.make_filter(sc.agents[0], user_kind)
    assert isinstance(f, rta.ExplicitASIF) and f.backup is None
    assert len(BUILT) == 1 and BUILT[0].backup is not None and len(BUILT[0].explicit) == len(f.constraints)
    x = sc.initial_state()
    r = f.filter(x, sc.primary(sc.agents[0], x, 0.0), sc.dt)
    assert r.status == "ok" and r.u.shape == (sc.control_dim,)
    # the service's configuration check reads the same list
    check_against_scenario(ServiceConfig(filter_kind=user_kind), sc)


def test_the_inspection_keeps_its_own_kinds():
    sc = get_scenario("inspection", deputies=2)
    assert sc.kinds == ("explicit_asif",)
    with pytest.raises(ConfigError, match="filter.kind.*offers filter kinds explicit_asif, not 'implicit_asif'"):
        check_against_scenario(ServiceConfig(filter_kind="implicit_asif"), sc)


def test_fixed_options_cannot_be_overridden():
    with pytest.raises(TypeError, match="'docking-2d' fixes dim=2"):
        get_scenario("docking-2d", dim=3)
    assert get_scenario("docking-2d").state_dim == 4


def test_a_user_scenario_by_name_is_a_choice_of_the_commands(user_scenario, tmp_path):
    sc = get_scenario(user_scenario)
    assert sc.options == {"dim": 2}
    rc = main(["verify", user_scenario, "--samples", "4", "--batch", "4", "--steps", "20", "--out", str(tmp_path)])
    assert rc == 0
    report = json.loads((tmp_path / "verify.json").read_text())
    assert report["scenario"] == sc.name and report["samples"] == 4 and report["violations"] == 0


def test_a_flag_the_scenario_does_not_take_is_a_usage_error(capsys, tmp_path):
    rc = main(["simulate", "docking-2d", "--deputies", "3", "--out", str(tmp_path)])
    assert rc == 2
    assert "scenario 'docking-2d' takes no option(s) deputies" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_verify_main_runs_without_argparse(tmp_path):
    opts = RunOptions(scenario="integrator-1d", out=tmp_path, filter_kind="explicit_simplex", steps=20, samples=4,
                      batch=4)
    assert main_verify(opts) == 0
    report = json.loads((tmp_path / "verify.json").read_text())
    assert report["filter_kind"] == "explicit_simplex" and report["steps"] == 20


# -- the same flag names in every command ----------------------------------------------------------------------
def _options_by_command() -> dict[str, set[str]]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {name: {s for a in p._actions for s in a.option_strings} for name, p in sub.choices.items()}


def test_one_name_per_option_in_every_command():
    opts = _options_by_command()
    for cmd in ("serve", "simulate", "verify", "cosim"):
        assert "--filter-kind" in opts[cmd], cmd
    for cmd in ("serve", "cosim", "demo"):
        assert "--service-name" in opts[cmd], cmd
    for cmd in ("serve", "router", "cosim", "demo"):
        assert {"--listen", "--connect"} <= opts[cmd], cmd
    assert "--zenoh-mode" in opts["serve"]
    everywhere = set().union(*opts.values())
    assert not {"--rta", "--name"} & everywhere  # the old spellings are gone
    assert [c for c, o in opts.items() if "--mode" in o] == ["simulate"]  # --mode is the loop mode only


def test_the_choices_follow_the_registry(user_kind, user_scenario):
    ns = build_parser().parse_args(["simulate", user_scenario, "--filter-kind", user_kind, "--out", "x"])
    assert ns.scenario == user_scenario and ns.filter_kind == user_kind
    with pytest.raises(SystemExit):
        build_parser().parse_args(["cosim", "--scenario", user_scenario])  # not a CWH-FMU scenario


def test_bad_endpoints_are_config_errors(capsys, tmp_path):
    rc = main(["cosim", "--connect", "127.0.0.1:7447", "--out", str(tmp_path), "--no-progress"])
    assert rc == 2
    assert "not a Zenoh endpoint" in capsys.readouterr().err
    rc = main(["serve", "--scenario", "integrator-1d", "--listen", "nowhere"])
    assert rc == 2
    assert "config error at '--listen'" in capsys.readouterr().err
