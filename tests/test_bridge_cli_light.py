"""``rta-mavlink-bridge --help`` (and a bad flag) imports no JAX, and its own --service-name / --lease-ms
read as rta_service.flags defines them.

Building the bridge's parser imports nothing of ``rta_service`` (whose ``__init__`` imports JAX): the
flags it shares with the service's commands are defined in ``bridge_cli`` itself, so the second test
holds them to ``flags.add_service_name`` / ``flags.add_lease``. Each import check runs in a fresh
interpreter (this one has JAX loaded already)."""

from __future__ import annotations

import argparse
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
HEAVY = "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'rta_service'))\n"


def _run(code: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTEST_ADDOPTS"}
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)


def test_help_imports_no_jax():
    code = ("import sys, io, contextlib\n"
            "from rta_mavlink import bridge_cli\n"
            "out = io.StringIO()\n"
            "with contextlib.redirect_stdout(out):\n"
            "    try:\n"
            "        bridge_cli.console_main(['--help'])\n"
            "    except SystemExit as exc:\n"
            "        assert exc.code == 0, exc.code\n"
            "assert '--lease-ms' in out.getvalue() and '--service-name' in out.getvalue(), out.getvalue()\n"
            + HEAVY + "assert not heavy, heavy\n"
            "print('light')\n")
    r = _run(code)
    assert r.returncode == 0 and r.stdout.strip().endswith("light"), (r.stdout[-3000:], r.stderr[-3000:])


def test_a_bad_flag_is_a_usage_error_without_jax():
    code = ("import sys\n"
            "from rta_mavlink import bridge_cli\n"
            "try:\n"
            "    bridge_cli.console_main(['--rate'])\n"
            "except SystemExit as exc:\n"
            "    assert exc.code == 2, exc.code\n"
            "else:\n"
            "    raise AssertionError('a flag without its value parsed')\n"
            + HEAVY + "assert not heavy, heavy\n"
            "print('light')\n")
    r = _run(code)
    assert r.returncode == 0 and r.stdout.strip().endswith("light"), (r.stdout[-3000:], r.stderr[-3000:])
    assert "--rate: expected one argument" in r.stderr, r.stderr[-2000:]


def _shared_actions(p: argparse.ArgumentParser) -> dict:
    return {a.dest: (tuple(a.option_strings), a.metavar, a.default, a.help) for a in p._actions
            if a.dest in ("service_name", "lease_ms")}


def test_the_bridge_defines_service_name_and_lease_as_flags_does():
    from rta_service import flags
    from rta_mavlink import bridge_cli

    ours, theirs = argparse.ArgumentParser(), argparse.ArgumentParser()
    bridge_cli.add_flags(ours)
    flags.add_service_name(theirs)
    flags.add_lease(theirs)
    assert _shared_actions(ours) == _shared_actions(theirs)
    assert len(_shared_actions(ours)) == 2


def test_the_flags_values_are_still_checked_after_parsing():
    """The checks moved, not went: a bad lease or service name is still a usage error naming the flag."""
    from rta_mavlink import bridge_cli

    p = argparse.ArgumentParser()
    bridge_cli.add_flags(p)
    base = ["--offboard", "udpin:127.0.0.1:9", "--autopilot", "udpin:127.0.0.1:10"]
    for extra, flag in ((["--lease-ms", "5"], "--lease-ms"), (["--service-name", "a/b"], "--service-name"),
                        (["--connect", "nonsense"], "--connect")):
        with pytest.raises(ValueError, match=flag):
            bridge_cli.options_from_args(p.parse_args(base + extra))
