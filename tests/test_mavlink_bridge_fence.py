"""The fence the pilot uploaded, downloaded by the bridge: the service config written from it, and a bridge
that refuses to start when the vehicle's fence is not the service's (real sim-vehicle and bridge processes)."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from mavlink_bridge_procs import Process, free_udp_port
from rta_mavlink import fence, fence_download
from rta_mavlink.mavlink_io import Link, LinkSpec
from service_procs import Proc

HOME = (47.397742, 8.545594, 488.0)
POLYGON = [[-30.0, -20.0], [30.0, -20.0], [30.0, 20.0], [-30.0, 20.0]]
KEEP_OUT = [10.0, 5.0, 4.0]


@pytest.fixture(scope="module")
def vehicle(tmp_path_factory):
    """A simulated vehicle with the pilot's fence uploaded (as a ground station does)."""
    tmp = tmp_path_factory.mktemp("fence")
    port = free_udp_port()
    proc = Proc(["sim-vehicle", "--endpoint", f"udpout:127.0.0.1:{port}", "--home", ",".join(map(str, HOME))], tmp)
    try:
        proc.wait_line("sim-vehicle ready")
        link = Link(LinkSpec("autopilot", f"udpin:127.0.0.1:{port}"))
        try:
            fence_download.upload(link, fence.fence_items(HOME, POLYGON, [KEEP_OUT]))
        finally:
            link.close()
        yield port, tmp
    finally:
        proc.stop()


def _bridge(tmp, *args, cli: bool = False) -> Process:
    """``rta-mavlink-bridge ARGS`` (the console script's module), or with ``cli`` ``rta-service bridge mavlink ARGS``."""
    if cli:
        return Process("rta_service.cli", ["bridge", "mavlink", *args], tmp)
    return Process("rta_mavlink.bridge_cli", list(args), tmp)


def test_service_config_written_from_the_vehicles_fence(vehicle, tmp_path):
    port, _ = vehicle
    base = tmp_path / "base.toml"
    base.write_text('[scenario]\nname = "multirotor"\n[scenario.options]\nalt_min = 2.0\nalt_max = 30.0\n'
                    'fence_box = [-1.0, 1.0, -1.0, 1.0]\n')
    out = tmp_path / "svc.toml"
    p = _bridge(tmp_path, "--autopilot", f"udpin:127.0.0.1:{port}", "--service-config", str(base),
                "--write-service-config", str(out), "--n-vehicles", "2")
    assert p.p.wait(60) == 0, p.stderr()
    opts = tomllib.loads(out.read_text())["scenario"]["options"]
    assert tomllib.loads(out.read_text())["scenario"]["name"] == "multirotor"
    assert (opts["alt_min"], opts["alt_max"], opts["n_vehicles"]) == (2.0, 30.0, 2)  # the base's, kept
    assert "fence_box" not in opts  # the base's fence is replaced by the vehicle's
    got = np.array(opts["fence_polygon"])
    assert got.shape == (4, 2) and {tuple(np.round(v)) for v in got} == {tuple(v) for v in POLYGON}
    np.testing.assert_allclose(opts["keep_outs"], [KEEP_OUT], atol=0.01)
    p.stop()


def test_bridge_refuses_a_service_whose_fence_is_not_the_vehicles(vehicle, tmp_path):
    """Through ``rta-service bridge mavlink``: the same flags, the same exit status."""
    port, _ = vehicle
    cfg = tmp_path / "svc.toml"
    cfg.write_text(fence_download.service_config_text({"fence_polygon": POLYGON, "keep_outs": [[10.0, 9.0, 4.0]]}))
    p = _bridge(tmp_path, "--autopilot", f"udpin:127.0.0.1:{port}", "--offboard", f"udpout:127.0.0.1:{free_udp_port()}",
                "--service-config", str(cfg), "--fence", "vehicle", "--connect", "tcp/127.0.0.1:1", cli=True)
    assert p.p.wait(60) == 2
    err = p.stderr()
    assert "the vehicle's fence is not the service's" in err and "keep_outs" in err, err
    p.stop()


def test_an_unreadable_key_is_a_usage_error_before_any_connection(tmp_path):
    bad = tmp_path / "short.key"
    bad.write_text("abcd")
    p = _bridge(tmp_path, "--autopilot", f"udpin:127.0.0.1:{free_udp_port()}", "--offboard",
                f"udpout:127.0.0.1:{free_udp_port()}", "--autopilot-key", str(bad), "--connect", "tcp/127.0.0.1:1")
    assert p.p.wait(30) == 2  # at once: no 30 s wait for a service
    assert "--autopilot-key" in p.stderr() and "64 hexadecimal digits" in p.stderr()
    p.stop()
