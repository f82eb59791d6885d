"""End to end: ``rta-service demo`` and ``rta-service cosim`` (FMU plants, decisions over Zenoh, loopback only).

Every service started here listens on a free port chosen by the test and is
stopped by the command (checked: its pid is gone afterwards).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("fmpy")
pytest.importorskip("zenoh")

from rta_service.cli import main  # noqa: E402
from rta_service.cosim import ServiceProcess, endpoint, free_port  # noqa: E402
from rta_service.fmu import build_fmu  # noqa: E402

ENV = dict(os.environ, PYTHONUNBUFFERED="1", JAX_PLATFORMS="cpu")
PID_RE = re.compile(r"started \(pid (\d+)\)")


def cli(*args, timeout=240):
    return subprocess.run([sys.executable, "-m", "rta_service.cli", *args], capture_output=True, text=True,
                          env=ENV, timeout=timeout)


def gone(pid: int, wait: float = 10.0) -> bool:
    end = time.monotonic() + wait
    while time.monotonic() < end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.1)
    return False


@pytest.fixture(scope="module")
def fmu(tmp_path_factory):
    return build_fmu(tmp_path_factory.mktemp("cosim-fmu"))


def test_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    r = cli("demo", "--steps", "100", "--port", str(free_port()), "--out", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["scenario"] == "inspection" and s["deputies"] == 5 and s["steps"] == 100
    assert s["decisions"] == "service" and s["plant"] == "fmu" and s["service"]["started"]
    assert s["violations"] == 0 and s["requests"] == 500 and not s["request_errors"]
    lat = s["latency_us"]["round_trip"]
    assert lat["n"] == 500 and 0 < lat["p50"] <= lat["p99"]
    assert s["min_chief_distance"] > 10.0
    assert s["model_mismatch"]["one_step"]["position_m"]["max"] < 1e-9  # the FMU is the exact CWH plant
    for f in s["figures"]:
        assert (out / f).stat().st_size > 10_000
    tr = np.load(out / "trajectory.npz")
    assert tr["x"].shape == (101, 31) and tr["u"].shape == (100, 5, 3)
    # the printed summary
    for word in ("violations", "min chief dist", "interventions", "p50", "p99", "figure"):
        assert word in r.stdout
    m = PID_RE.search(r.stderr)
    assert m and gone(int(m.group(1)))  # the service subprocess was stopped


@pytest.fixture(scope="module")
def docking_service():
    with ServiceProcess("docking-3d", listen=endpoint(free_port())) as sp:
        yield sp
    assert sp.returncode == 0


def test_cosim_through_a_running_service(tmp_path, fmu, docking_service, capsys):
    out = tmp_path / "cosim"
    rc = main(["cosim", "--scenario", "docking-3d", "--fmu", str(fmu), "--steps", "150", "--out", str(out),
               "--connect", docking_service.listen, "--no-progress"])
    assert rc == 0, capsys.readouterr()
    s = json.loads((out / "summary.json").read_text())
    assert s["scenario"] == "docking-3d" and s["steps"] == 150 and s["kind"] == "explicit_asif"
    assert s["service"]["started"] is False  # it used the one at --connect
    assert s["violations"] == 0 and s["requests"] == 150 and s["interventions"] > 0
    for key in ("min_phi", "min_h", "interventions", "violations", "compile_s", "run_s", "latency_us"):
        assert key in s
    assert s["latency_us"]["round_trip"]["p50"] > 0 and s["latency_us"]["service"]["p50"] > 0
    assert (out / "figures" / "docking-3d.png").exists() and (out / "trajectory.npz").exists()
    assert docking_service.running


def test_cosim_mass_mismatch_over_the_service(tmp_path, fmu, docking_service, capsys):
    out = tmp_path / "heavy"
    rc = main(["cosim", "--fmu", str(fmu), "--steps", "300", "--out", str(out), "--mass", "13.2",
               "--connect", docking_service.listen, "--no-progress"])
    assert rc == 0, capsys.readouterr()
    s = json.loads((out / "summary.json").read_text())
    assert s["violations"] == 0 and s["fmu_parameters"]["m"] == 13.2
    assert s["model_mismatch"]["one_step"]["velocity_mps"]["max"] > 1e-3


def test_cosim_local_implicit_on_fmu_trajectories(tmp_path, fmu, capsys):
    out = tmp_path / "local"
    rc = main(["cosim", "--local", "--filter-kind", "implicit_asif", "--fmu", str(fmu), "--steps", "200", "--out", str(out),
               "--no-progress"])
    assert rc == 0, capsys.readouterr()
    s = json.loads((out / "summary.json").read_text())
    assert s["decisions"] == "local" and s["trajectory"] == {"external": 200} and s["violations"] == 0
    assert "backup_trajectory" in s["model_mismatch"]


def test_cosim_starts_its_own_service_when_none_answers(tmp_path, fmu):
    out = tmp_path / "own"
    dead = endpoint(free_port())  # nothing listens there
    r = cli("cosim", "--fmu", str(fmu), "--steps", "50", "--out", str(out), "--connect", dead,
            "--port", str(free_port()))
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["service"]["started"] is True and s["requests"] == 50
    m = PID_RE.search(r.stderr)
    assert m and gone(int(m.group(1)))


def test_cosim_interrupt_stops_the_service(tmp_path, fmu):
    p = subprocess.Popen([sys.executable, "-m", "rta_service.cli", "cosim", "--fmu", str(fmu), "--steps", "1000000",
                          "--out", str(tmp_path / "int"), "--port", str(free_port())],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    pid = None
    try:
        end = time.monotonic() + 120
        buf = ""
        while pid is None and time.monotonic() < end:
            ch = p.stderr.read(1)
            if not ch:
                break
            buf += ch
            m = PID_RE.search(buf)
            if m:
                pid = int(m.group(1))
        assert pid is not None, buf
        time.sleep(1.5)  # mid-run
        p.send_signal(signal.SIGINT)  # only to the co-simulation, not to the service's process
        # The promise is "an interrupt stops the service", not a latency: the budget covers the worst
        # case of ServiceProcess.stop (15 s after SIGTERM, 10 s after SIGKILL) on a loaded CI machine.
        try:
            rc = p.wait(60)
        except subprocess.TimeoutExpired:
            p.kill()
            _, err = p.communicate(timeout=10)
            raise AssertionError(f"cosim still running 60 s after SIGINT; its stderr:\n{buf}{err[-3000:]}")
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert rc == 130
    assert gone(pid)


# ----------------------------------------------------------------- errors
def test_broken_fmu_is_a_clear_error(tmp_path):
    bad = tmp_path / "broken.fmu"
    bad.write_bytes(os.urandom(256))
    r = cli("cosim", "--fmu", str(bad), "--steps", "5", "--out", str(tmp_path / "o"), "--port", str(free_port()))
    assert r.returncode == 2
    assert "FMUFormatError" in r.stderr and "not an FMU" in r.stderr
    r = cli("demo", "--fmu", str(tmp_path / "missing.fmu"), "--steps", "5", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "FMUNotFoundError" in r.stderr
    assert "started (pid" not in r.stderr  # the FMU is checked before any service is started


def test_violations_give_exit_status_1(tmp_path, fmu, capsys):
    # a plant 3.3x heavier than the filter's model cannot brake as the filter expects
    out = tmp_path / "too-heavy"
    rc = main(["cosim", "--local", "--fmu", str(fmu), "--mass", "40", "--steps", "1500", "--out", str(out), "--no-progress"])
    assert rc == 1
    s = json.loads((out / "summary.json").read_text())
    assert s["violations"] > 0 and s["min_phi"]["speed_limit"] < 0
    assert "violations" in capsys.readouterr().out
