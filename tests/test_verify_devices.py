"""``rta-service verify`` sharded across JAX devices gives the single-device results, bit for bit.

The four devices are XLA's forced host devices (``XLA_FLAGS=--xla_force_host_platform_device_count=4``), in a
subprocess: the flag must be set before JAX starts, and this test process has started it already. More than
one host (``jax.distributed``, ``--coordinator``) is documented in docs/verify_devices.md but not tested here.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rta_service.cli import main

RUNS = """
import json, sys
from pathlib import Path
import jax
from rta_service.sim.cli import RunOptions, main_verify
out = Path(sys.argv[1])
for devices in (1, 4):
    opts = RunOptions(scenario="integrator-1d", out=out / f"d{devices}", steps=40, samples=22, batch=4, seed=3,
                      devices=devices)
    assert main_verify(opts) == 0
print(json.dumps({"device_count": jax.device_count()}))
"""
VOLATILE = {"compile_s", "run_s", "devices"}  # the timings, and how many devices ran it


def assert_same_results(a: Path, b: Path) -> None:
    """Every per-episode statistic and every report entry equal, exactly (timings and the device count aside)."""
    ea, eb = np.load(a / "episodes.npz"), np.load(b / "episodes.npz")
    assert sorted(ea.files) == sorted(eb.files)
    for k in ea.files:
        np.testing.assert_array_equal(ea[k], eb[k], err_msg=f"episodes.npz[{k!r}] differs")
    ra, rb = (json.loads((d / "verify.json").read_text()) for d in (a, b))
    assert {k: v for k, v in ra.items() if k not in VOLATILE} == {k: v for k, v in rb.items() if k not in VOLATILE}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("verify-devices")
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    done = subprocess.run([sys.executable, "-c", RUNS, str(out)], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    info = json.loads(done.stdout.strip().splitlines()[-1])
    return out, info


def test_sharded_verify_equals_the_single_device_run(runs):
    out, info = runs
    assert info["device_count"] == 4
    one, four = (json.loads((out / d / "verify.json").read_text()) for d in ("d1", "d4"))
    assert one["devices"] == 1 and four["devices"] == 4  # it did shard
    assert four["samples"] == 22  # 22 episodes over 4 devices × 4 per call: the padding is dropped
    assert_same_results(out / "d1", out / "d4")


def test_a_sharded_run_that_differs_fails_the_comparison(runs, tmp_path):
    """The comparison is exact: one episode's statistic moved by one ulp is caught."""
    out, _ = runs
    bad = tmp_path / "d4"
    bad.mkdir()
    (bad / "verify.json").write_text((out / "d4" / "verify.json").read_text())
    ep = dict(np.load(out / "d4" / "episodes.npz"))
    ep["min_phi"] = ep["min_phi"].copy()
    ep["min_phi"][7, 0] = np.nextafter(ep["min_phi"][7, 0], np.inf)
    np.savez_compressed(bad / "episodes.npz", **ep)
    with pytest.raises(AssertionError, match="min_phi"):
        assert_same_results(out / "d1", bad)


def test_more_devices_than_there_are_is_a_usage_error(tmp_path, capsys):
    assert main(["verify", "integrator-1d", "--devices", "64", "--samples", "4", "--out", str(tmp_path)]) == 2
    assert "--devices 64: there are" in capsys.readouterr().err
