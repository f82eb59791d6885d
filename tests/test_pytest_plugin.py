"""The ``rta_sidecar`` fixture (rta_service/testing/pytest_plugin.py), run as a user's test session would
run it (pytester): registered by the entry point, a real service answering, the failure side (a
failing test gets the service's log in its report; a factory that raises is a clear error carrying
the log) and every service stopped afterwards, none left running."""

from __future__ import annotations

import os

import pytest

pytest_plugins = ["pytester"]

CART = '''
import jax.numpy as jnp
import rta_service as rta

def make():
    cart = rta.ControlAffineSystem(f=lambda x, p: jnp.array([x[1], 0.0]), g=lambda x, p: jnp.array([[0.0], [1.0]]),
                                   u_min=-1.0, u_max=1.0)
    wall = rta.Constraint("wall", lambda x, p: jnp.sqrt(2 * 0.8 * jnp.maximum(9.95 - x[0], 0.0)) - x[1],
                          phi=lambda x, p: 10.0 - x[0], alpha=(1.0, 0.0))
    return rta.ExplicitASIF(cart, [wall], backup=rta.BackupController.stateless(lambda x, p: jnp.array([-1.0])))

def boom():
    raise RuntimeError("boom: the plant model is missing")
'''

USER_TESTS = '''
import pathlib
import pytest
from rta_service.testing.pytest_plugin import SidecarError

def _note(pid):
    with open("pids", "a") as fh:
        fh.write(f"{pid}\\n")

def test_ok(rta_sidecar):
    client = rta_sidecar(filter="cartfac:make")
    _note(rta_sidecar.sidecar.proc.pid)
    r = client.filter("agent", [9.0, 1.1], [1.0], dt=0.05, t=0.0)
    assert r.intervening and -1.0 <= r.u[0] < 0.0 and r.status == "ok"

def test_fails_with_the_log(rta_sidecar):
    client = rta_sidecar(filter="cartfac:make", service="logged")
    _note(rta_sidecar.sidecar.proc.pid)
    assert client.status()["agents"] == ["nobody"]

def test_factory_raises_caught(rta_sidecar):
    with pytest.raises(SidecarError) as err:
        rta_sidecar(filter="cartfac:boom")
    _note(err.value.pid)
    assert err.value.returncode == 2
    assert "raised RuntimeError: boom: the plant model is missing" in err.value.log

def test_factory_raises_plain(rta_sidecar):
    rta_sidecar(filter="cartfac:boom", service="plain")
'''


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_the_fixture_from_a_users_session(pytester):
    pytester.makepyfile(cartfac=CART, test_user=USER_TESTS)
    result = pytester.runpytest("-p", "no:cacheprovider", "-rA")
    out = result.stdout.str()
    result.assert_outcomes(passed=2, failed=2)
    # a failing test's report carries its service's log (the READY line the service printed)
    assert "rta-service logged log (call)" in out
    section = out.split("rta-service logged log (call)", 1)[1]
    assert "READY" in section.split("____", 1)[0]
    # a factory that raises: a clear error, naming what happened, with the service's own log
    assert "SidecarError: rta-service serve exited with status 2 before it was ready" in out
    assert "--- rta-service log ---" in out
    assert "filter factory 'cartfac:boom' raised RuntimeError: boom: the plant model is missing" in out
    # every service was stopped, whatever its test did
    pids = [int(p) for p in (pytester.path / "pids").read_text().split()]
    assert len(pids) == 3
    assert [p for p in pids if _alive(p)] == []


def test_the_plugin_is_registered_by_its_entry_point(pytester):
    pytester.makepyfile(test_x="def test_x(rta_sidecar):\n    assert callable(rta_sidecar)\n")
    pytester.runpytest("-p", "no:cacheprovider").assert_outcomes(passed=1)


def test_it_needs_a_scenario_or_a_filter():
    from rta_service.testing.pytest_plugin import start_sidecar

    with pytest.raises(ValueError, match="one of scenario=, filter="):
        start_sidecar()
    with pytest.raises(ValueError, match="one of scenario=, filter="):
        start_sidecar(scenario="integrator", filter="a.b:c")


def test_a_scenario_service_with_more_flags(rta_sidecar):
    """The fixture in this session too (the entry point registered it): a scenario, a service name, flags."""
    client = rta_sidecar(scenario="rta_service.service.demo:make_scenario", service="demo",
                         args=["--filter-kind", "demo", "--agents", "agent1"])
    st = client.status()
    assert st["service"] == "demo" and st["agents"] == ["agent1"] and st["filter_kind"] == "demo"
    x = [0.0] * (st["state_dim"] - 1) + [1.0]  # the wall at p_max = 1
    r = client.filter("agent1", x, [5.0, 0.0], dt=0.1, t=0.0)
    assert r.intervening and r.u[0] <= 1.0
    assert rta_sidecar.sidecar.proc.poll() is None
