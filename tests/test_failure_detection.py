"""Issue 15, "A hung service is noticed only after ~10 s": fast failure detection, tried on real
``rta-service`` processes over Zenoh on 127.0.0.1 (docs/operations.md, docs/protocol.md "Transport").

1. the Zenoh link lease is a checked setting (``[zenoh] lease_ms``, ``keep_alive``, ``--lease-ms``
   on ``serve`` and ``router``) that reaches every session we open; default 1 s, 4 keep-alives;
2. a SIGSTOPped service is reported unavailable (``RTAUnavailable``) within its lease, its
   requests meanwhile time out (``RTATimeout``), and it is seen again once resumed;
3. a SIGKILLed service in peer mode gives an empty reply set on the wire, which every client
   call turns into ``RTAUnavailable`` at once, never an empty result or a wait for the timeout;
4. behind a router, a stopped standby replica does not slow the leader: the client keeps its rate.
"""

from __future__ import annotations

import json
import os
import signal
import time
from dataclasses import dataclass

import pytest

import rta_service.cli as top_cli
from rta_service.service.cli import build_config
from rta_service.service.client import RTAClient, RTATimeout, RTAUnavailable
from rta_service.service.config import ConfigError, ServiceConfig, from_dict, zenoh_config
from rta_service.service.demo import make_scenario
from rta_service.service.router import router_config
from service_procs import DEMO, READY_TIMEOUT, Proc, ep, free_port

SC = make_scenario()
X0 = SC.initial_state()
DEFAULT_LEASE_S = 1.0  # docs/operations.md's default, spelled out (not read from the code under test)
STOP_LEASE_MS = 400  # the lease of the service the SIGSTOP test stops (given with --lease-ms)
MARGIN_S = 1.0  # detection may take the lease plus one keep-alive check and the reply's trip


def _tx(cfg) -> dict:
    """The ``transport/link/tx`` part of a ``zenoh.Config``, as Zenoh itself reads it back."""
    return json.loads(str(cfg))["transport"]["link"]["tx"]


# ---------------------------------------------------------------- 1. the setting
def test_lease_default_key_and_flag_reach_the_zenoh_config(tmp_path):
    assert _tx(zenoh_config(ServiceConfig().zenoh))["lease"] == 1000  # not Zenoh's 10 s
    assert _tx(zenoh_config(ServiceConfig().zenoh))["keep_alive"] == 4
    cfg = from_dict({"zenoh": {"lease_ms": 250, "keep_alive": 5}})
    assert (cfg.zenoh.lease_ms, cfg.zenoh.keep_alive) == (250, 5)
    assert {k: _tx(zenoh_config(cfg.zenoh, mode=m))[k] for m in ("peer", "client") for k in ("lease", "keep_alive")} \
        == {"lease": 250, "keep_alive": 5}
    assert _tx(router_config(["tcp/127.0.0.1:7446"], lease_ms=300))["lease"] == 300
    # the flag overrides the config file
    f = tmp_path / "lease.toml"
    f.write_text("[zenoh]\nlease_ms = 2000\n")
    args = top_cli.build_parser().parse_args(["serve", "--scenario", DEMO, "--config", str(f)])
    assert build_config(args).zenoh.lease_ms == 2000
    args = top_cli.build_parser().parse_args(["serve", "--scenario", DEMO, "--config", str(f), "--lease-ms", "300"])
    assert build_config(args).zenoh.lease_ms == 300


@pytest.mark.parametrize("zenoh_table,key", [
    ({"lease_ms": 0}, "zenoh.lease_ms"),
    ({"lease_ms": 99}, "zenoh.lease_ms"),
    ({"lease_ms": 600_001}, "zenoh.lease_ms"),
    ({"lease_ms": -1}, "zenoh.lease_ms"),
    ({"lease_ms": 1000.0}, "zenoh.lease_ms"),
    ({"lease_ms": 1.5}, "zenoh.lease_ms"),
    ({"lease_ms": "1000"}, "zenoh.lease_ms"),
    ({"lease_ms": True}, "zenoh.lease_ms"),
    ({"keep_alive": 0}, "zenoh.keep_alive"),
    ({"keep_alive": 11}, "zenoh.keep_alive"),
    ({"keep_alive": 2.5}, "zenoh.keep_alive"),
])
def test_bad_lease_values_are_refused_naming_the_key(zenoh_table, key):
    with pytest.raises(ConfigError) as ei:
        from_dict({"zenoh": zenoh_table})
    assert ei.value.key == key and "must be an integer from" in str(ei.value), str(ei.value)


@pytest.mark.parametrize("raw_key", ["transport/link/tx/lease", "transport/link/tx/keep_alive"])
def test_lease_cannot_be_set_unchecked_through_extra(raw_key):
    with pytest.raises(ConfigError) as ei:
        from_dict({"zenoh": {"extra": {raw_key: 50}}})
    assert ei.value.key == f"zenoh.extra.{raw_key}", str(ei.value)


@pytest.mark.parametrize("argv", [
    ["serve", "--scenario", DEMO, "--lease-ms", "abc"],
    ["serve", "--scenario", DEMO, "--lease-ms", "1e3"],
    ["serve", "--scenario", DEMO, "--lease-ms", "50"],
    ["router", "--lease-ms", "-5"],
    ["router", "--lease-ms", "700000"],
])
def test_bad_lease_flag_is_a_usage_error_naming_the_flag(argv, capsys):
    assert top_cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "'--lease-ms'" in err and "usage:" not in err, err  # our ConfigError, not an argparse "unrecognized"


def test_client_lease_is_checked():
    with pytest.raises(ConfigError) as ei:
        RTAClient(connect=[ep(free_port())], lease_ms=10)
    assert ei.value.key == "lease_ms"


# ---------------------------------------------------------------- processes (started together)
@dataclass
class Fleet:
    to_stop: Proc  # peer mode, --lease-ms STOP_LEASE_MS
    stop_port: int
    to_kill: Proc  # peer mode
    kill_port: int
    router: Proc
    router_port: int
    replicas: list  # client mode behind the router, default lease


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    logs = tmp_path_factory.mktemp("fd-logs")
    procs: list[Proc] = []

    def start(args):
        procs.append(Proc(args, logs))
        return procs[-1]

    try:
        rport, sport, kport = free_port(), free_port(), free_port()
        router = start(["router", "--listen", ep(rport)])
        peer = ["serve", "--scenario", DEMO, "--filter-kind", "demo"]
        to_stop = start([*peer, "--service-name", "stopme", "--listen", ep(sport), "--lease-ms", str(STOP_LEASE_MS)])
        to_kill = start([*peer, "--service-name", "killme", "--listen", ep(kport)])
        replicas = [start([*peer, "--service-name", "pair", "--zenoh-mode", "client", "--connect", ep(rport)])
                    for _ in range(2)]
        for p in procs:
            p.wait_line("READY", READY_TIMEOUT)
        yield Fleet(to_stop, sport, to_kill, kport, router, rport, replicas)
    finally:
        for p in reversed(procs):
            p.stop()


def _request(c, k: int):
    return c.filter("agent1", X0, [0.1, 0.0], SC.dt, t=float(k), seq=k)


# ---------------------------------------------------------------- 2. SIGSTOP: noticed within the lease
def test_stopped_service_is_unavailable_within_its_lease(fleet):
    pid = fleet.to_stop.p.pid
    with RTAClient(connect=[ep(fleet.stop_port)], service="stopme", timeout=0.2) as c:
        c.wait_ready(READY_TIMEOUT)
        assert _request(c, 0).status == "ok"
        outcomes, detected, k = [], None, 1
        os.kill(pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        try:
            while time.monotonic() - t_stop < STOP_LEASE_MS / 1000 + MARGIN_S:
                try:
                    outcomes.append(_request(c, k).status)  # must not happen: the service is stopped
                except RTATimeout:
                    outcomes.append("timeout")
                except RTAUnavailable:
                    detected = time.monotonic() - t_stop
                    break
                k += 1
            gone_by = time.monotonic() + 0.5  # the token's withdrawal may land just after the queryable's
            while c.alive and time.monotonic() < gone_by:
                time.sleep(0.01)
            alive_after = c.alive
        finally:
            os.kill(pid, signal.SIGCONT)
        assert detected is not None, f"still not reported unavailable after {time.monotonic() - t_stop:.2f} s: {outcomes}"
        assert detected <= STOP_LEASE_MS / 1000 + MARGIN_S
        assert set(outcomes) <= {"timeout"}, outcomes  # until then: typed timeouts, never an answer
        assert not alive_after  # the token went with the session
        # resumed: the client's session reconnects and the service answers again
        c.wait_ready(5.0)
        end = time.monotonic() + 5.0
        while True:
            k += 1
            try:
                assert _request(c, k).status == "ok"
                break
            except (RTATimeout, RTAUnavailable):
                assert time.monotonic() < end, "the resumed service never answered again"


# ---------------------------------------------------------------- 3. SIGKILL in peer mode: typed, at once
def test_killed_peer_service_gives_unavailable_at_once(fleet):
    proc = fleet.to_kill
    with RTAClient(connect=[ep(fleet.kill_port)], service="killme", timeout=5.0, retries=2) as c:
        c.wait_ready(READY_TIMEOUT)
        assert _request(c, 0).status == "ok"
        proc.p.kill()
        proc.p.wait(10)
        calls = {"filter": lambda: _request(c, 1), "status": c.status, "status_all": c.status_all,
                 "reset": lambda: c.reset("agent1")}
        took = {}
        for name, call in calls.items():
            t0 = time.monotonic()
            with pytest.raises(RTAUnavailable):
                call()
            took[name] = time.monotonic() - t0
        assert max(took.values()) < 1.0, took  # the timeout is 5 s: nobody waited for it
        # what a client in another language sees on the wire: a reply set with no reply at all
        assert list(c.session.get(c.keys.filter("agent1"), timeout=1.0)) == []
        end = time.monotonic() + 1.0
        while c.alive and time.monotonic() < end:
            time.sleep(0.01)
        assert not c.alive


# ---------------------------------------------------------------- 4. a stopped replica costs the survivor nothing
def _run(c, seconds: float, k0: int, period: float = 0.02) -> tuple[int, int, float, int]:
    """Requests at ``1/period`` Hz for ``seconds``: (answered, failed, worst latency s, next seq)."""
    ok = failed = 0
    worst = 0.0
    k = k0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        t0 = time.monotonic()
        try:
            ok += _request(c, k).status == "ok"
        except (RTATimeout, RTAUnavailable):
            failed += 1
        took = time.monotonic() - t0
        worst = max(worst, took)
        k += 1
        time.sleep(max(0.0, period - took))
    return ok, failed, worst, k


def test_stopped_replica_does_not_slow_the_survivor(fleet):
    timeout = 0.5
    with RTAClient(connect=[ep(fleet.router_port)], service="pair", mode="client", timeout=timeout) as c:
        c.wait_ready(READY_TIMEOUT)
        end = time.monotonic() + 10
        while len(_answering(c)) < 2:
            assert time.monotonic() < end, "the second replica never became reachable"
        ok_before, failed_before, _, k = _run(c, 1.0, 0)
        assert failed_before == 0 and ok_before > 10
        # the standby is stopped: only the leader decides (a stopped leader is a failover, whose cost
        # tests/test_service_replicas.py bounds by the lease)
        roles = {st["instance"]["pid"]: st["replica"]["role"] for st in _answering(c)}
        victim, survivor = sorted(fleet.replicas, key=lambda p: roles[p.p.pid] == "leader")
        assert roles[survivor.p.pid] == "leader" and roles[victim.p.pid] == "standby", roles
        os.kill(victim.p.pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        ok_after, failed_after, worst, k = _run(c, 1.5, k)
        # the survivor keeps the client's rate: no request waits for the stopped replica's timeout
        assert failed_after == 0 and ok_after >= 0.7 * ok_before * 1.5, (ok_before, ok_after)
        assert worst < 0.8 * timeout, worst
        assert c.alive  # the survivor's token
        # and the router drops the stopped replica within its (default) lease
        while [st["instance"]["pid"] for st in _answering(c, 0.3)] != [survivor.p.pid]:
            assert time.monotonic() - t_stop < DEFAULT_LEASE_S + MARGIN_S + 0.3, _answering(c, 0.3)


def _answering(c, timeout: float = 1.0) -> list[dict]:
    try:
        return c.status_all(timeout=timeout)
    except (RTAUnavailable, RTATimeout):
        return []
