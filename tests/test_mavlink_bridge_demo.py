"""``rta-service demo mavlink`` beside the unchanged ``rta-service demo``; the whole demo run is opt-in
(``RTA_LONG=1``: a service, three simulated vehicles and two 15 s flights, about a minute)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from rta_service.cli import build_parser


def test_demo_keeps_its_flags_and_gains_mavlink():
    parser = build_parser()
    inspection = parser.parse_args(["demo", "--steps", "100", "--out", "o"])
    assert (inspection.steps, inspection.out, inspection.demo) == (100, "o", None)
    assert inspection.func.__qualname__.startswith("command.")  # the inspection's cosim entry, as before
    mav = parser.parse_args(["demo", "mavlink", "--out", "m"])
    assert mav.out == "m" and mav.func is not inspection.func
    assert parser.parse_args(["demo"]).func.__qualname__ == inspection.func.__qualname__


@pytest.mark.skipif(os.environ.get("RTA_LONG") != "1", reason="a minute of flights: RTA_LONG=1")
def test_demo_mavlink_end_to_end(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "rta_service.cli", "demo", "mavlink", "--out", str(out)],
                       capture_output=True, text=True, timeout=600, env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert min(summary["margins_m"]["with_bridge"].values()) >= 0.0
    assert summary["margins_m"]["without_bridge"]["keep_out_0"] < 0.0 and summary["margins_m"]["without_bridge"]["fence"] < 0.0
    assert summary["bridge"]["interventions"] > 0 and (out / "top_down.png").stat().st_size > 10_000
    assert "minimum margins with bridge" in r.stdout and "added latency" in r.stdout
