"""What every pytest session of every project that installs rta-service loads must not import JAX.

The ``pytest11`` entry point loads its module in each such session; when it named a module under
``rta_service`` (whose ``__init__`` imports JAX), a session that never used the fixture paid
1.4 s. The process helper is shared with the bridges' loopback processes, which stay JAX-free too.
Each check runs in a fresh interpreter (this one has JAX loaded already)."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _run(code: str, cwd) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTEST_ADDOPTS"}
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=120)


def test_the_declared_plugin_and_the_process_helpers_import_without_jax():
    entry = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["pytest11"]["rta_service"]
    code = ("import sys, importlib\n"
            f"for m in {[entry, 'rta_service_testing.child_process', 'rta_service_testing.sidecar', 'rta_mavlink.loopback']!r}:\n"
            "    importlib.import_module(m)\n"
            "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'rta_service', 'zenoh'))\n"
            "assert not heavy, heavy\n"
            "print('light')\n")
    r = _run(code, ROOT)
    assert r.returncode == 0 and r.stdout.strip() == "light", (entry, r.stdout, r.stderr[-3000:])


def test_a_session_that_does_not_use_the_fixture_imports_no_jax(tmp_path):
    """A user's trivial session, with the plugin the installed entry point registers: the fixture is
    there, JAX is not imported."""
    (tmp_path / "test_trivial.py").write_text("def test_one(rta_sidecar):\n    assert callable(rta_sidecar)\n")
    code = ("import sys, pytest\n"
            "rc = pytest.main(['-q', '-p', 'no:cacheprovider', 'test_trivial.py'])\n"
            "assert rc == 0, rc\n"
            "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'rta_service'))\n"
            "assert not heavy, heavy\n"
            "print('light')\n")
    r = _run(code, tmp_path)
    assert r.returncode == 0 and r.stdout.strip().endswith("light"), (r.stdout[-3000:], r.stderr[-3000:])
